"""The fused step: small world batches stepped by compiled kernels, equal bit for bit to the batched torch step.

Why: a batched step (:meth:`CrowdWorld.step`) is ~120 small torch ops; at B = 1 each costs microseconds of
dispatch while the arithmetic of the whole step is a few microseconds, so one world (the PettingZoo view,
any caller that does not batch) paid ~0.7 ms a step for ~0.03 ms of ORCA. Profiled (``cProfile``, B = 1,
20 ORCA pedestrians): the time is spread over the step's own torch calls (norms, ``cdist``, ``where``,
``cat``), the observation writer (``topk``, gathers), the motion noise (``searchsorted``, ``tensor``),
the clearances and the episode records, none above 20 %; the pedestrian kernel is ~2 %. Caching
allocations or fusing a few torch ops cannot remove ~100 dispatches, so this path replaces them by
two numba kernels around the pedestrian model's own numba kernel (the same compiled formula as the
batched path): :func:`_advance` (noise applied, robot dynamics, integration, walls, headings) and
:func:`_evaluate` (clearances, collisions, rewards, returns, timeouts, arrivals, observations).

Identical results, on purpose rather than by luck:

* The random numbers are drawn by torch from the world's generator, in the order and shapes of the
  batched step (``rand (B, P)`` then ``randn (B, P, 2)``); the rare branches that draw more (new goals
  of arrived pedestrians, robot respawns) and the episode records run the world's own torch code, and
  only in the steps where they happen.
* The kernels compute in float32 with the float32-rounded constants torch uses (a tensor op with a
  Python scalar rounds the scalar to the tensor's dtype) and in the same order of operations; torch's
  2-norms and ``cdist`` (up to 25 x 25 points) compute ``sqrt(fma(y, y, x * x))``, so do the kernels.
* What the kernels cannot reproduce is left to torch: cos / sin (SLEEF on the CPU) of the unicycle's
  heading and of the robot frame, each one op on a (B, R) tensor, and ``cdist`` beyond 25 agents (a
  matrix product). ``atan2`` of the strided velocity views is the C library's in torch, as in numba.
* Ties between equally near obstacles keep the lower agent index (``topk`` gives no order), and empty
  observation slots hold +0 where torch may write -0: equal values either way.

The tests (``tests/test_fast_world.py``) run whole episodes both ways and compare every output and the
generator state. Worlds the fused path does not cover step on the batched path (:func:`unsupported`):
external or learned pedestrians, mixtures of drivers, a torch pedestrian backend, another device or
dtype, and controls that need gradients.

Which path runs is ``WorldConfig.step_path`` (:data:`~marl_crowd.config.STEP_PATHS`): ``"auto"``
fuses batches of at most :data:`FUSED_MAX_WORLDS` worlds when supported, ``"fused"`` always (an
unsupported world is an error), ``"batched"`` never.
"""

from __future__ import annotations

import copy
import math
from typing import TYPE_CHECKING

import numba
import numpy as np
import torch
from numba.core import types
from numba.core.extending import intrinsic
from torch import Tensor

from marl_crowd.dynamics import safe_speed
from marl_crowd.metrics import EpisodeRecords
from marl_crowd.policies.pedestrians import ORCA, SocialForce
from marl_crowd.policies.pedestrians import orca as orca_module
from marl_crowd.policies.pedestrians import sfm as sfm_module
from marl_crowd.policies.pedestrians.backends import use_torch

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld, StepResult

#: Batches of up to this many worlds take the fused path under ``step_path="auto"``. Measured with
#: ``scripts/bench_world.py --pedestrian-policy sfm orca --step-path batched fused`` (1 thread, 20
#: pedestrians, a loaded 2-core machine): fused/batched world-steps/s 5.6x (sfm) / 5.9x (orca) at B = 1,
#: 1.7x / 1.8x at B = 16, 1.2x / 1.4x at B = 64, 1.4x / 1.1x at B = 128. The fused kernels loop over the
#: worlds on one thread while the batched path's pedestrian kernels go parallel from 16 (orca) / 64 (sfm)
#: worlds, so the switch stays at 64, below which the fused path won at every measured size.
FUSED_MAX_WORLDS = 64

#: torch's ``cdist`` switches to a matrix product (other rounding) above this many points per side.
CDIST_DIRECT_MAX = 25

_F = np.float32
_EPS_SPEED, _MOVING, _INF = _F(1e-12), _F(1e-6), _F(np.inf)
_SAFE_SPEED = _F(safe_speed(torch.float32))  # shrink_huge's threshold

