"""Scenario ``eth_ucy``: a robot among the recorded pedestrians of an ETH/UCY scene, in the data's own frame.

``--scenario 'eth_ucy[scene=zara1]' --pedestrian-policy replay --num-pedestrians 20`` (docs/real_crowds.md).
The pedestrians are the recording's (:mod:`marl_crowd.real_crowds.replay`): each world of a batch
replays its own time window, its first row drawn from the world's generator, and the world's replay
rule (:mod:`marl_crowd.rules.replay`) moves them as recorded after each step. They enter and leave
as the data says (the world's ``present`` mask) and do not react to the robot.

The robot's start and goal (``robot``):

* ``"sample"``: a start and a goal drawn among the scene's recorded positions (where people walked:
  the walkable part of the scene, as far as the data knows it), at least the robot's start-goal
  distance apart (``min_start_goal_distance``), the start clear of the pedestrians present; the
  window is drawn uniformly among the rows from which ``max_steps`` steps stay in their recording;
  the episode's budget is ``max_steps``.
* ``"replace"`` (SocNavBench's protocol, Biswas et al. 2022): the robot takes over a recorded
  pedestrian, drawn uniformly among those who walk at least ``min_walk`` metres from their first grid
  position to their last observation and whose walk, times ``time_factor``, fits in ``max_steps``;
  the window starts at that pedestrian's first grid time, the robot starts where the pedestrian
  starts and its goal is where the pedestrian's walk ends, and that pedestrian is removed from the
  replay. The robot's budget is ``ceil(time_factor x duration / dt)`` steps (the world's
  ``step_budget``): the recorded walk's time, with ``time_factor`` (default 2) of slack. One robot.
  A pedestrian is redrawn while its start touches another pedestrian present then.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from marl_crowd.real_crowds.eth_ucy import SCENES, Scene, load_scene
from marl_crowd.real_crowds.replay import ReplayFrame, ReplayTable
from marl_crowd.scenarios import (
    MAX_ROUNDS,
    PLACEMENT_GAP,
    Arrivals,
    Scenario,
    ScenarioConfig,
    ScenarioOptions,
    overlaps,
    place_agents,
)

#: Where the robot's start and goal come from (``eth_ucy[robot=...]``).
ROBOT_PLACEMENTS = ("sample", "replace")


@dataclass(frozen=True)
class ReplayPlacement:
    """What a reset of n replaying worlds sets.

    Attributes:
        positions, goals: (n, N, 2) metres, robots first (the pedestrians' from ``frame``).
        frame: the pedestrian slots at the first row.
        rows: (n,) long, each world's first row of the table.
        removed: (n,) long, the id of the pedestrian the robot replaces (-1: none).
        budget: (n,) long steps of the robot's episode, or None (``max_steps``).
    """

    positions: Tensor
    goals: Tensor
    frame: ReplayFrame
    rows: Tensor
    removed: Tensor
    budget: Tensor | None


@functools.cache
def _table(scene: str, centre: bool, dt: float, device: torch.device, dtype: torch.dtype) -> ReplayTable:
    # the table is read-only: the worlds of one scene, frame, time step, device and dtype share it
    return ReplayTable(load_scene(scene, centre), dt, device, dtype)


class EthUcy(Scenario):
    """A recorded ETH/UCY scene replayed (the module docstring). No walls; pedestrians never
    "arrive" (their goal is their last observation; the recording moves them)."""

    @dataclass(frozen=True)
    class Options(ScenarioOptions):
        """``scene``: one of :data:`~marl_crowd.real_crowds.eth_ucy.SCENES`; ``robot``: one of
        :data:`ROBOT_PLACEMENTS`; ``time_factor`` (>= 1) and ``min_walk`` (metres >= 0): the
        ``replace`` protocol's budget factor and shortest walk taken over; ``centre``: the scene
        shifted so that the centre of its extent is the origin (False: the data's own frame)."""

        scene: str = "zara1"
        robot: str = "sample"
        time_factor: float = 2.0
        min_walk: float = 2.0
        centre: bool = False

        def __post_init__(self) -> None:
            if self.scene not in SCENES:
                raise ValueError(f"option scene must be one of {list(SCENES)}, got {self.scene!r}")
            if self.robot not in ROBOT_PLACEMENTS:
                raise ValueError(f"option robot must be one of {list(ROBOT_PLACEMENTS)}, got {self.robot!r}")
            if not isinstance(self.centre, bool):
                raise ValueError(f"option centre must be True or False, got {self.centre!r}")
            for name, low in (("time_factor", 1.0), ("min_walk", 0.0)):
                value = getattr(self, name)
                if (
                    isinstance(value, bool)
                    or not isinstance(value, (int, float))
                    or not (math.isfinite(value) and value >= low)
                ):
                    raise ValueError(f"option {name} must be a finite number >= {low:g}, got {value!r}")

    options: Options

    def __init__(self, config: ScenarioConfig, device: torch.device, options: ScenarioOptions | None = None) -> None:
        super().__init__(config, device, options)
        self.scene: Scene = load_scene(self.options.scene, self.options.centre)
        extent = self.scene.extent
        diagonal = float(np.hypot(*(extent[1] - extent[0])))
        if self.options.robot == "sample" and config.start_goal_distance >= 0.9 * diagonal:
            raise ValueError(
                f"the robot's start-goal distance ({config.start_goal_distance} m) must be < 0.9 x the diagonal of "
                f"scene {self.options.scene!r} ({0.9 * diagonal:.2f} m); lower min_start_goal_distance"
            )

    @property
    def num_slots(self) -> int:
        """P: the pedestrian slots the replay needs (the most pedestrians present at once)."""
        return self.scene.max_present

    @functools.cached_property
    def table(self) -> ReplayTable:
        """The scene sampled at the world's ``dt`` (built at the first reset: config checks build the
        scenario without resetting it)."""
        return _table(self.options.scene, self.options.centre, self.config.dt, self.device, torch.get_default_dtype())

    @functools.cached_property
    def _points(self) -> Tensor:
        """(M, 2) metres: every recorded position of the scene, where a sampled start or goal lies."""
        points = np.concatenate([r.points for r in self.scene.recordings])
        return torch.from_numpy(points).to(device=self.device, dtype=torch.get_default_dtype())

    @property
    def placement_extent(self) -> float:
        return float(np.abs(self.scene.extent).max())

    # ------------------------------------------------------------------ reset

    def place(
        self,
        gen: torch.Generator,
        robot_radii: Tensor,
        pedestrian_radii: Tensor,
        geometry: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        placed = self.place_replay(gen, robot_radii, pedestrian_radii)
        return placed.positions, placed.goals

    def place_replay(self, gen: torch.Generator, robot_radii: Tensor, pedestrian_radii: Tensor) -> ReplayPlacement:
        """The windows, pedestrians and robots of n worlds being reset; radii (n, R) and (n, P) metres."""
        if self.options.robot == "replace":
            return self._replace(gen, robot_radii, pedestrian_radii)
        n, P = pedestrian_radii.shape
        starts = self.table.window_starts(self.config.max_steps)
        rows = starts[torch.randint(starts.numel(), (n,), generator=gen, device=self.device)]
        removed = torch.full((n,), -1, dtype=torch.long, device=self.device)
        frame = self.table.frame(rows, removed, P)

        def conflicts(pairs: Tensor, w: Tensor) -> Tensor:
            on_pedestrian = overlaps(
                pairs[..., :2], robot_radii[w], frame.positions[w], pedestrian_radii[w], PLACEMENT_GAP
            )
            return self.robot_conflicts(pairs, robot_radii[w]) | (on_pedestrian & frame.present[w, None]).any(dim=-1)

        pairs = place_agents(gen, self.robot_pairs, conflicts, n, robot_radii.shape[1], "robot")
        return self._placement(pairs[..., :2], pairs[..., 2:], frame, rows, removed, None)

    def _replace(self, gen: torch.Generator, robot_radii: Tensor, pedestrian_radii: Tensor) -> ReplayPlacement:
        """The ``replace`` protocol: each world's robot takes over an eligible walk, redrawn (in rounds,
        as :func:`~marl_crowd.scenarios.place_agents`) while it starts touching another pedestrian."""
        n, P = pedestrian_radii.shape
        walks, dt = self.table.walks, self.config.dt
        eligible = (
            (
                ((walks.goals - walks.starts).norm(dim=-1) >= self.options.min_walk)
                & (self.options.time_factor * walks.durations <= self.config.max_steps * dt)
            )
            .nonzero()
            .squeeze(1)
        )
        if eligible.numel() == 0:
            raise RuntimeError(
                f"scene {self.options.scene!r} has no walk of at least {self.options.min_walk} m whose time x "
                f"{self.options.time_factor} fits in max_steps={self.config.max_steps} steps of {dt} s; raise "
                "max_steps or lower min_walk"
            )
        choice = eligible[torch.randint(eligible.numel(), (n,), generator=gen, device=self.device)]
        pending = torch.arange(n, device=self.device)
        for _ in range(MAX_ROUNDS):
            frame = self.table.frame(walks.rows[choice[pending]], walks.ids[choice[pending]], P)
            touching = overlaps(
                walks.starts[choice[pending], None],
                robot_radii[pending, :1],
                frame.positions,
                pedestrian_radii[pending],
                0.0,
            )[:, 0]
            pending = pending[(touching & frame.present).any(dim=-1)]
            if pending.numel() == 0:
                break
            redrawn = eligible[torch.randint(eligible.numel(), (n,), generator=gen, device=self.device)]
            choice[pending] = redrawn[pending]
        else:
            raise RuntimeError(
                f"could not find a walk to replace whose start is clear of the other pedestrians in {pending.numel()} "
                f"world(s) after {MAX_ROUNDS} rounds; lower the pedestrian or robot radius"
            )
        rows, removed = walks.rows[choice], walks.ids[choice]
        budget = torch.ceil(self.options.time_factor * walks.durations[choice] / dt - 1e-9).long().clamp_min(1)
        frame = self.table.frame(rows, removed, P)
        return self._placement(walks.starts[choice, None], walks.goals[choice, None], frame, rows, removed, budget)

    def _placement(
        self,
        robot_start: Tensor,
        robot_goal: Tensor,
        frame: ReplayFrame,
        rows: Tensor,
        removed: Tensor,
        budget: Tensor | None,
    ) -> ReplayPlacement:
        positions = torch.cat([robot_start, frame.positions], dim=1)
        goals = torch.cat([robot_goal, frame.goals], dim=1)
        return ReplayPlacement(positions, goals, frame, rows, removed, budget)

    def robot_candidates(self, gen: torch.Generator, n: int, count: int) -> tuple[Tensor, Tensor]:
        """(start, goal) proposals, each (n, count, 2) metres: recorded positions of the scene."""
        picks = torch.randint(self._points.shape[0], (2, n, count), generator=gen, device=self.device)
        return self._points[picks[0]], self._points[picks[1]]

    def respawn_robots(
        self,
        gen: torch.Generator,
        respawning: Tensor,
        positions: Tensor,
        robot_goals: Tensor,
        radii: Tensor,
        present: Tensor,
        geometry: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        if self.options.robot == "replace":
            raise ValueError("eth_ucy[robot=replace] runs one episode per window: respawn_robots must be off")
        return super().respawn_robots(gen, respawning, positions, robot_goals, radii, present, geometry)

    # ------------------------------------------------------------------ episode

    def arrival_goals(self, gen: torch.Generator, arrivals: Arrivals) -> Tensor:
        return arrivals.goals[arrivals.world, arrivals.index]

    def arrival_tolerance(self, radii: Tensor) -> Tensor:
        # a distance is never below -1: no replayed pedestrian arrives (nor draws a new goal)
        return torch.full_like(radii, -1.0)
