"""Exact, slow ORCA reference: RVO2 itself (C++, float32) through the ``pyrvo`` bindings.

For every world and step a fresh RVO2 simulator is filled with the agents of the snapshot (the
pedestrians and, when they react to robots, the present robots) and the static geometry (each closed
polygon and each lone wall one RVO2 obstacle, linked as
:func:`~marl_crowd.policies.pedestrians._orca_kernels.obstacle_vertices` links them), RVO2 computes one step, and only
its new pedestrian velocities are kept: the world, not RVO2, integrates positions. A fresh
simulator per step is also the only exact way to drop a robot that left its world (RVO2 cannot
remove agents, and pyrvo's ``clear_agents`` leaves its k-d tree pointing at deleted agents).

Same parameters as :class:`~marl_crowd.policies.pedestrians.orca.ORCA`; used to test it and to benchmark it.
Install with ``pip install marl_crowd[rvo2]``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from marl_crowd.policies.pedestrians._orca_kernels import obstacle_vertices, preferred_velocities
from marl_crowd.policies.pedestrians.base import CrowdState, PedestrianPolicy
from marl_crowd.policies.pedestrians.orca import ORCAConfig

PYRVO_ERROR: ImportError | None = None
try:
    import pyrvo
except ImportError as error:  # optional dependency
    pyrvo, PYRVO_ERROR = None, error


class RVO2Reference(PedestrianPolicy):
    """RVO2 run world by world. Raises ImportError when ``pyrvo`` is missing, and ValueError for
    a robot responsibility other than RVO2's reciprocal 0.5 when pedestrians react to robots."""

    def __init__(self, config: ORCAConfig | None = None, react_to_robots: bool = False) -> None:
        if pyrvo is None:
            raise ImportError(f"the 'orca_rvo2' pedestrians need pyrvo (pip install 'marl_crowd[rvo2]'): {PYRVO_ERROR}")
        self.config = config or ORCAConfig()
        self.react_to_robots = react_to_robots
        if react_to_robots and self.config.robot_responsibility != 0.5:
            raise ValueError(
                f"RVO2 shares avoidance 1/2 with every agent; ORCAConfig.robot_responsibility="
                f"{self.config.robot_responsibility} cannot be reproduced"
            )

    def __call__(self, state: CrowdState) -> Tensor:
        """Nominal velocities (B, P, 2) m/s, on the device and in the dtype of ``state``."""
        cfg, R, first = self.config, state.num_robots, self.first_partner(state)
        as_np = lambda t: np.ascontiguousarray(t.detach().to("cpu", torch.float32).numpy())  # noqa: E731
        positions, velocities, radii = as_np(state.positions), as_np(state.velocities), as_np(state.radii)
        goals, speeds, present = as_np(state.goals), as_np(state.preferred_speeds), state.present.cpu().numpy()
        preferred = np.empty(goals.shape, dtype=np.float32)
        preferred_velocities(positions, goals, speeds, R, preferred)
        B, N = radii.shape
        max_neighbors = N if cfg.max_neighbors is None else cfg.max_neighbors
        out = np.empty(preferred.shape, dtype=np.float32)
        for w in range(B):
            sim = pyrvo.RVOSimulator()
            sim.set_time_step(state.dt)
            if state.segments is not None and state.segment_mask is not None:
                for vertices in obstacles(as_np(state.segments[w]), state.segment_mask[w].cpu().numpy()):
                    sim.add_obstacle(vertices)
                sim.process_obstacles()
            pedestrians = []  # (pedestrian index, RVO2 agent id)
            for j in range(first, N):
                if not present[w, j]:
                    continue
                # a robot's own RVO2 velocity is discarded, so its speed limit does not matter
                speed = float(speeds[w, j - R]) if j >= R else 1.0
                agent = sim.add_agent(
                    positions[w, j].tolist(),
                    cfg.neighbor_dist,
                    max_neighbors,
                    cfg.time_horizon,
                    cfg.time_horizon_obst,
                    float(radii[w, j]) + cfg.safety_space,
                    speed,
                    velocities[w, j].tolist(),
                )
                if j >= R:
                    sim.set_agent_pref_velocity(agent, preferred[w, j - R].tolist())
                    pedestrians.append((j - R, agent))
            sim.do_step()
            for p, agent in pedestrians:
                velocity = sim.get_agent_velocity(agent)
                out[w, p] = velocity.x, velocity.y
        return torch.from_numpy(out).to(device=state.positions.device, dtype=state.positions.dtype)


def obstacles(segments: np.ndarray, mask: np.ndarray) -> list[list[list[float]]]:
    """RVO2 obstacles (vertex lists, counter-clockwise) of one world's ``segments`` (S, 2, 2) float32
    metres with ``mask`` (S,) bool: each closed polygon and each lone wall (two vertices)."""
    V = 2 * segments.shape[0]
    points, directions = np.empty((V, 2), np.float32), np.empty((V, 2), np.float32)
    next_vertex, previous, convex = np.empty(V, np.int64), np.empty(V, np.int64), np.empty(V, np.bool_)
    count = obstacle_vertices(segments, mask, points, directions, next_vertex, previous, convex)
    seen, result = np.zeros(count, dtype=bool), []
    for start in range(count):
        vertices, v = [], start
        while not seen[v]:
            seen[v] = True
            vertices.append(points[v].tolist())
            v = next_vertex[v]
        if vertices:
            result.append(vertices)
    return result