# Indices into the float32 parameter vector of the kernels.
(
    P_DT,
    P_VMAX,
    P_WMAX,
    P_WALL,
    P_GATE,
    P_GOAL_RADIUS,
    P_SENSING,
    P_DISCOUNT,
    P_GOAL,
    P_COLLISION,
    P_PROGRESS,
    P_ROT,
    P_BACK,
    P_DISC_DIST,
    P_DISC_W,
    P_SCALE,
    P_BOUND,
    P_STEP_PENALTY,
    P_DIVISOR,
    P_INTRUSION,
    P_PI,
    P_TWO_PI,
) = range(22)
# Indices into the int64 flags vector.
(
    F_UNICYCLE,
    F_NOISE,
    F_GATE,
    F_CLIP,
    F_CODE_REWARD,
    F_DISCOMFORT,
    F_HORIZON,
    F_MAX_STEPS,
    F_K,
    F_K_ROBOTS,
    F_ROBOT_FRAME,
    F_DIST_GIVEN,
    F_CODE_HEADING,
) = range(13)


@intrinsic
def _fma(typingctx, a, b, c):
    """float32 a * b + c rounded once (what torch's vectorised 2-norm reduction computes)."""
    sig = types.float32(types.float32, types.float32, types.float32)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


@numba.njit(cache=True)
def _norm(x, y):
    return np.sqrt(_fma(y, y, x * x))


# The batched path's SFM kernel is parallel; its serial twin (same source, same float semantics) saves
# the thread-pool launch on small batches.
_social_force_serial = numba.njit(cache=True)(sfm_module._social_force_kernel.py_func)


def unsupported(world: CrowdWorld) -> str | None:
    """Why ``world`` cannot take the fused step (None when it can)."""
    if world.device.type != "cpu" or world.positions.dtype != torch.float32:
        return f"the fused step runs float32 CPU worlds, this one is {world.positions.dtype} on {world.device}"
    if world.external_pedestrians:
        return "external pedestrians step on the batched path"
    if not world.robot_model.fused:
        return f"the fused step has no twin of the {world.robot_model.name} robot model; the batched path steps it"
    if len(world.drivers) != 1 or type(world.drivers[0].policy) not in (SocialForce, ORCA):
        return "the fused step drives one scripted model (sfm or orca) for the whole crowd"
    policy = world.drivers[0].policy
    if use_torch(policy.config.backend, world.device):
        return "the pedestrian model is configured for its torch backend"
    return None


