"""The ORCA robot (paper Table I: Alonso-Mora et al. 2013, RVO2's ORCA): avoid what it observes.

The robot is an ORCA agent (van den Berg et al. 2011) whose neighbours are the K agents of its
observation (pedestrians and other robots, the masked slots). They are not assumed to react to it,
so it takes the whole avoidance on itself: each half-plane is pushed the full way out of the
velocity obstacle (``responsibility=1``: ``u`` instead of RVO2's reciprocal ``u / 2``, the rule of
van den Berg et al. for a neighbour that does not respond). ``responsibility=0.5`` gives RVO2's own
reciprocal line, as when the robot is one more agent of an RVO2 simulation (CrowdNav's ORCA robot).
Other robots in view are avoided the same way (each robot then takes the whole avoidance).

One step, for every robot, from its observation alone:

* preferred velocity ``v_max`` toward the goal (zero at the goal); with ``slowdown_distance`` d > 0
  its speed is ``v_max * min(1, |goal - p| / d)`` (CrowdNav slows within the last metre; the
  default 0 does not slow down);
* neighbours: the observed agents strictly within ``neighbor_dist`` of the robot, the
  ``max_neighbors`` nearest of them (None: all), nearest first -- RVO2's selection;
* one ORCA half-plane per neighbour from the current positions, the observed velocities (with
  ``neighbor_velocity="zero"``: none, every neighbour taken as standing) and the radii plus
  ``safety_space`` each (time horizon ``time_horizon``; overlapping agents separate
  within the world's step ``dt``), then RVO2's linear program 2 over the disc of radius ``v_max``,
  and its linear program 3 (least violation) when the half-planes conflict; a result faster than
  ``v_max`` (float32 rounding in LP3, up to ~0.2 m/s in dense overlapping scenes, RVO2's as
  well) is scaled back to ``v_max``.

The half-plane and the linear programs are the compiled ones of the ORCA pedestrians
(:mod:`marl_crowd.policies.pedestrians._orca_kernels`, float32 in RVO2's order of operations), run here in
one numba kernel parallel over robots; tensors on another device go through the CPU.

Controls:

* single integrator: the ORCA velocity ``v*`` itself, ``[v_x, v_y]`` (``|v*| <= v_max``);
* unicycle: ``v*`` tracked by heading error ``e = wrap(atan2(v*_y, v*_x) - theta)``,
  ``omega = clip(heading_gain * e, +-omega_max)`` (``heading_gain`` 4.0 1/s, the k_omega of the
  paper's code's ``NominalController``) and ``v = clip(|v*| cos e, 0, v_max)``: the projection of
  ``v*`` on the heading, never backwards. With ``allow_reverse`` the robot turns toward ``v*`` or
  ``-v*``, whichever is nearer (``e`` wrapped into [-pi/2, pi/2]), and ``v = |v*| cos(angle between
  v* and the heading)`` may be negative, clipped to ``+-v_max``. When ``|v*| < 1e-6`` m/s the
  robot stands: ``v = omega = 0``. The ORCA velocity of a unicycle starts from its observed
  velocity ``v (cos theta, sin theta)``.

Observation frame: ``world`` for both models; the unicycle also runs on ``robot``-frame
observations (its controls do not depend on the frame; ORCA is rotation-invariant up to float32
rounding). A single integrator's controls are world-frame velocities, which the robot frame
cannot give (it hides the heading).

Static geometry: bound to worlds (``bind``, :func:`~marl_crowd.policies.robots.base.bind_worlds`, as the
evaluation protocol, the viewer and the benchmark do), the robot also avoids their segments (the map,
known beforehand) with RVO2's obstacle lines over ``time_horizon_obst``, computed before the agents'
lines and kept hard by linear program 3 -- the ORCA pedestrians' obstacle algorithm
(:func:`~marl_crowd.policies.pedestrians._orca_kernels.obstacle_lines`). Unbound, it sees no geometry.
Geometry needs world-frame observations.

ORCA is stateless: :meth:`ORCARobot.reset` has nothing to forget, and :attr:`safety_pass` is None.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any

import numba
import numpy as np
import torch
from torch import Tensor

from marl_crowd.policies.observation import RobotObservation, split_observation
from marl_crowd.policies.pedestrians._orca_kernels import linear_program2, linear_program3, obstacle_lines, orca_line
from marl_crowd.policies.pedestrians.orca import ObstacleCache, ORCAConfig, inflated_radii
from marl_crowd.policies.robot_models import robot_model
from marl_crowd.policies.robots.base import Controller, ControllerContext
from marl_crowd.safety.qp._parallel import launch

_ZERO, _ONE, _TINY = np.float32(0.0), np.float32(1.0), np.float32(1e-9)
#: What the robot takes as its neighbours' velocities (``ORCARobot``'s ``neighbor_velocity``).
NEIGHBOR_VELOCITIES = ("observed", "zero")
#: Below this ORCA speed (m/s) a unicycle has no direction to track and stands.
STAND_SPEED = 1e-6


class ORCARobot(Controller):
    """The ORCA robot baseline; see the module docstring.

    Options (defaults of the pedestrians' :class:`~marl_crowd.policies.pedestrians.orca.ORCAConfig` where
    they share a meaning):
        neighbor_dist: metres (10); observed agents at this distance or farther are ignored.
        max_neighbors: how many of the nearest observed agents are avoided (None: all K slots).
        time_horizon: seconds (5) over which collisions are avoided.
        safety_space: metres (0.1) added to every radius, the robot's included.
        responsibility: the robot's share of each avoidance, in (0, 1]: 1 (default) when the
            observed agents do not react to it, 0.5 for RVO2's reciprocal split.
        slowdown_distance: metres (0: never) within which the preferred speed falls linearly to 0
            at the goal.
        heading_gain: 1/s (4.0), the unicycle's heading gain k_omega.
        allow_reverse: whether the unicycle may drive backwards (default False).
        neighbor_velocity: "observed" (default) or "zero": the neighbours' velocities in the
            half-planes are taken as zero, as if every observed agent stood still -- the one change
            found to bring the authors' ORCA near Table I's 50.2 % (docs/baselines.md); nothing in
            their code does it.
        time_horizon_obst: seconds (5) over which collisions with the bound worlds' static
            geometry are avoided.
    """

    def __init__(
        self,
        context: ControllerContext,
        neighbor_dist: float = ORCAConfig.neighbor_dist,
        max_neighbors: int | None = ORCAConfig.max_neighbors,
        time_horizon: float = ORCAConfig.time_horizon,
        safety_space: float = ORCAConfig.safety_space,
        responsibility: float = 1.0,
        slowdown_distance: float = 0.0,
        heading_gain: float = 4.0,
        allow_reverse: bool = False,
        neighbor_velocity: str = "observed",
        time_horizon_obst: float = ORCAConfig.time_horizon_obst,
    ) -> None:
        layout, robot = context.layout, context.robot
        self.steers = robot_model(robot).steers
        if layout.frame != "world" and not self.steers:
            raise ValueError(
                "the ORCA robot with a single integrator needs observation_frame='world' (its controls "
                "are world-frame velocities, the robot frame hides the heading)"
            )
        if isinstance(max_neighbors, float) and max_neighbors.is_integer():
            max_neighbors = int(max_neighbors)
        checks = {
            "neighbor_dist": (neighbor_dist, _real(neighbor_dist) and neighbor_dist > 0, "> 0 metres"),
            "max_neighbors": (
                max_neighbors,
                max_neighbors is None
                or (isinstance(max_neighbors, int) and not isinstance(max_neighbors, bool) and max_neighbors >= 1),
                "None (all) or an integer >= 1",
            ),
            "time_horizon": (time_horizon, _real(time_horizon) and time_horizon > 0, "> 0 seconds"),
            "time_horizon_obst": (
                time_horizon_obst,
                _real(time_horizon_obst) and time_horizon_obst > 0,
                "> 0 seconds",
            ),
            "safety_space": (safety_space, _real(safety_space) and safety_space >= 0, ">= 0 metres"),
            "responsibility": (responsibility, _real(responsibility) and 0 < responsibility <= 1, "in (0, 1]"),
            "slowdown_distance": (
                slowdown_distance,
                _real(slowdown_distance) and slowdown_distance >= 0,
                ">= 0 metres",
            ),
            "heading_gain": (heading_gain, _real(heading_gain) and heading_gain > 0, "> 0 1/s"),
            "allow_reverse": (allow_reverse, isinstance(allow_reverse, bool), "True or False"),
            "neighbor_velocity": (
                neighbor_velocity,
                neighbor_velocity in NEIGHBOR_VELOCITIES,
                " or ".join(map(repr, NEIGHBOR_VELOCITIES)),
            ),
        }
        for name, (value, ok, allowed) in checks.items():
            if not ok:
                raise ValueError(f"ORCA robot option {name} must be {allowed}, got {value!r}")
        if not context.dt > 0:
            raise ValueError(f"the world's time step must be > 0 seconds, got {context.dt!r}")
        self.layout, self.robot, self.dt = layout, robot, context.dt
        self.neighbor_dist, self.max_neighbors, self.time_horizon = neighbor_dist, max_neighbors, time_horizon
        self.safety_space, self.responsibility, self.slowdown_distance = safety_space, responsibility, slowdown_distance
        self.heading_gain, self.allow_reverse, self.neighbor_velocity = heading_gain, allow_reverse, neighbor_velocity
        self.time_horizon_obst = time_horizon_obst
        self.worlds: list[Any] = []
        self.obstacles = ObstacleCache()

    def bind(self, worlds: Sequence[Any]) -> None:
        """Avoid the static segments of ``worlds`` (``CrowdWorld`` batches) too: observation row ``i``
        is their ``i``-th robot, world batch after world batch, each in ``(B, R)`` order."""
        worlds = list(worlds)
        for world in worlds:
            if not hasattr(world, "static_segments") or not hasattr(world, "num_robots"):
                raise TypeError(f"ORCA robot: bind takes CrowdWorld batches, got {type(world).__name__}")
        if any(world.num_segments for world in worlds) and self.layout.frame != "world":
            raise ValueError(
                "the ORCA robot avoids static geometry in world coordinates: it needs observation_frame='world'"
            )
        self.worlds = worlds

    def _segments(self, rows: int) -> tuple[np.ndarray, np.ndarray]:
        """The bound worlds' segments (rows, S, 2, 2) float32 m and mask (rows, S) per observation row."""
        S = max((world.num_segments for world in self.worlds), default=0)
        segments, mask = np.zeros((rows, S, 2, 2), np.float32), np.zeros((rows, S), np.bool_)
        if S == 0:
            return segments, mask
        bound = sum(world.num_worlds * world.num_robots for world in self.worlds)
        if bound != rows:
            raise ValueError(
                f"ORCA robot: {rows} observation rows, but the bound worlds have {bound} robots; bind the "
                "worlds these observations come from"
            )
        row = 0
        for world in self.worlds:
            R, n = world.num_robots, world.num_worlds * world.num_robots
            own = world.static_segments.detach().to("cpu", torch.float32).numpy()
            segments[row : row + n, : own.shape[1]] = np.repeat(own, R, axis=0)
            mask[row : row + n, : own.shape[1]] = np.repeat(world.static_segment_mask.cpu().numpy(), R, axis=0)
            row += n
        return segments, mask

    @torch.inference_mode()
    def __call__(self, observations: Tensor) -> Tensor:
        """observations (N, D) -> controls (N, 2)."""
        parts = split_observation(observations, self.layout)
        velocity = self.orca_velocities(parts)
        if not self.steers:
            controls = velocity
        else:
            controls = track_velocity(
                velocity,
                parts.heading.detach().to("cpu", torch.float32),
                self.robot.v_max,
                self.robot.omega_max,
                self.heading_gain,
                self.allow_reverse,
            )
        return controls.to(device=observations.device, dtype=observations.dtype)

    def orca_velocities(self, parts: RobotObservation) -> Tensor:
        """The ORCA velocities v* (N, 2) float32 on the CPU m/s of the robots ``parts`` (a
        :class:`~marl_crowd.policies.observation.RobotObservation`), in the observation's frame."""
        as_np = lambda t, dtype=torch.float32: np.ascontiguousarray(t.detach().to("cpu", dtype).numpy())  # noqa: E731
        f32 = np.float32
        position, goal = as_np(parts.position), as_np(parts.goal)
        n, k = parts.obstacle_mask.shape
        out = np.empty((n, 2), dtype=np.float32)
        if n == 0:
            return torch.from_numpy(out)
        max_neighbors = k if self.max_neighbors is None else min(self.max_neighbors, k)
        obstacle_vel = as_np(parts.obstacle_vel)
        if self.neighbor_velocity == "zero":
            obstacle_vel = np.zeros_like(obstacle_vel)
        launch(
            _orca_robots,
            n,
            position,
            as_np(parts.velocity),
            inflated_radii(as_np(parts.radius), self.safety_space),
            as_np(parts.obstacle_pos),
            obstacle_vel,
            inflated_radii(as_np(parts.obstacle_radius), self.safety_space),
            as_np(parts.obstacle_mask, torch.bool),
            preferred_velocities(position, goal, self.robot.v_max, self.slowdown_distance),
            self.obstacles(*self._segments(n)),
            f32(self.neighbor_dist),
            max_neighbors,
            f32(self.time_horizon),
            f32(self.time_horizon_obst),
            f32(self.responsibility),
            f32(self.dt),
            f32(self.robot.v_max),
            out,
        )
        return torch.from_numpy(out)


