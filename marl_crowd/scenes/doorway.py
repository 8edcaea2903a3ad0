"""``doorway``: two rooms joined by one door, a bottleneck that the flows each way must share."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from marl_crowd.scenarios import Arrivals, ScenarioConfig, ScenarioOptions
from marl_crowd.scenes.static import Segment, StaticScenario


@dataclass(frozen=True)
class DoorwayOptions(ScenarioOptions):
    """door_width: metres of the opening in the wall between the rooms."""

    door_width: float = 1.2


class Doorway(StaticScenario):
    """The ``arena_size`` square, walled, split at x = 0 by a wall with a door of ``door_width`` m at
    its middle. The robot starts in one room and must reach a goal in the other. Pedestrians shuttle
    between the rooms through the door: a pedestrian in a room first aims at a point in the doorway
    (its waypoint, x = 0), and on reaching it at a point in the room it was not in; a straight walk
    in a room never meets a wall (each room is convex)."""

    Options: type[ScenarioOptions] = DoorwayOptions
    options: DoorwayOptions

    def __init__(self, config: ScenarioConfig, device: torch.device, options: ScenarioOptions | None = None) -> None:
        super().__init__(config, device, options)
        widest = 2 * max(config.robot_radius, config.pedestrian_radius)
        if not self.options.door_width > widest:
            raise ValueError(f"option door_width must be > {widest:g} m (the widest agent's diameter)")
        if not self.options.door_width < config.arena_size:
            raise ValueError(f"option door_width must be < arena_size ({config.arena_size:g} m)")

    def walls(self) -> list[Segment]:
        h, door = self.half, self.options.door_width / 2
        boundary = [(-h, -h), (-h, h), (h, h), (h, -h)]  # clockwise: the free space inside (RVO2's boundary)
        return [
            *((boundary[k], boundary[(k + 1) % 4]) for k in range(4)),
            ((0.0, -h), (0.0, -door)),
            ((0.0, door), (0.0, h)),
        ]

    def _in_room(self, gen: torch.Generator, shape: tuple[int, ...], side: Tensor, robot: bool = False) -> Tensor:
        """(*shape, 2) points in the room ``side`` (*shape) (-1: x < 0), clear of its walls."""
        inset, far = self.inset(robot), self.half - self.inset(robot)
        points = self.uniform(gen, shape, (inset, -far), (far, far))
        return torch.stack((side * points[..., 0], points[..., 1]), dim=-1)

    def _in_door(self, gen: torch.Generator, shape: tuple[int, ...]) -> Tensor:
        """(*shape, 2) waypoints on the door's line x = 0, clear of its posts."""
        free = max(self.options.door_width / 2 - self.inset(), 0.0)
        return self.uniform(gen, shape, (0.0, -free), (0.0, free))

    def robot_candidates(self, gen: torch.Generator, n: int, count: int) -> tuple[Tensor, Tensor]:
        side = self.coin(gen, (n, count))
        return self._in_room(gen, (n, count), side, True), self._in_room(gen, (n, count), -side, True)

    def pedestrian_candidates(self, gen: torch.Generator, n: int, count: int) -> Tensor:
        return self._in_room(gen, (n, count), self.coin(gen, (n, count)))

    def pedestrian_goals(self, gen: torch.Generator, origin: Tensor) -> Tensor:
        """From a start in a room: a waypoint in the door."""
        return self._in_door(gen, tuple(origin.shape[:-1]))

    def arrival_goals(self, gen: torch.Generator, arrivals: Arrivals) -> Tensor:
        """After the door (a reached goal at x = 0): a point in the room opposite to where the pedestrian
        stands (a coin on the line); after a point in a room: a waypoint in the door."""
        reached = arrivals.goals[arrivals.world, arrivals.index]
        x = arrivals.positions[arrivals.world, arrivals.index, 0]
        shape = tuple(x.shape)
        through = torch.where(x == 0, self.coin(gen, shape), -torch.sign(x))
        room = self._in_room(gen, shape, through)
        return torch.where((reached[..., 0] == 0).unsqueeze(-1), room, self._in_door(gen, shape))