class FusedStep:
    """Steps a :class:`~marl_crowd.world.CrowdWorld` (built for its current config) on the fused path."""

    def __init__(self, world: CrowdWorld) -> None:
        reason = unsupported(world)
        if reason is not None:
            raise ValueError(f"step_path='fused' cannot step this world: {reason}")
        from marl_crowd.rewards import CODE_COLLISION, CODE_DIVISOR, CODE_PROGRESS_WEIGHT, CODE_STEP_PENALTY

        self.world = world
        cfg, R = world.config, world.num_robots
        noise, reward, obs = cfg.motion_noise, cfg.reward, cfg.observation
        self.policy = world.drivers[0].policy
        wall, gate = world.wall_half_extent, world.noise_goal_gate
        code = reward.set == "paper_code"
        k_p = CODE_PROGRESS_WEIGHT[world.robot_model.steers]
        collision = CODE_COLLISION / CODE_DIVISOR if code else reward.collision * reward.scale
        params = np.zeros(22, dtype=np.float32)
        params[[P_DT, P_VMAX, P_WMAX, P_WALL, P_GATE, P_GOAL_RADIUS, P_SENSING, P_DISCOUNT]] = [
            cfg.dt,
            cfg.robot.v_max,
            cfg.robot.omega_max,
            math.inf if wall is None else wall,
            gate or 0.0,
            cfg.robot.goal_radius,
            obs.sensing_radius,
            cfg.discount,
        ]
        params[[P_GOAL, P_COLLISION, P_PROGRESS, P_ROT, P_BACK, P_DISC_DIST, P_DISC_W, P_SCALE]] = (
            [20.0, -20.0, k_p, 4.5, 0.1, 0.25, 10.0, 1.0]
            if code
            else [
                reward.goal,
                reward.collision,
                reward.progress_weight,
                reward.rotation_weight,
                reward.backward_weight,
                reward.discomfort_distance,
                reward.discomfort_weight,
                reward.scale,
            ]
        )
        params[[P_BOUND, P_STEP_PENALTY, P_DIVISOR, P_INTRUSION, P_PI, P_TWO_PI]] = [
            cfg.dt * cfg.robot.v_max * k_p,
            CODE_STEP_PENALTY,
            CODE_DIVISOR,
            collision,
            math.pi,
            2 * math.pi,
        ]
        self.params = params
        discomfort = code or (reward.discomfort_weight > 0 and reward.discomfort_distance > 0)
        self.flags = np.array(
            [
                world.robot_model.steers,  # the fused twins are the single integrator's and the unicycle's
                noise.enabled,
                gate is not None,
                world.clip_noise_to_preferred_speed,
                code,
                discomfort,
                reward.future_intrusion_steps,
                cfg.max_steps,
                obs.num_obstacles,
                obs.num_robot_obstacles,
                obs.frame == "robot",
                world.num_agents > CDIST_DIRECT_MAX,
                world.code_heading,
            ],
            dtype=np.int64,
        )
        # The GMM's mode table as the batched path computes it: float32 cumsum bounds, torch's cos / sin.
        weights = torch.tensor(noise.weights, dtype=torch.float32)
        angles = torch.tensor(noise.mode_angles, dtype=torch.float32)
        self.mode_bounds = torch.cumsum(weights, 0)[:-1].numpy().copy()
        self.mode_cos, self.mode_sin = torch.cos(angles).numpy().copy(), torch.sin(angles).numpy().copy()
        self.mode_stds = np.asarray(noise.stds, dtype=np.float32)
        self.arrival_tolerance = np.ascontiguousarray(world.pedestrian_goal_tolerance.numpy())
        self.first = self.policy.first_partner(world.crowd_state())
        if isinstance(self.policy, ORCA):
            self.orca_radii = orca_module.inflated_radii(world.radii.numpy(), self.policy.config.safety_space)
            _, first, neighbor_dist, max_neighbors, horizon, share, dt = self.policy._arguments(world.crowd_state())
            self.orca_arguments = (R, first, _F(neighbor_dist), max_neighbors, _F(horizon), _F(share), _F(dt))
        B, P = world.num_worlds, world.num_pedestrians
        self.unit = np.zeros((B, R), dtype=np.float32)  # cos / sin placeholders when torch gives none
        self.no_distances = np.zeros((B, R, 0), dtype=np.float32)
        self.draws = (torch.zeros(B, P), torch.zeros(B, P, 2))
        self.draw_views = tuple(draw.numpy() for draw in self.draws)
        self.views: dict[str, tuple[Tensor, np.ndarray]] = {}
        from marl_crowd.world import StepResult

        self.result_type = StepResult
        self.action_shape = torch.Size((B, R, 2))
        self.noise, self.unicycle = bool(self.flags[F_NOISE]), bool(self.flags[F_UNICYCLE])
        self.robot_frame, self.distances_given = bool(self.flags[F_ROBOT_FRAME]), bool(self.flags[F_DIST_GIVEN])
        # the records of a step in which no episode ended (their tensors are empty: nothing to share by mistake)
        self.no_episodes = EpisodeRecords(
            **{
                name: torch.empty(0, dtype=dtype)
                for name, dtype in (
                    ("world", torch.long),
                    ("robot", torch.long),
                    ("success", torch.bool),
                    ("collision", torch.bool),
                    ("timeout", torch.bool),
                    ("discounted_return", torch.float32),
                    ("time", torch.float32),
                    ("min_clearance", torch.float32),
                    ("collision_robot", torch.bool),
                    ("collision_pedestrian", torch.bool),
                )
            }
        )

    def __deepcopy__(self, memo: dict) -> FusedStep:
        # A numpy view copied by deepcopy is a new array, no longer a view of the copied tensor:
        # a copied world (the oracle steps one) would write its state into arrays nobody reads.
        # Copy everything else, and make the views anew on the copy's tensors.
        clone = object.__new__(FusedStep)
        memo[id(self)] = clone
        for key, value in self.__dict__.items():
            if key not in ("views", "draw_views"):
                setattr(clone, key, copy.deepcopy(value, memo))
        clone.views = {}
        clone.draw_views = tuple(draw.numpy() for draw in clone.draws)
        return clone

    def _nominal(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        present: np.ndarray,
        ped_goals: np.ndarray,
        ped_speeds: np.ndarray,
    ) -> np.ndarray:
        """(B, P, 2) nominal pedestrian velocities from the model's own kernel, called as the model calls it."""
        world, policy = self.world, self.policy
        B, R, dt = world.num_worlds, world.num_robots, world.config.dt
        out = np.empty(ped_goals.shape, dtype=np.float32)
        if isinstance(policy, SocialForce):
            c = policy.config
            if B < sfm_module.PARALLEL_MIN_WORLDS:
                _social_force_serial(
                    positions,
                    velocities,
                    world.radii.numpy(),
                    present,
                    ped_goals,
                    ped_speeds,
                    R,
                    self.first,
                    c.ki,
                    c.a,
                    c.b,
                    dt,
                    out,
                )
            else:
                return policy._numba(world.crowd_state()).numpy()
        else:
            kernel = orca_module.orca_kernel if B >= orca_module.PARALLEL_MIN_WORLDS else orca_module.orca_kernel_serial
            kernel(positions, velocities, self.orca_radii, present, ped_goals, ped_speeds, *self.orca_arguments, out)
        return out

    def _view(self, name: str) -> np.ndarray:
        """The numpy view of the world's tensor ``name``, made once per tensor object (``.numpy()`` costs
        a microsecond; the world swaps its state tensors each step)."""
        tensor = getattr(self.world, name)
        cached = self.views.get(name)
        if cached is None or cached[0] is not tensor:
            cached = self.views[name] = (tensor, tensor.numpy())
        return cached[1]

    def _set(self, name: str, array: np.ndarray) -> None:
        """Give the world a new state tensor ``name`` sharing ``array``."""
        tensor = torch.from_numpy(array)
        setattr(self.world, name, tensor)
        self.views[name] = (tensor, array)

    def step(self, robot_actions: Tensor) -> StepResult:
        """The batched step's result and state changes, for ``robot_actions`` (B, R, 2)."""
        # At B = 1 the kernels take ~20 us of a ~100 us step; the rest is Python, so this body
        # avoids what costs microseconds a call: allocations are made in blocks and tensors unbound
        # in one call (iterating a tensor goes through torch's Python-level __iter__).
        world, view = self.world, self._view
        R, P, B = world.num_robots, world.num_pedestrians, world.num_worlds
        actions = self._actions(robot_actions)
        positions, velocities, headings, goals = view("positions"), view("velocities"), view("headings"), view("goals")
        present, radii = view("present"), view("radii")
        ped_goals = np.ascontiguousarray(goals[:, R:])
        ped_speeds = np.ascontiguousarray(view("preferred_speeds")[:, R:])
        nominal = self._nominal(positions, velocities, present, ped_goals, ped_speeds) if P else ped_goals * 0
        if self.noise:  # the batched path's draws: rand (B, P), then randn (B, P, 2)
            torch.rand((B, P), generator=world.generator, out=self.draws[0])
            torch.randn((B, P, 2), generator=world.generator, out=self.draws[1])
        cos = sin = self.unit
        if self.unicycle:
            heading = world.headings[:, :R]
            cos, sin = torch.cos(heading).numpy(), torch.sin(heading).numpy()
        N = positions.shape[1]
        block = np.empty(B * (5 * N + 3 * R), dtype=np.float32)  # the new state, then the previous distances
        new_positions = block[: 2 * B * N].reshape(B, N, 2)
        new_velocities = block[2 * B * N : 4 * B * N].reshape(B, N, 2)
        new_headings = block[4 * B * N : 5 * B * N].reshape(B, N)
        controls = block[5 * B * N : 5 * B * N + 2 * B * R].reshape(B, R, 2)
        previous_distance = block[5 * B * N + 2 * B * R :].reshape(B, R)
        if not _advance(
            positions,
            velocities,
            headings,
            goals,
            ped_speeds,
            radii,
            nominal,
            *self.draw_views,
            self.mode_bounds,
            self.mode_cos,
            self.mode_sin,
            self.mode_stds,
            actions,
            present,
            cos,
            sin,
            self.params,
            self.flags,
            new_positions,
            new_velocities,
            new_headings,
            controls,
            previous_distance,
        ):
            world._check_actions("robot_actions", robot_actions, R)  # raises, naming the non-finite entry
        set_state = self._set
        set_state("positions", new_positions)
        set_state("velocities", new_velocities)
        set_state("headings", new_headings)
        set_state("controls", controls)

        distances = self.no_distances
        if self.distances_given:
            distances = torch.cdist(world.positions[:, :R], world.positions).numpy()
        cos = sin = self.unit
        if self.robot_frame:
            theta = world.headings[:, :R]
            cos, sin = torch.cos(-theta).numpy(), torch.sin(-theta).numpy()
        floats = np.empty((4, B, R), dtype=np.float32)  # rewards, clearance, discounts, min clearance
        # hit robot, hit pedestrian, reached, timeout, ended, terminated (B, R) each; arrived (B, P); world done (B,)
        flags = np.zeros(6 * B * R + B * P + B, dtype=np.bool_)
        outcome, arrived = flags[: 6 * B * R].reshape(6, B, R), flags[6 * B * R : 6 * B * R + B * P].reshape(B, P)
        world_done = flags[6 * B * R + B * P :]
        observations = np.zeros((B, R, world.layout.size), dtype=np.float32)
        counts = _evaluate(
            new_positions,
            new_velocities,
            new_headings,
            goals,
            radii,
            present,
            controls,
            previous_distance,
            view("robot_steps"),
            view("steps"),
            view("returns"),
            view("discounts"),
            view("min_clearance"),
            self.arrival_tolerance,
            distances,
            cos,
            sin,
            self.params,
            self.flags,
            floats,
            outcome,
            arrived,
            world_done,
            observations,
        )
        rewards, clearance, discounts, min_clearance = torch.from_numpy(floats).unbind(0)
        world.discounts, world.min_clearance = discounts, min_clearance
        self.views["discounts"], self.views["min_clearance"] = (discounts, floats[2]), (min_clearance, floats[3])
        hit_robot, hit_pedestrian, reached, timeout, ended, terminated = torch.from_numpy(outcome).unbind(0)
        episodes = world._records(ended, reached, hit_robot, hit_pedestrian, timeout) if counts[0] else self.no_episodes
        if counts[1]:
            world._redraw_arrived_goals(torch.from_numpy(arrived))
        observations_t, world_done_t = torch.from_numpy(observations), torch.from_numpy(world_done)
        if counts[0] and world.respawns_robots:
            # the kernel took ended robots out of present, as the batched step does before this
            timeout = timeout | world._respawn_or_end_round(ended)
            observations_t, world_done_t = world.observations(), ~world.present[:, :R].any(dim=1)
        return self.result_type(observations_t, rewards, terminated, timeout, world_done_t, episodes, clearance)

    def _actions(self, robot_actions: Tensor) -> np.ndarray:
        """(B, R, 2) float32 controls (the kernel checks that they are finite); other dtypes, devices or shapes go
        through the batched step's check, which converts or refuses them."""
        if not (
            type(robot_actions) is Tensor
            and robot_actions.dtype is torch.float32
            and robot_actions.is_cpu
            and robot_actions.shape == self.action_shape
        ):
            robot_actions = self.world._check_actions("robot_actions", robot_actions, self.world.num_robots)
        return robot_actions.detach().numpy() if robot_actions.requires_grad else robot_actions.numpy()


