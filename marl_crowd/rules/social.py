"""Rule: what each robot's episode accumulates for the social-navigation metrics (``docs/metrics.md``).

The world keeps one tensor, ``world.social`` (B, R, :data:`COLUMNS`) float32, per robot episode: its
start, its last acceleration (for the jerk) and the sums and extremes the metrics are made of. A robot
present at the step's start (``step.active``) adds its step to them; :func:`restart` starts them anew
where an episode starts (reset, ``set_state``, respawn), and the episode records
(:mod:`marl_crowd.rules.records`) turn them into the episode's metrics. Per step, from the state the
step left (after the walls) and the one it started from (``step.previous_positions``,
``step.previous_velocities``):

* path: ``|p_t - p_{t-1}|`` m; heading error ``atan2(|d x g|, d . g)`` rad between the step's
  displacement ``d`` and the direction to the goal from its start ``g`` (steps with ``|d| > MOVING`` only);
* acceleration ``a_t = (v_t - v_{t-1}) / dt`` (its norm summed, m/s^2) and jerk ``(a_t - a_{t-1}) / dt``
  (its squared norm summed, from the episode's second step, m^2/s^6);
* personal space: whether a present pedestrian's disc is closer than :data:`PERSONAL_SPACE` to the
  robot's (edge to edge); time to collision: the constant-velocity time until the robot's disc first
  touches a present pedestrian's, the episode's minimum kept (:func:`pedestrian_proximity`);
* pedestrian disturbance: the step's value of :mod:`marl_crowd.rules.disturbance` (0 when not measured).

The twin computes the same float32 arithmetic in the same order; its square roots are IEEE's, which
torch's float32 ``sqrt`` is not on the CPU, so the torch version takes them (and ``atan2``) in float64,
rounded to float32 (:func:`sqrt`, :func:`atan2`). The disturbance's sum over pedestrians is torch's on
both paths (a reduction).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numba
import numpy as np
import torch
from torch import Tensor

from marl_crowd.rules.disturbance import step_disturbance
from marl_crowd.rules.numerics import F32, INF, MOVING, float32s
from marl_crowd.rules.rule import FusedRule, Rule, Step, as_tensor
from marl_crowd.safety.qp._parallel import numba_threads

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld

#: The personal-space radius (m, edge to edge): Hall's (1966) boundary of the intimate zone, 0.45 m (1.5 ft),
#: where his personal zone begins; a pedestrian closer than this intrudes (``docs/metrics.md``).
PERSONAL_SPACE = 0.45

# Columns of world.social: the episode's start (m), its last acceleration (m/s^2), and its totals.
START_X, START_Y, ACC_X, ACC_Y = range(4)
LENGTH, HEADING_ERROR, MOVING_STEPS, ACCELERATION, JERK2, INTRUSIONS, TTC_MIN, DISTURBANCE = range(4, 12)
COLUMNS = 12


def restart(world: CrowdWorld, robots: Tensor | None = None) -> None:
    """Start the accumulators of the episodes of ``robots`` (B, R) bool (None: every robot) afresh: the
    start is the robot's position now, the last acceleration 0, the totals 0 (the minimum TTC inf)."""
    R = world.num_robots
    fresh = torch.zeros_like(world.social)
    fresh[..., START_X : START_Y + 1] = world.positions[:, :R]
    fresh[..., TTC_MIN] = float("inf")
    world.social = fresh if robots is None else torch.where(robots.unsqueeze(-1), fresh, world.social)


def sqrt(x: Tensor) -> Tensor:
    """The square root of ``x`` rounded as IEEE rounds it, as the twin's: torch's own float32 ``sqrt``
    is not (on an AVX-512 CPU 1 value in 5 comes out an ulp off); its float64 one, rounded to the
    dtype, is (0 of 1e7 random values off)."""
    return torch.sqrt(x.double()).to(x.dtype)


def atan2(y: Tensor, x: Tensor) -> Tensor:
    """``atan2(y, x)`` in float64, rounded to the dtype: what the twin computes with the C library's
    atan2 (torch's float32 atan2 differs from it in 1 value in 40; the float64 ones, rounded, in 0 of 1e7)."""
    return torch.atan2(y.double(), x.double()).to(y.dtype)


