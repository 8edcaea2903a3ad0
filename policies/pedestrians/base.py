"""The pedestrian-policy interface.

The world hands every pedestrian model the same batched snapshot, :class:`CrowdState`, and asks
for one nominal velocity per pedestrian. The world then perturbs that velocity with the motion
GMM and integrates it. Keeping the snapshot a plain dataclass of tensors (rather than the world
object) is what lets ``policies/`` stay free of ``marl_crowd`` imports, and lets a model be
driven by any simulator that can fill it in.

Stateful models (e.g. a recurrent learned pedestrian, or ORCA warm starts) override
:meth:`PedestrianPolicy.reset`, which the world calls with the mask of worlds it resets.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class CrowdState:
    """Batched snapshot of all agents of B worlds, robots first then pedestrians.

    Attributes:
        positions: (B, N, 2) metres, N = num_robots + num_pedestrians.
        velocities: (B, N, 2) metres/second, the velocities executed at the last step.
        radii: (B, N) metres.
        present: (B, N) bool; False for robots that have finished their episode (they are
            removed from the world and must be ignored).
        goals: (B, P, 2) metres, the pedestrians' current goals.
        preferred_speeds: (B, P) metres/second.
        num_robots: R; pedestrian p is agent ``R + p``.
        dt: time step in seconds.
        segments: (B, S, 2, 2) metres, the world's static geometry as line segments (start, end;
            :mod:`marl_crowd.policies.segments`), or None for open space.
        segment_mask: (B, S) bool, the real segments of ``segments`` (None with it).
    """

    positions: Tensor
    velocities: Tensor
    radii: Tensor
    present: Tensor
    goals: Tensor
    preferred_speeds: Tensor
    num_robots: int
    dt: float
    segments: Tensor | None = None
    segment_mask: Tensor | None = None

    @property
    def num_pedestrians(self) -> int:
        return self.goals.shape[1]

    @property
    def pedestrian_positions(self) -> Tensor:
        """(B, P, 2) metres."""
        return self.positions[:, self.num_robots :]

    @property
    def pedestrian_velocities(self) -> Tensor:
        """(B, P, 2) metres/second."""
        return self.velocities[:, self.num_robots :]

    def preferred_velocities(self) -> Tensor:
        """(B, P, 2) m/s: straight toward the goal at the preferred speed (zero at the goal)."""
        to_goal = self.goals - self.pedestrian_positions
        dist = to_goal.norm(dim=-1, keepdim=True)
        direction = torch.where(dist > 1e-9, to_goal / dist.clamp_min(1e-9), torch.zeros_like(to_goal))
        return direction * self.preferred_speeds.unsqueeze(-1)


class PedestrianPolicy(ABC):
    """Maps a :class:`CrowdState` to nominal pedestrian velocities, batched over worlds.

    Subclasses set ``react_to_robots``: when False (the paper's *uncooperative* crowd) robots are
    invisible to the pedestrians.
    """

    react_to_robots: bool = False

    @abstractmethod
    def __call__(self, state: CrowdState) -> Tensor:
        """Return nominal velocities (B, P, 2) m/s for all pedestrians of the batch."""

    def reset(self, world_mask: Tensor) -> None:  # noqa: B027 (a hook: stateless models need not override it)
        """Forget any internal state of the worlds in ``world_mask`` (B,) bool. Default: stateless."""

    def first_partner(self, state: CrowdState) -> int:
        """Index of the first agent pedestrians interact with: 0 (everyone) when they react to
        robots, else R (pedestrians only). Pedestrian p is partner ``R + p - first_partner``."""
        return 0 if self.react_to_robots else state.num_robots