@numba.njit(cache=True)
def _shrunk(x, y):
    """shrink_huge: (x, y) divided down to ``_SAFE_SPEED`` where its norm would overflow, as torch computes it."""
    largest = max(abs(x), abs(y))
    if largest > _SAFE_SPEED:
        excess = largest / _SAFE_SPEED
        return x / excess, y / excess
    return x, y


@numba.njit(cache=True)
def _saturated(x, y, limit):
    """saturate_speed: (x, y) scaled down to at most ``limit`` m/s, float32 as torch computes it."""
    scale = min(limit / max(_norm(x, y), _EPS_SPEED), _F(1.0))
    return x * scale, y * scale


@numba.njit(cache=True)
def _advance(
    positions,
    velocities,
    headings,
    goals,
    ped_speeds,
    radii,
    nominal,
    draw,
    gaussian,
    bounds,
    mode_cos,
    mode_sin,
    mode_stds,
    actions,
    present,
    cos,
    sin,
    params,
    flags,
    new_positions,
    new_velocities,
    new_headings,
    controls,
    previous_distance,
):
    """Motion noise, robot dynamics, integration, walls and headings of one step (world.py's formulas).
    Returns False, having done nothing, when a control is not finite."""
    B, N = headings.shape
    for a in actions.ravel():
        if not np.isfinite(a):
            return False
    R = actions.shape[1]
    dt, wall = params[P_DT], params[P_WALL]
    v_max, w_max = params[P_VMAX], params[P_WMAX]
    for w in range(B):
        for i in range(R):
            previous_distance[w, i] = _norm(positions[w, i, 0] - goals[w, i, 0], positions[w, i, 1] - goals[w, i, 1])
            on = _F(1.0) if present[w, i] else _F(0.0)
            ux, uy = actions[w, i, 0] * on, actions[w, i, 1] * on
            if flags[F_UNICYCLE]:
                v, omega = min(max(ux, -v_max), v_max), min(max(uy, -w_max), w_max)
                vx, vy = v * cos[w, i], v * sin[w, i]
                turned = headings[w, i] + dt * omega + params[P_PI]
                wrapped = _F(np.fmod(turned, params[P_TWO_PI]))  # torch.remainder's floating rule
                if wrapped != 0 and (wrapped < 0) != (params[P_TWO_PI] < 0):
                    wrapped += params[P_TWO_PI]
                new_headings[w, i] = wrapped - params[P_PI]
                controls[w, i, 0], controls[w, i, 1] = v, omega
            else:
                vx, vy = _saturated(*_shrunk(ux, uy), v_max)
                moving = _norm(vx, vy) > _MOVING
                if flags[F_CODE_HEADING]:  # the authors' code's theta (RobotConfig.heading)
                    new_headings[w, i] = _F(0.0)
                else:
                    new_headings[w, i] = math.atan2(vy, vx) if moving else headings[w, i]
                controls[w, i, 0], controls[w, i, 1] = vx, vy
            new_velocities[w, i, 0], new_velocities[w, i, 1] = vx, vy
            new_positions[w, i, 0] = min(max(positions[w, i, 0] + dt * vx, -wall), wall)
            new_positions[w, i, 1] = min(max(positions[w, i, 1] + dt * vy, -wall), wall)
        for p in range(N - R):
            i = R + p
            nx, ny = nominal[w, p, 0], nominal[w, p, 1]
            ex, ey = nx, ny
            if flags[F_NOISE]:
                mode = 0
                for m in range(bounds.shape[0]):
                    if bounds[m] <= draw[w, p]:
                        mode = m + 1
                c, s, std = mode_cos[mode], mode_sin[mode], mode_stds[mode]
                ex = c * nx - s * ny + std * gaussian[w, p, 0]
                ey = s * nx + c * ny + std * gaussian[w, p, 1]
                if flags[F_GATE]:
                    far = (
                        _norm(positions[w, i, 0] - goals[w, i, 0], positions[w, i, 1] - goals[w, i, 1])
                        >= params[P_GATE] * radii[w, i]
                    )
                    if not far:
                        ex, ey = nx, ny
                if flags[F_CLIP]:
                    ex, ey = _saturated(ex, ey, ped_speeds[w, p])
            new_velocities[w, i, 0], new_velocities[w, i, 1] = ex, ey
            new_positions[w, i, 0] = min(max(positions[w, i, 0] + dt * ex, -wall), wall)
            new_positions[w, i, 1] = min(max(positions[w, i, 1] + dt * ey, -wall), wall)
            new_headings[w, i] = math.atan2(ey, ex) if _norm(ex, ey) > _MOVING else headings[w, i]
    return True