def track_velocity(
    velocity: Tensor, heading: Tensor, v_max: float, omega_max: float, heading_gain: float, allow_reverse: bool = False
) -> Tensor:
    """Unicycle controls (N, 2) ``[v, omega]`` tracking the velocities ``velocity`` (N, 2) m/s from
    headings ``heading`` (N,) rad; the law of the module docstring."""
    speed = velocity.norm(dim=-1)
    bearing = torch.atan2(velocity[..., 1], velocity[..., 0])
    error = torch.remainder(bearing - heading + math.pi, 2 * math.pi) - math.pi
    forward = speed * torch.cos(error)  # v* projected on the heading
    if allow_reverse:
        steer = torch.remainder(error + math.pi / 2, math.pi) - math.pi / 2  # toward v* or -v*
        v = forward.clamp(-v_max, v_max)
    else:
        steer = error
        v = forward.clamp(0.0, v_max)
    omega = torch.clamp(heading_gain * steer, -omega_max, omega_max)
    stand = speed < STAND_SPEED
    zero = torch.zeros_like(v)
    return torch.stack([torch.where(stand, zero, v), torch.where(stand, zero, omega)], dim=-1)


def preferred_velocities(
    position: np.ndarray, goal: np.ndarray, v_max: float, slowdown_distance: float = 0.0
) -> np.ndarray:
    """(N, 2) float32 preferred velocities m/s: ``v_max`` toward ``goal`` from ``position`` (N, 2)
    float32 m, zero at the goal, slowed linearly within ``slowdown_distance`` (0: never). Exposed
    so that a reference (RVO2) starts from the same float32 values."""
    out = np.empty(position.shape, dtype=np.float32)
    _preferred_velocities(
        np.ascontiguousarray(position, dtype=np.float32),
        np.ascontiguousarray(goal, dtype=np.float32),
        np.float32(v_max),
        np.float32(slowdown_distance),
        out,
    )
    return out


