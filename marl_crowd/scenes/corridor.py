"""``corridor``: bidirectional flow between two long walls; ``parallel_traffic``: a wide hall with a lane
each way, where the robot overtakes one flow and meets the other."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from marl_crowd.scenarios import ScenarioConfig, ScenarioOptions
from marl_crowd.scenes.static import Segment, StaticScenario

#: Metres between an open end of the corridor and the farthest start or goal.
END_MARGIN = 0.5
#: Metres of the corridor's ends in which a robot starts and aims.
ROBOT_END = 1.0


@dataclass(frozen=True)
class CorridorOptions(ScenarioOptions):
    """width: metres between the walls."""

    width: float = 4.0


@dataclass(frozen=True)
class HallOptions(CorridorOptions):
    """width: metres between the walls."""

    width: float = 6.0


class Corridor(StaticScenario):
    """A corridor along x, ``arena_size`` m long (its ends open) and ``width`` m wide: pedestrians walk
    to the far end and back, so the flows meet head on; the robot crosses from one end to the other."""

    Options: type[ScenarioOptions] = CorridorOptions
    options: CorridorOptions

    def __init__(self, config: ScenarioConfig, device: torch.device, options: ScenarioOptions | None = None) -> None:
        super().__init__(config, device, options)
        self.end = self.half - END_MARGIN
        widest = 2 * max(self.inset(robot=True), self.inset())
        if not self.options.width > widest:
            raise ValueError(f"option width must be > {widest:g} m (an agent's diameter and its placement gaps)")
        farthest = 2 * self.end
        if config.start_goal_distance > farthest - 2 * ROBOT_END:
            raise ValueError(
                f"the robot's start-goal distance ({config.start_goal_distance:g} m) must be at most "
                f"{farthest - 2 * ROBOT_END:g} m in a corridor of arena_size {config.arena_size:g} m; "
                "raise arena_size or lower min_start_goal_distance"
            )

    def walls(self) -> list[Segment]:
        h = self.options.width / 2
        return [((-self.half, -h), (self.half, -h)), ((self.half, h), (-self.half, h))]

    def lateral(self, robot: bool = False) -> float:
        """Metres: the largest |y| of a start or goal."""
        return self.options.width / 2 - self.inset(robot)

    def _at_end(self, gen: torch.Generator, shape: tuple[int, ...], side: Tensor, depth: float, robot: bool) -> Tensor:
        """(*shape, 2) points within ``depth`` m of the end ``side`` (*shape) (-1: x < 0), across the width."""
        points = self.uniform(gen, shape, (0.0, -1.0), (depth, 1.0))
        x = side * (self.end - points[..., 0])
        return torch.stack((x, points[..., 1] * self.lateral(robot)), dim=-1)

    def robot_candidates(self, gen: torch.Generator, n: int, count: int) -> tuple[Tensor, Tensor]:
        side = self.coin(gen, (n, count))
        return self._at_end(gen, (n, count), side, ROBOT_END, True), self._at_end(
            gen, (n, count), -side, ROBOT_END, True
        )

    def pedestrian_candidates(self, gen: torch.Generator, n: int, count: int) -> Tensor:
        lateral = self.lateral()
        return self.uniform(gen, (n, count), (-self.end, -lateral), (self.end, lateral))

    def pedestrian_goals(self, gen: torch.Generator, origin: Tensor) -> Tensor:
        """The end away from ``origin`` (a coin at x = 0), anywhere across the width."""
        shape = tuple(origin.shape[:-1])
        away = torch.where(origin[..., 0] == 0, self.coin(gen, shape), -torch.sign(origin[..., 0]))
        return self._at_end(gen, shape, away, 0.0, False)


class ParallelTraffic(Corridor):
    """A hall along x, ``width`` m wide (6 by default): pedestrians keep to the right, those at y < 0
    walking toward +x and those at y > 0 toward -x, and turn into the other lane at the ends; the
    robot starts at either end, so it overtakes one flow and meets the other."""

    Options: type[ScenarioOptions] = HallOptions
    options: CorridorOptions

    def _in_lane(self, gen: torch.Generator, shape: tuple[int, ...], heading: Tensor) -> Tensor:
        """(*shape, 2) goals at the end ``heading`` (*shape) (+1: x > 0) points to, in the lane that walks there."""
        goals = self._at_end(gen, shape, heading, 0.0, False)
        return torch.stack((goals[..., 0], -heading * goals[..., 1].abs()), dim=-1)

    def pedestrian_goals(self, gen: torch.Generator, origin: Tensor) -> Tensor:
        """From an end (a goal reached): the other end, in the other lane; from a start: the end its lane walks to."""
        at_end = origin[..., 0].abs() >= self.end
        lane = torch.where(origin[..., 1] == 0, self.coin(gen, tuple(origin.shape[:-1])), -torch.sign(origin[..., 1]))
        heading = torch.where(at_end, -torch.sign(origin[..., 0]), lane)
        return self._in_lane(gen, tuple(origin.shape[:-1]), heading)
