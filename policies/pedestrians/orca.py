"""ORCA pedestrians (van den Berg et al. 2011, "Reciprocal n-body collision avoidance"), batched.

Each step a pedestrian builds one half-plane of permitted velocities per neighbour from the
current positions and velocities, and takes the velocity closest to its preferred one (toward
the goal at its preferred speed) inside all half-planes and the disc of its preferred speed;
when the half-planes conflict it takes the velocity that violates them least. Static geometry
(``CrowdState.segments``: closed counter-clockwise polygons and lone walls) adds RVO2's obstacle
half-planes, built first over their own horizon ``time_horizon_obst`` and never violated. The
semantics are RVO2's, obstacles included, checked against it through ``pyrvo``
(:mod:`marl_crowd.policies.pedestrians.orca_rvo2`).

Written by hand because no maintained library offers a batched ORCA: RVO2 and its bindings run one
simulator at a time and hold the GIL. Two implementations of the one algorithm, equal to float32
rounding (the tests check them step for step): a compiled numba kernel parallel over worlds
(:mod:`marl_crowd.policies.pedestrians._orca_kernels`), the default on the CPU, where the sequential per-agent
linear program is cheapest; and torch ops vectorised over worlds x pedestrians
(:mod:`marl_crowd.policies.pedestrians._orca_torch`), the default for tensors on any other device, which stay
there (no host copy, no host synchronisation); it has no obstacles yet, so that "auto" runs the numba
kernel on every device when there is geometry. ``ORCAConfig.backend`` forces one.

ORCA is stateless: a step uses only the current snapshot, so :meth:`reset` has nothing to forget.
(It keeps each world's obstacle structure, :class:`ObstacleCache`, a memo of the geometry that is
rebuilt whenever the geometry differs.)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from marl_crowd.policies.pedestrians._orca_kernels import orca_kernel, orca_kernel_serial, refresh_obstacles
from marl_crowd.policies.pedestrians._orca_torch import orca_velocities
from marl_crowd.policies.pedestrians.backends import BACKENDS, use_torch
from marl_crowd.policies.pedestrians.base import CrowdState, PedestrianPolicy

#: Batches of fewer worlds run in the calling thread (one world is ~15 us of work; waking numba's
#: thread pool costs ~50 us on an idle machine and milliseconds on a busy one).
PARALLEL_MIN_WORLDS = 16


@dataclass
class ORCAConfig:
    """Paper defaults (docs/design.md, OOD case I).

    Attributes:
        neighbor_dist: metres; partners at this distance or farther are ignored.
        max_neighbors: how many of the nearest partners within ``neighbor_dist`` are avoided
            (None: all). An integral float (as the command line passes it) is accepted.
        time_horizon: seconds over which collisions with partners are avoided.
        time_horizon_obst: seconds over which collisions with static geometry are avoided (RVO2's
            ``timeHorizonObst``); a pedestrian considers the obstacle edges within
            ``time_horizon_obst * preferred speed + radius``. 5 s, the agent horizon, as CrowdNav
            sets both.
        safety_space: metres added to every agent's radius.
        robot_responsibility: a pedestrian's share of the avoidance of a robot when pedestrians
            react to robots. 0.5 is RVO2's reciprocal split (the robot is expected to avoid the
            other half, as the safety-filtered robots of this project do, and it is what RVO2 and
            CrowdNav compute when the robot is an agent of the simulation); 1.0 makes pedestrians
            avoid the robot alone. Between pedestrians the split is always 0.5.
        backend: which implementation runs (:data:`~marl_crowd.policies.pedestrians.backends.BACKENDS`):
            ``"auto"`` (numba on the CPU, torch elsewhere; numba for static geometry everywhere),
            ``"numba"`` (tensors on another device are copied to the CPU and back) or ``"torch"``
            (any device, the CPU included; no static geometry yet). They agree to float32 rounding.
    """

    # "flat": a world option, named after the block's prefix (orca_time_horizon...; marl_crowd.config.world_options)
    neighbor_dist: float = field(default=10.0, metadata={"flat": True})
    max_neighbors: int | None = field(default=None, metadata={"flat": True})
    time_horizon: float = field(default=5.0, metadata={"flat": True})
    safety_space: float = field(default=0.1, metadata={"flat": True})
    robot_responsibility: float = field(default=0.5, metadata={"flat": True})
    time_horizon_obst: float = field(default=5.0, metadata={"flat": True})
    backend: str = "auto"

    def __post_init__(self) -> None:
        if isinstance(self.max_neighbors, float) and self.max_neighbors.is_integer():
            self.max_neighbors = int(self.max_neighbors)
        checks = {
            "neighbor_dist": (self.neighbor_dist > 0, "> 0 metres"),
            "max_neighbors": (
                self.max_neighbors is None
                or (
                    isinstance(self.max_neighbors, int)
                    and not isinstance(self.max_neighbors, bool)
                    and self.max_neighbors >= 1
                ),
                "None (all) or an integer >= 1",
            ),
            "time_horizon": (self.time_horizon > 0, "> 0 seconds"),
            "time_horizon_obst": (self.time_horizon_obst > 0, "> 0 seconds"),
            "safety_space": (self.safety_space >= 0, ">= 0 metres"),
            "robot_responsibility": (0 < self.robot_responsibility <= 1, "in (0, 1]"),
            "backend": (self.backend in BACKENDS, f"one of {BACKENDS}"),
        }
        for name, (ok, allowed) in checks.items():
            if not ok:
                raise ValueError(f"ORCAConfig.{name} must be {allowed}, got {getattr(self, name)!r}")


class ORCA(PedestrianPolicy):
    """Batched ORCA; pedestrians avoid each other and, with ``react_to_robots``, the present robots.

    Each pedestrian's speed limit is its preferred speed.
    """

    def __init__(self, config: ORCAConfig | None = None, react_to_robots: bool = False) -> None:
        self.config = config or ORCAConfig()
        self.react_to_robots = react_to_robots
        self.obstacles = ObstacleCache()

    def __call__(self, state: CrowdState) -> Tensor:
        """Nominal velocities (B, P, 2) m/s, on the device and in the dtype of ``state``."""
        geometry = state.segments is not None and state.segments.shape[1] > 0
        # "auto" takes the numba kernel for geometry on any device: the torch backend has no obstacles
        if use_torch(self.config.backend, state.positions.device) and not (geometry and self.config.backend == "auto"):
            return self._torch(state)
        return self._numba(state)

    def _arguments(self, state: CrowdState) -> tuple:
        """The scalar arguments both backends take after the tensors."""
        cfg = self.config
        max_neighbors = state.positions.shape[1] if cfg.max_neighbors is None else cfg.max_neighbors
        return (
            state.num_robots,
            self.first_partner(state),
            cfg.neighbor_dist,
            max_neighbors,
            cfg.time_horizon,
            cfg.robot_responsibility,
            state.dt,
        )

    def _numba(self, state: CrowdState) -> Tensor:
        f32 = np.float32
        # numpy, not torch, for the little arithmetic here: small broadcasting torch ops cost
        # milliseconds each when other processes hold the cores
        as_np = lambda t, dtype=torch.float32: np.ascontiguousarray(t.detach().to("cpu", dtype).numpy())  # noqa: E731
        radii = inflated_radii(as_np(state.radii), self.config.safety_space)
        num_robots, first, neighbor_dist, max_neighbors, time_horizon, robot_share, dt = self._arguments(state)
        B = state.positions.shape[0]
        if state.segments is None:
            segments, mask = np.empty((B, 0, 2, 2), dtype=np.float32), np.empty((B, 0), dtype=np.bool_)
        else:
            segments, mask = as_np(state.segments), as_np(state.segment_mask, torch.bool)
        obstacles = self.obstacles(segments, mask)
        out = np.empty(tuple(state.goals.shape), dtype=np.float32)
        kernel = orca_kernel if B >= PARALLEL_MIN_WORLDS else orca_kernel_serial
        kernel(
            as_np(state.positions),
            as_np(state.velocities),
            radii,
            as_np(state.present, torch.bool),
            as_np(state.goals),
            as_np(state.preferred_speeds),
            obstacles,
            num_robots,
            first,
            f32(neighbor_dist),
            max_neighbors,
            f32(time_horizon),
            f32(self.config.time_horizon_obst),
            f32(robot_share),
            f32(dt),
            out,
        )
        return torch.from_numpy(out).to(device=state.positions.device, dtype=state.positions.dtype)

    def _torch(self, state: CrowdState) -> Tensor:
        if state.segments is not None and state.segments.shape[1]:
            raise ValueError(
                "ORCA's torch backend has no static obstacles yet: with segments (walls, obstacles) use "
                "ORCAConfig.backend='numba' (tensors on another device are copied to the CPU and back)"
            )
        f32 = lambda t: t.detach().float()  # noqa: E731
        # rounded once from the float64 sum, as inflated_radii does
        radii = (state.radii.detach().double() + self.config.safety_space).float()
        out = orca_velocities(
            f32(state.positions),
            f32(state.velocities),
            radii,
            state.present,
            f32(state.goals),
            f32(state.preferred_speeds),
            *self._arguments(state),
        )
        return out.to(state.positions.dtype)


def inflated_radii(radii: np.ndarray, safety_space: float) -> np.ndarray:
    """(B, N) float32 metres: radius plus safety space, rounded once from the double sum as RVO2
    stores it."""
    return (radii.astype(np.float64) + safety_space).astype(np.float32)


class ObstacleCache:
    """RVO2's obstacle structure (vertices, links, convexity, k-d tree) of each world's segments, for the
    numba kernel: built once per geometry, since building the tree costs as much as a step's lines.

    A world is rebuilt when its segments or mask differ from those it was built from (the check is
    exact), so a cache never returns a stale structure, whatever batch it is called with.
    """

    def __init__(self) -> None:
        self._known: tuple | None = None
        self._obstacles: tuple | None = None

    def __call__(self, segments: np.ndarray, mask: np.ndarray) -> tuple:
        """The kernel's ``obstacles`` for ``segments`` (B, S, 2, 2) float32 metres, ``mask`` (B, S) bool
        (:func:`~marl_crowd.policies.pedestrians._orca_kernels.refresh_obstacles`)."""
        B, S = mask.shape
        if self._known is None or self._known[1].shape != (B, S):
            self._known = (np.empty((B, S, 2, 2), np.float32), np.empty((B, S), np.bool_), np.zeros(B, np.bool_))
            self._obstacles = self._allocate(B, 2 * S)
        assert self._obstacles is not None
        need = refresh_obstacles(segments, mask, self._known, self._obstacles)
        if need:  # RVO2's tree cut edges: more vertices than two per segment
            old = self._obstacles
            self._obstacles = self._allocate(B, need)
            for kept, grown in zip(old[1:], self._obstacles[1:], strict=True):
                grown[:, : kept.shape[1]] = kept
            self._obstacles[0][:] = old[0]
            refresh_obstacles(segments, mask, self._known, self._obstacles)
        return self._obstacles

    @staticmethod
    def _allocate(B: int, capacity: int) -> tuple:
        capacity = max(capacity, 1)
        ints = lambda: np.zeros((B, capacity), np.int64)  # noqa: E731
        points, directions = np.zeros((B, capacity, 2), np.float32), np.zeros((B, capacity, 2), np.float32)
        convex = np.zeros((B, capacity), np.bool_)
        return (np.zeros(B, np.int64), points, directions, ints(), ints(), convex, ints(), ints(), ints())