@numba.njit(cache=True)
def _distance(positions, distances, w, i, j):
    """Centre distance robot i -> agent j as torch's cdist gives it."""
    if distances.shape[2] > 0:
        return distances[w, i, j]
    return _norm(positions[w, i, 0] - positions[w, j, 0], positions[w, i, 1] - positions[w, j, 1])


@numba.njit(cache=True)
def _robot_reward(params, flags, unicycle, reached, collided, previous, distance, clearance, v, omega):
    """rewards.robot_reward of one robot (before the intrusion penalty and the activity mask)."""
    dt = params[P_DT]
    progress = params[P_PROGRESS] * (previous - distance)
    code = flags[F_CODE_REWARD]
    if code:
        progress = min(max(progress, -params[P_BOUND]), params[P_BOUND])
        if clearance < params[P_DISC_DIST]:
            progress = params[P_DISC_W] * (clearance - params[P_DISC_DIST]) * dt
    reward = params[P_COLLISION] if collided else (params[P_GOAL] if reached else progress)
    if unicycle:
        if code:
            v, omega = min(max(v, -params[P_VMAX]), params[P_VMAX]), min(max(omega, -params[P_WMAX]), params[P_WMAX])
        turn = omega * dt
        reward = reward - params[P_ROT] * (turn * turn)
        reward = reward - params[P_BACK] * (-v if v < 0 else _F(0.0))
    if code:
        return (reward + params[P_STEP_PENALTY]) / params[P_DIVISOR]
    if flags[F_DISCOMFORT]:
        too_close = clearance < params[P_DISC_DIST] and not collided
        discomfort = params[P_DISC_W] * (clearance - params[P_DISC_DIST]) * dt
        reward = reward + (discomfort if too_close else _F(0.0))
    return reward * params[P_SCALE]


