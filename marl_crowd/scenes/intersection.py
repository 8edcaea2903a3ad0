"""``intersection``: two corridors crossing at right angles, the corners built up; perpendicular flows."""

from __future__ import annotations

import torch
from torch import Tensor

from marl_crowd.policies.segments import box
from marl_crowd.scenarios import ScenarioOptions
from marl_crowd.scenes.corridor import ROBOT_END, Corridor, CorridorOptions
from marl_crowd.scenes.static import Segment


def _transpose(points: Tensor, vertical: Tensor) -> Tensor:
    """``points`` (..., 2) with x and y swapped where ``vertical`` (...) bool."""
    return torch.where(vertical.unsqueeze(-1), points.flip(-1), points)


class Intersection(Corridor):
    """Two corridors ``width`` m wide and ``arena_size`` m long, along x and along y, crossing at the
    origin; the four corners are solid blocks. Pedestrians walk along their corridor to its far end and
    back, so the flows cross in the middle; the robot crosses along one of the two, chosen by a coin."""

    Options: type[ScenarioOptions] = CorridorOptions

    def walls(self) -> list[Segment]:
        inner, outer = self.options.width / 2, self.half
        middle, half_size = (inner + outer) / 2, (outer - inner) / 2
        return [
            segment
            for sx in (-1, 1)
            for sy in (-1, 1)
            for segment in box((sx * middle, sy * middle), (half_size, half_size))
        ]

    def robot_candidates(self, gen: torch.Generator, n: int, count: int) -> tuple[Tensor, Tensor]:
        vertical = self.coin(gen, (n, count)) > 0
        side = self.coin(gen, (n, count))
        start = self._at_end(gen, (n, count), side, ROBOT_END, True)
        goal = self._at_end(gen, (n, count), -side, ROBOT_END, True)
        return _transpose(start, vertical), _transpose(goal, vertical)

    def pedestrian_candidates(self, gen: torch.Generator, n: int, count: int) -> Tensor:
        return _transpose(super().pedestrian_candidates(gen, n, count), self.coin(gen, (n, count)) > 0)

    def pedestrian_goals(self, gen: torch.Generator, origin: Tensor) -> Tensor:
        """The far end of the corridor ``origin`` is in (the one along its larger coordinate)."""
        vertical = origin[..., 1].abs() > origin[..., 0].abs()
        return _transpose(super().pedestrian_goals(gen, _transpose(origin, vertical)), vertical)