def pedestrian_proximity(
    robot_positions: Tensor,
    robot_velocities: Tensor,
    robot_radii: Tensor,
    ped_positions: Tensor,
    ped_velocities: Tensor,
    ped_radii: Tensor,
    ped_present: Tensor,
) -> tuple[Tensor, Tensor]:
    """Each robot's smallest constant-velocity time to collision (s) with a present pedestrian, and
    whether one is inside its personal space (closer than :data:`PERSONAL_SPACE`, edge to edge). Robots
    (B, R, 2) m, m/s and (B, R) m; pedestrians (B, P, 2), (B, P) m, present (B, P) bool. Returns (B, R)
    float (inf: no present pedestrian on a collision course) and (B, R) bool.

    With relative position ``d`` and velocity ``u`` (pedestrian minus robot) and contact distance ``s``
    (the radii's sum), the discs touch when ``|d + u t| = s``: ``c = |d|^2 - s^2 <= 0`` (touching now)
    gives 0; approaching (``b = d . u < 0``) with ``b^2 - |u|^2 c >= 0`` gives the first root
    ``c / (sqrt(b^2 - |u|^2 c) - b)`` (the stable form of ``(-b - sqrt(...)) / |u|^2``); else inf. The
    intrusion compares squares, ``|d|^2 - (s + PERSONAL_SPACE)^2 < 0`` (no square root)."""
    if ped_positions.shape[1] == 0:
        return torch.full_like(robot_radii, math.inf), torch.zeros_like(robot_radii, dtype=torch.bool)
    d = ped_positions.unsqueeze(1) - robot_positions.unsqueeze(2)  # (B, R, P, 2)
    u = ped_velocities.unsqueeze(1) - robot_velocities.unsqueeze(2)
    dx, dy, ux, uy = d[..., 0], d[..., 1], u[..., 0], u[..., 1]
    contact = robot_radii.unsqueeze(2) + ped_radii.unsqueeze(1)
    present = ped_present.unsqueeze(1)
    squared = dx * dx + dy * dy
    c = squared - contact * contact
    b = dx * ux + dy * uy
    discriminant = b * b - (ux * ux + uy * uy) * c
    root = c / (sqrt(discriminant.clamp(min=0.0)) - b)  # used where >= 0 (a NaN root is slow to take)
    touching, approaching = present & (c <= 0), present & (b < 0) & (discriminant >= 0)
    ttc = torch.where(touching, 0.0, torch.where(approaching, root, math.inf)).amin(dim=-1)
    reach = contact + PERSONAL_SPACE
    inside = torch.where(present, squared - reach * reach, math.inf).amin(dim=-1) < 0  # amin: faster than any
    return ttc, inside


def kernel_sums(world: CrowdWorld, arrays: dict[str, np.ndarray], disturbance: np.ndarray) -> np.ndarray:
    """The new ``world.social`` (B, R, COLUMNS) by :func:`social_kernel`, from numpy ``arrays`` of the
    world's state (``social``, ``positions``, ``velocities``, ``goals``, ``radii``, ``present``,
    ``robot_steps``) and the step's values (``previous_positions``, ``previous_velocities``,
    ``active``); ``disturbance`` (B,) the step's."""
    social = arrays["social"].copy()
    with numba_threads(social.shape[0]) as threads:
        kernel = social_kernel_parallel if threads > 1 else social_kernel
        # numba's Dispatcher.__call__ is typed without the kernel's parameters: a false positive
        kernel(  # type: ignore[call-arg]
            *(arrays[name] for name in ("positions", "previous_positions", "velocities", "previous_velocities")),
            *(arrays[name] for name in ("goals", "radii", "present", "robot_steps", "active")),
            disturbance,
            float32s(1.0 / world.config.dt, PERSONAL_SPACE),
            social,
        )
    return social


class Social(Rule):
    """The social-navigation accumulators of the robots' episodes (``world.social``)."""

    name = "social"
    #: the torch version runs the twin's kernel on float32 CPU worlds (the same sums, bit for bit; at
    #: B = 1024 and 20 pedestrians the ~30 broadcast ops over robots x pedestrians cost ~15 % of a step)
    kernel_on_cpu = True

    @torch.no_grad()  # metrics: an episode-long sum must not hold the autograd graph of every step
    def torch(self, world: CrowdWorld, step: Step) -> None:
        if self.kernel_on_cpu and world.device.type == "cpu" and world.positions.dtype == torch.float32:
            world_state = ("social", "positions", "velocities", "goals", "radii", "present", "robot_steps")
            step_values = ("previous_positions", "previous_velocities", "active")
            arrays = {name: getattr(world, name).detach().numpy() for name in world_state}
            arrays.update({name: getattr(step, name).detach().numpy() for name in step_values})
            world.social = torch.from_numpy(kernel_sums(world, arrays, step_disturbance(world, step).numpy()))
            return
        R, dt, s = world.num_robots, world.config.dt, world.social
        active = step.active
        p, p0 = world.positions[:, :R], step.previous_positions[:, :R]
        v, v0 = world.velocities[:, :R], step.previous_velocities[:, :R]
        dx, dy = p[..., 0] - p0[..., 0], p[..., 1] - p0[..., 1]
        gx, gy = world.goals[:, :R, 0] - p0[..., 0], world.goals[:, :R, 1] - p0[..., 1]
        length = sqrt(dx * dx + dy * dy)
        moving = active & (length > float(MOVING))
        rate = 1.0 / dt  # a product by the float32 rate: what the twin computes
        ax, ay = (v[..., 0] - v0[..., 0]) * rate, (v[..., 1] - v0[..., 1]) * rate
        jx, jy = (ax - s[..., ACC_X]) * rate, (ay - s[..., ACC_Y]) * rate
        ttc, intruding = pedestrian_proximity(
            p, v, world.radii[:, :R], world.positions[:, R:], world.velocities[:, R:], world.radii[:, R:],
            world.present[:, R:],
        )  # fmt: skip
        disturbance = step_disturbance(world, step).unsqueeze(1)
        zero = torch.zeros_like(length)
        added = (
            length,
            torch.where(moving, atan2((dx * gy - dy * gx).abs(), dx * gx + dy * gy), zero),
            moving.to(s.dtype),
            sqrt(ax * ax + ay * ay),
            torch.where(world.robot_steps >= 2, jx * jx + jy * jy, zero),
            intruding.to(s.dtype),
        )
        stepped = torch.cat(
            [
                s[..., START_X : START_Y + 1],
                torch.stack([ax, ay], dim=-1),
                s[..., LENGTH : INTRUSIONS + 1] + torch.stack(added, dim=-1),
                torch.minimum(s[..., TTC_MIN], ttc).unsqueeze(-1),
                (s[..., DISTURBANCE] + disturbance).unsqueeze(-1),
            ],
            dim=-1,
        )
        world.social = torch.where(active.unsqueeze(-1), stepped, s)  # robots that were not there keep theirs

    def fused(self, world: CrowdWorld) -> FusedRule:
        """Publishes the new ``world.social``; the disturbance's sum over pedestrians by torch."""
        undisturbed = np.zeros(world.num_worlds, dtype=np.float32)
        world_state = ("social", "positions", "velocities", "goals", "radii", "present", "robot_steps")

        def run(world: CrowdWorld, step: Step) -> None:
            state = step.state
            arrays = {name: getattr(state, name) for name in world_state}
            arrays.update(
                previous_positions=step.previous_positions,
                previous_velocities=step.previous_velocities,
                active=step.active,
            )
            measured = world.measure_disturbance
            disturbance = as_tensor(step_disturbance(world, step)).numpy() if measured else undisturbed
            step.arrays.publish("social", kernel_sums(world, arrays, disturbance))

        return run