@numba.njit(cache=True)
def _intrusion(positions, velocities, radii, present, params, horizon, w, i):
    """rewards.intrusion_penalty of robot i: the earliest predicted overlap's share of the collision penalty."""
    penalty = _F(0.0)
    dt = params[P_DT]
    for k in range(horizon):
        step = _F(k + 1)
        ahead = dt * step
        share = params[P_INTRUSION] / _F(2.0 ** (k + 2))
        intrudes = False
        for j in range(positions.shape[1]):
            if j == i or not present[w, j]:
                continue
            fx = positions[w, j, 0] + ahead * velocities[w, j, 0]
            fy = positions[w, j, 1] + ahead * velocities[w, j, 1]
            if _norm(fx - positions[w, i, 0], fy - positions[w, i, 1]) < radii[w, i] + radii[w, j]:
                intrudes = True
        penalty = min(penalty, share if intrudes else _F(0.0))
    return penalty


@numba.njit(cache=True)
def _nearest(positions, present, distances, params, w, i, lo, hi, k, index, found):
    """The up to k nearest present agents of [lo, hi) other than i within the sensing radius, nearest first
    (ties: the lower index), written to ``index`` / ``found`` (their distances); returns how many."""
    count = 0
    for j in range(lo, hi):
        if j == i or not present[w, j]:
            continue
        d = _distance(positions, distances, w, i, j)
        if not d <= params[P_SENSING] or (count == k and not d < found[k - 1]):
            continue
        slot = min(count, k - 1)  # insertion into the sorted prefix, dropping the farthest when full
        while slot > 0 and found[slot - 1] > d:
            found[slot], index[slot] = found[slot - 1], index[slot - 1]
            slot -= 1
        found[slot], index[slot] = d, j
        count = min(count + 1, k)
    return count