@numba.njit(cache=True)
def _preferred_velocities(position, goal, v_max, slowdown, out):
    for i in range(position.shape[0]):
        ex, ey = goal[i, 0] - position[i, 0], goal[i, 1] - position[i, 1]
        dist = math.sqrt(ex * ex + ey * ey)
        if dist > _TINY:
            speed = v_max
            if slowdown > _ZERO and dist < slowdown:
                speed = v_max * (dist / slowdown)
            out[i, 0], out[i, 1] = ex / dist * speed, ey / dist * speed
        else:
            out[i, 0], out[i, 1] = _ZERO, _ZERO


@numba.njit(cache=True)
def saturate(x, y, v_max):
    """(x, y) scaled down to speed ``v_max`` when faster: LP3 meets lines through points hundreds of
    metres away, where float32 cancellation can leave the speed disc (RVO2's LP3 too)."""
    speed_sq = x * x + y * y
    if speed_sq > v_max * v_max:
        scale = v_max / math.sqrt(speed_sq)
        return x * scale, y * scale
    return x, y


@numba.njit(parallel=True, cache=True)
def _orca_robots(
    position,
    velocity,
    radius,
    obstacle_pos,
    obstacle_vel,
    obstacle_radius,
    mask,
    preferred,
    obstacles,
    neighbor_dist,
    max_neighbors,
    time_horizon,
    time_horizon_obst,
    share,
    dt,
    v_max,
    out,
    chunks,
):
    """New velocities ``out`` (N, 2) of N robots against their K observed agents and the static
    geometry ``obstacles`` (one world per robot, as ``refresh_obstacles`` of the pedestrians' kernels
    leaves it); every array float32 except ``mask`` (N, K) bool, radii with the safety space;
    ``chunks`` parallel slices."""
    N, K = mask.shape
    V = obstacles[1].shape[1]  # at most this many obstacle lines
    range_sq_max = neighbor_dist * neighbor_dist
    inv_th, inv_dt = _ONE / time_horizon, _ONE / dt
    for c in numba.prange(chunks):
        lines = np.empty((V + K, 4), dtype=np.float32)
        projected = np.empty((V + K, 4), dtype=np.float32)
        near_sq = np.empty(max(V, K), dtype=np.float32)
        near = np.empty(max(V, K), dtype=np.int64)
        for i in range(c * N // chunks, (c + 1) * N // chunks):
            px, py = position[i, 0], position[i, 1]
            vx, vy = velocity[i, 0], velocity[i, 1]
            num_obst = obstacle_lines(
                obstacles, i, px, py, vx, vy, radius[i], v_max, time_horizon_obst, lines, near_sq, near
            )
            # RVO2's neighbour selection: the max_neighbors nearest strictly within neighbor_dist
            count, range_sq = 0, range_sq_max
            for j in range(K):
                if not mask[i, j]:
                    continue
                ex, ey = px - obstacle_pos[i, j, 0], py - obstacle_pos[i, j, 1]
                d_sq = ex * ex + ey * ey
                if d_sq >= range_sq:
                    continue
                if count < max_neighbors:
                    count += 1
                k = count - 1
                while k > 0 and d_sq < near_sq[k - 1]:
                    near_sq[k], near[k] = near_sq[k - 1], near[k - 1]
                    k -= 1
                near_sq[k], near[k] = d_sq, j
                if count == max_neighbors:
                    range_sq = near_sq[count - 1]
            for k in range(count):
                j = near[k]
                orca_line(
                    obstacle_pos[i, j, 0] - px,
                    obstacle_pos[i, j, 1] - py,
                    vx - obstacle_vel[i, j, 0],
                    vy - obstacle_vel[i, j, 1],
                    radius[i] + obstacle_radius[i, j],
                    inv_th,
                    inv_dt,
                    share,
                    vx,
                    vy,
                    lines[num_obst + k],
                )
            num_lines = num_obst + count
            fail, x, y = linear_program2(lines, num_lines, v_max, preferred[i, 0], preferred[i, 1], False)
            if fail < num_lines:
                x, y = linear_program3(lines, num_lines, num_obst, fail, v_max, x, y, projected)
            x, y = saturate(x, y, v_max)
            out[i, 0], out[i, 1] = x, y


def _real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