@numba.njit(cache=True)
def social_kernel(
    positions,
    previous_positions,
    velocities,
    previous_velocities,
    goals,
    radii,
    present,
    robot_steps,
    active,
    disturbance,
    c,
    social,
):
    """Social.torch's sums into ``social`` (B, R, COLUMNS), in place; ``c`` the float32 rate 1 / dt and
    personal-space radius, ``disturbance`` (B,) the step's."""
    B, R = active.shape
    N = positions.shape[1]
    rate, personal = c[0], c[1]
    for w in numba.prange(B):  # a plain range in this serial kernel, worlds in parallel in its twin
        for i in range(R):
            if not active[w, i]:
                continue
            px, py = positions[w, i, 0], positions[w, i, 1]
            dx, dy = px - previous_positions[w, i, 0], py - previous_positions[w, i, 1]
            gx, gy = goals[w, i, 0] - previous_positions[w, i, 0], goals[w, i, 1] - previous_positions[w, i, 1]
            length = np.sqrt(dx * dx + dy * dy)
            moving = length > MOVING
            if moving:
                turn = math.atan2(np.float64(abs(dx * gy - dy * gx)), np.float64(dx * gx + dy * gy))
                social[w, i, HEADING_ERROR] += np.float32(turn)
            vx, vy = velocities[w, i, 0], velocities[w, i, 1]
            ax = (vx - previous_velocities[w, i, 0]) * rate
            ay = (vy - previous_velocities[w, i, 1]) * rate
            jx, jy = (ax - social[w, i, ACC_X]) * rate, (ay - social[w, i, ACC_Y]) * rate
            ttc, intruding = INF, False
            for j in range(R, N):
                if not present[w, j]:
                    continue
                ex, ey = positions[w, j, 0] - px, positions[w, j, 1] - py
                ux, uy = velocities[w, j, 0] - vx, velocities[w, j, 1] - vy
                contact = radii[w, i] + radii[w, j]
                squared = ex * ex + ey * ey
                cc = squared - contact * contact
                b = ex * ux + ey * uy
                discriminant = b * b - (ux * ux + uy * uy) * cc
                if cc <= 0:
                    ttc = min(ttc, F32(0.0))
                elif b < 0 and discriminant >= 0:
                    ttc = min(ttc, cc / (np.sqrt(discriminant) - b))
                reach = contact + personal
                intruding |= squared - reach * reach < 0
            social[w, i, ACC_X], social[w, i, ACC_Y] = ax, ay
            social[w, i, LENGTH] += length
            social[w, i, MOVING_STEPS] += F32(1.0) if moving else F32(0.0)
            social[w, i, ACCELERATION] += np.sqrt(ax * ax + ay * ay)
            social[w, i, JERK2] += jx * jx + jy * jy if robot_steps[w, i] >= 2 else F32(0.0)
            social[w, i, INTRUSIONS] += F32(1.0) if intruding else F32(0.0)
            social[w, i, TTC_MIN] = min(social[w, i, TTC_MIN], ttc)
            social[w, i, DISTURBANCE] += disturbance[w]


# Each (world, robot) entry is summed by one iteration alone, so the twin's sums are the serial
# kernel's bit for bit; it pays from PARALLEL_MIN_BATCH worlds (~1 ms a step serial at 4096).
social_kernel_parallel = numba.njit(parallel=True, cache=True)(social_kernel.py_func)

SOCIAL = Social()