@numba.njit(cache=True)
def _evaluate(
    positions,
    velocities,
    headings,
    goals,
    radii,
    present,
    controls,
    previous_distance,
    robot_steps,
    steps,
    returns,
    old_discounts,
    old_min_clearance,
    arrival_tolerance,
    distances,
    cos,
    sin,
    params,
    flags,
    floats,
    outcome,
    arrived,
    world_done,
    observations,
):
    """Clearances, collisions, rewards, returns, timeouts, arrivals and observations after the move.

    Writes ``floats`` (rewards, clearance, discounts, min clearance) (4, B, R), ``outcome`` (hit robot, hit
    pedestrian, reached, timeout, ended, terminated) (6, B, R), ``arrived`` (B, P), ``world_done`` (B,) and
    ``observations``; updates ``robot_steps``, ``steps``, ``returns`` and the robots' ``present`` in place.
    Returns (robots whose episode ended, pedestrians that arrived)."""
    rewards, clearance, discounts, min_clearance = floats[0], floats[1], floats[2], floats[3]
    B, N = headings.shape
    R = controls.shape[1]
    unicycle = flags[F_UNICYCLE] != 0
    ended_count, arrived_count = 0, 0
    K, K_robots = flags[F_K], flags[F_K_ROBOTS]
    index, found = np.zeros(K, dtype=np.int64), np.zeros(K, dtype=np.float32)
    for w in range(B):
        steps[w] += 1
        for i in range(R):
            robot_steps[w, i] += 1
            to_robots, to_pedestrians = _INF, _INF
            for j in range(N):
                if j == i or not present[w, j]:
                    continue
                gap = _distance(positions, distances, w, i, j) - radii[w, i] - radii[w, j]
                if j < R:
                    to_robots = min(to_robots, gap)
                else:
                    to_pedestrians = min(to_pedestrians, gap)
            clear = min(to_robots, to_pedestrians)
            active = present[w, i]
            distance = _norm(positions[w, i, 0] - goals[w, i, 0], positions[w, i, 1] - goals[w, i, 1])
            hit_robot, hit_pedestrian = active and to_robots <= 0, active and to_pedestrians <= 0
            collided = hit_robot or hit_pedestrian
            reached = active and not collided and distance < params[P_GOAL_RADIUS]
            reward = _robot_reward(
                params,
                flags,
                unicycle,
                reached,
                collided,
                previous_distance[w, i],
                distance,
                clear,
                controls[w, i, 0],
                controls[w, i, 1],
            )
            penalty = _intrusion(positions, velocities, radii, present, params, flags[F_HORIZON], w, i)
            reward = (reward + penalty) * (_F(1.0) if active else _F(0.0))
            rewards[w, i], clearance[w, i] = reward, clear
            returns[w, i] = returns[w, i] + old_discounts[w, i] * reward
            discounts[w, i] = old_discounts[w, i] * params[P_DISCOUNT] if active else old_discounts[w, i]
            min_clearance[w, i] = min(old_min_clearance[w, i], clear) if active else old_min_clearance[w, i]
            timeout = active and not collided and not reached and robot_steps[w, i] >= flags[F_MAX_STEPS]
            outcome[0, w, i], outcome[1, w, i], outcome[2, w, i] = hit_robot, hit_pedestrian, reached
            outcome[3, w, i], outcome[4, w, i] = timeout, collided or reached or timeout
            outcome[5, w, i] = collided or reached
        world_done[w] = True
        for i in range(R):
            if outcome[4, w, i]:
                present[w, i] = False
                ended_count += 1
            world_done[w] &= not present[w, i]
        for p in range(N - R):
            i = R + p
            distance = _norm(positions[w, i, 0] - goals[w, i, 0], positions[w, i, 1] - goals[w, i, 1])
            if distance < arrival_tolerance[w, p]:
                arrived[w, p] = True
                arrived_count += 1
        for i in range(R):
            _observe(
                positions,
                velocities,
                headings,
                goals,
                radii,
                present,
                distances,
                cos,
                sin,
                params,
                flags,
                w,
                i,
                K,
                K_robots,
                index,
                found,
                observations[w, i],
            )
    return ended_count, arrived_count


