"""The base of scenarios whose walls may cut a place off another (``room``, ``map``): robot starts and
goals joined by a free path (:mod:`marl_crowd.scenes.free_space`), pedestrian goals in sight."""

from __future__ import annotations

import torch
from torch import Tensor

from marl_crowd.policies.segments import path_clearances
from marl_crowd.scenarios import PLACEMENT_GAP, Arrivals
from marl_crowd.scenes.free_space import FreeSpace
from marl_crowd.scenes.static import StaticScenario

#: Goal proposals per pedestrian, of which the first in sight is kept.
GOAL_CANDIDATES = 16


class ReachableScenario(StaticScenario):
    """A :class:`StaticScenario` that refuses a robot's start-goal pair without a free path between
    them, and gives a pedestrian a goal it can walk to straight (the first of :data:`GOAL_CANDIDATES`
    proposals of :meth:`goal_candidates` whose straight path keeps its disc clear of every segment; it
    stays where it is when none is). Pedestrians so never push along a wall toward a goal behind it."""

    _free: tuple[Tensor, FreeSpace] | None = None

    def goal_candidates(self, gen: torch.Generator, shape: tuple[int, ...]) -> Tensor:
        """(*shape, 2) metres: pedestrian goal proposals."""
        raise NotImplementedError

    def free_space(self, geometry: tuple[Tensor, Tensor]) -> FreeSpace:
        """The robots' free space of ``geometry`` (kept while the same geometry tensor is asked about)."""
        if self._free is None or self._free[0] is not geometry[0]:
            self._free = (geometry[0], FreeSpace(*geometry, self.half, self.config.robot_radius))
        return self._free[1]

    def geometry_conflicts(
        self, pairs: Tensor, radii: Tensor, geometry: tuple[Tensor, Tensor], worlds: Tensor
    ) -> Tensor:
        joined = self.free_space(geometry).joined(pairs[..., :2], pairs[..., 2:], worlds)
        return super().geometry_conflicts(pairs, radii, geometry, worlds) | ~joined

    def visible_goals(
        self, gen: torch.Generator, origins: Tensor, radii: Tensor, segments: Tensor, mask: Tensor
    ) -> Tensor:
        """(m, 2) goals for pedestrians at ``origins`` (m, 2) m of ``radii`` (m,) m in worlds of
        ``segments`` (m, S, 2, 2) m and ``mask`` (m, S)."""
        m = origins.shape[0]
        if not m:  # an accelerator's world asks for no one's goals without a sync: draw nothing
            return origins.clone()
        candidates = self.goal_candidates(gen, (m, GOAL_CANDIDATES))
        clear = (
            path_clearances(origins.unsqueeze(1).expand(m, GOAL_CANDIDATES, 2), candidates, segments, mask)
            > radii.unsqueeze(-1) + PLACEMENT_GAP / 2
        )
        first = clear.to(torch.uint8).argmax(dim=-1)
        chosen = candidates[torch.arange(m, device=self.device), first]
        return torch.where(clear.any(dim=-1, keepdim=True), chosen, origins)

    def place(
        self,
        gen: torch.Generator,
        robot_radii: Tensor,
        pedestrian_radii: Tensor,
        geometry: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        positions, goals = super().place(gen, robot_radii, pedestrian_radii, geometry)
        if geometry is None or not pedestrian_radii.shape[1]:
            return positions, goals
        n, P = pedestrian_radii.shape
        R = robot_radii.shape[1]
        segments, mask = (part.repeat_interleave(P, dim=0) for part in geometry)
        ped_goals = self.visible_goals(
            gen, positions[:, R:].reshape(-1, 2), pedestrian_radii.reshape(-1), segments, mask
        )
        goals[:, R:] = ped_goals.reshape(n, P, 2)
        return positions, goals

    def pedestrian_goals(self, gen: torch.Generator, origin: Tensor) -> Tensor:
        # drawn again in sight by place and arrival_goals, which know the geometry
        return self.goal_candidates(gen, tuple(origin.shape[:-1]))

    def arrival_goals(self, gen: torch.Generator, arrivals: Arrivals) -> Tensor:
        world, index = arrivals.world, arrivals.index
        assert arrivals.segments is not None and arrivals.segment_mask is not None  # this scenario has walls
        return self.visible_goals(
            gen,
            arrivals.positions[world, index],
            arrivals.radii[world, index],
            arrivals.segments[world],
            arrivals.segment_mask[world],
        )
