"""ORCA pedestrians (van den Berg et al. 2011, "Reciprocal n-body collision avoidance"), batched.

Each step a pedestrian builds one half-plane of permitted velocities per neighbour from the
current positions and velocities, and takes the velocity closest to its preferred one (toward
the goal at its preferred speed) inside all half-planes and the disc of its preferred speed;
when the half-planes conflict it takes the velocity that violates them least. The semantics are
RVO2's, checked against it through ``pyrvo`` (:mod:`policies.pedestrians.orca_rvo2`).

Written by hand because no maintained library offers a batched ORCA: RVO2 and its bindings run one
simulator at a time and hold the GIL. The per-agent linear program is sequential, so the work runs
in a compiled numba kernel parallel over worlds (:mod:`policies.pedestrians._orca_kernels`);
tensors on another device are copied to the CPU and the result copied back (ORCA is not
differentiable, so no torch version is kept).

ORCA is stateless: a step uses only the current snapshot, so :meth:`reset` has nothing to forget.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from policies.pedestrians._orca_kernels import orca_kernel, orca_kernel_serial
from policies.pedestrians.base import CrowdState, PedestrianPolicy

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
        safety_space: metres added to every agent's radius.
        robot_responsibility: a pedestrian's share of the avoidance of a robot when pedestrians
            react to robots. 0.5 is RVO2's reciprocal split (the robot is expected to avoid the
            other half, as the safety-filtered robots of this project do, and it is what RVO2 and
            CrowdNav compute when the robot is an agent of the simulation); 1.0 makes pedestrians
            avoid the robot alone. Between pedestrians the split is always 0.5.
    """

    neighbor_dist: float = 10.0
    max_neighbors: int | None = None
    time_horizon: float = 5.0
    safety_space: float = 0.1
    robot_responsibility: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.max_neighbors, float) and self.max_neighbors.is_integer():
            self.max_neighbors = int(self.max_neighbors)
        checks = {
            "neighbor_dist": (self.neighbor_dist > 0, "> 0 metres"),
            "max_neighbors": (self.max_neighbors is None or (isinstance(self.max_neighbors, int)
                              and not isinstance(self.max_neighbors, bool) and self.max_neighbors >= 1),
                              "None (all) or an integer >= 1"),
            "time_horizon": (self.time_horizon > 0, "> 0 seconds"),
            "safety_space": (self.safety_space >= 0, ">= 0 metres"),
            "robot_responsibility": (0 < self.robot_responsibility <= 1, "in (0, 1]"),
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

    def __call__(self, state: CrowdState) -> Tensor:
        """Nominal velocities (B, P, 2) m/s, on the device and in the dtype of ``state``."""
        cfg, f32 = self.config, np.float32
        # numpy, not torch, for the little arithmetic here: small broadcasting torch ops cost
        # milliseconds each when other processes hold the cores
        as_np = lambda t, dtype=torch.float32: np.ascontiguousarray(t.detach().to("cpu", dtype).numpy())  # noqa: E731
        radii = inflated_radii(as_np(state.radii), cfg.safety_space)
        max_neighbors = state.positions.shape[1] if cfg.max_neighbors is None else cfg.max_neighbors
        out = np.empty(tuple(state.goals.shape), dtype=np.float32)
        kernel = orca_kernel if state.positions.shape[0] >= PARALLEL_MIN_WORLDS else orca_kernel_serial
        kernel(as_np(state.positions), as_np(state.velocities), radii, as_np(state.present, torch.bool),
               as_np(state.goals), as_np(state.preferred_speeds), state.num_robots, self.first_partner(state),
               f32(cfg.neighbor_dist), max_neighbors, f32(cfg.time_horizon), f32(cfg.robot_responsibility),
               f32(state.dt), out)
        return torch.from_numpy(out).to(device=state.positions.device, dtype=state.positions.dtype)


def inflated_radii(radii: np.ndarray, safety_space: float) -> np.ndarray:
    """(B, N) float32 metres: radius plus safety space, rounded once from the double sum as RVO2
    stores it."""
    return (radii.astype(np.float64) + safety_space).astype(np.float32)
