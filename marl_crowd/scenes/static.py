"""The base of scenarios whose static geometry is the same in every world: walls drawn once, starts and
goals drawn in free rectangles of the map."""

from __future__ import annotations

from collections.abc import Sequence
from functools import cached_property

import torch
from torch import Tensor

from marl_crowd.scenarios import PLACEMENT_GAP, Scenario

#: A segment as a scenario writes it: ((x0, y0), (x1, y1)) metres.
Segment = tuple[tuple[float, float], tuple[float, float]]


class StaticScenario(Scenario):
    """A scenario with fixed walls (:meth:`walls`), no box clamp; agents start and aim in free space.

    Subclasses give :meth:`walls` and the proposals (``robot_candidates``, ``pedestrian_candidates``,
    ``pedestrian_goals``), drawn with :meth:`uniform` in rectangles kept :meth:`inset` clear of the
    walls, so that placement rarely redraws and a pedestrian's straight path to its goal is free.
    """

    def walls(self) -> list[Segment]:
        """The map's segments (see :mod:`marl_crowd.policies.segments` for closed polygons)."""
        raise NotImplementedError

    @cached_property
    def _segments(self) -> Tensor:
        segments = torch.tensor(self.walls(), dtype=torch.float32, device=self.device)
        return segments.reshape(-1, 2, 2)

    @property
    def max_segments(self) -> int:
        return int(self._segments.shape[0])

    def geometry(self, gen: torch.Generator, n: int) -> tuple[Tensor, Tensor]:
        segments = self._segments.expand(n, -1, -1, -1).clone()
        return segments, torch.ones(n, self.max_segments, dtype=torch.bool, device=self.device)

    def inset(self, robot: bool = False) -> float:
        """Metres from a wall to the centre of a robot's (or a pedestrian's) start or goal."""
        return (self.config.robot_radius if robot else self.config.pedestrian_radius) + PLACEMENT_GAP

    def uniform(
        self,
        gen: torch.Generator,
        shape: tuple[int, ...],
        low: Sequence[float] | Tensor,
        high: Sequence[float] | Tensor,
    ) -> Tensor:
        """(*shape, 2) points uniform in the rectangles from ``low`` to ``high`` (broadcast to (*shape, 2)) m."""
        low, high = (torch.as_tensor(corner, dtype=torch.float32, device=self.device) for corner in (low, high))
        unit = torch.rand((*shape, 2), generator=gen, device=self.device)
        return low + unit * (high - low)

    def coin(self, gen: torch.Generator, shape: tuple[int, ...]) -> Tensor:
        """(*shape) of -1.0 or +1.0, evenly."""
        return torch.randint(0, 2, shape, generator=gen, device=self.device).float() * 2 - 1