@numba.njit(cache=True)
def _observe(
    positions,
    velocities,
    headings,
    goals,
    radii,
    present,
    distances,
    cos,
    sin,
    params,
    flags,
    w,
    i,
    K,
    K_robots,
    index,
    found,
    out,
):
    """robot_observations of robot i of world w into ``out`` (8 + 6 K,) zeros."""
    R = cos.shape[1]
    N = headings.shape[1]
    px, py = positions[w, i, 0], positions[w, i, 1]
    gx, gy, vx, vy = goals[w, i, 0], goals[w, i, 1], velocities[w, i, 0], velocities[w, i, 1]
    frame = flags[F_ROBOT_FRAME] != 0
    c, s = cos[w, i], sin[w, i]
    if frame:
        gx, gy = gx - px, gy - py
        gx, gy = c * gx - s * gy, s * gx + c * gy
        vx, vy = c * vx - s * vy, s * vx + c * vy
        out[6] = 0.0
    else:
        out[0], out[1], out[6] = px, py, headings[w, i]
    out[2], out[3], out[4], out[5], out[7] = gx, gy, vx, vy, radii[w, i]
    if K_robots == 0:
        _fill_slots(
            positions, velocities, radii, present, distances, params, w, i, 0, N, K, 0, frame, c, s, index, found, out
        )
    else:  # pedestrians first, then the slots kept for robots
        _fill_slots(
            positions,
            velocities,
            radii,
            present,
            distances,
            params,
            w,
            i,
            R,
            N,
            K - K_robots,
            0,
            frame,
            c,
            s,
            index,
            found,
            out,
        )
        _fill_slots(
            positions,
            velocities,
            radii,
            present,
            distances,
            params,
            w,
            i,
            0,
            R,
            K_robots,
            K - K_robots,
            frame,
            c,
            s,
            index,
            found,
            out,
        )


@numba.njit(cache=True)
def _fill_slots(
    positions,
    velocities,
    radii,
    present,
    distances,
    params,
    w,
    i,
    lo,
    hi,
    k,
    first_slot,
    frame,
    c,
    s,
    index,
    found,
    out,
):
    """Obstacle slots first_slot.. of robot i: its k nearest agents of [lo, hi), as robot_observations writes them."""
    px, py = positions[w, i, 0], positions[w, i, 1]
    count = _nearest(positions, present, distances, params, w, i, lo, hi, k, index, found)
    for slot in range(count):
        j = index[slot]
        ox, oy = positions[w, j, 0], positions[w, j, 1]
        ovx, ovy = velocities[w, j, 0], velocities[w, j, 1]
        if frame:
            ox, oy = ox - px, oy - py
            ox, oy = c * ox - s * oy, s * ox + c * oy
            ovx, ovy = c * ovx - s * ovy, s * ovx + c * ovy
        base = 8 + 6 * (first_slot + slot)
        out[base], out[base + 1], out[base + 2], out[base + 3] = ox, oy, ovx, ovy
        out[base + 4], out[base + 5] = radii[w, j], 1.0
