"""Scenarios: where robots and pedestrians start and where they go, batched over worlds.

A scenario is a small class, built from a :class:`ScenarioConfig` (the few numbers of the world
it reads), that proposes positions for all agents of the worlds being reset; :func:`place_agents`
redraws, round after round, every agent that conflicts with an agent before it (or with the
agents already there) until no conflict is left. Each round is one vectorised pass over the
worlds and agents, so a reset costs a handful of rounds rather than a loop over agents.

This module is a leaf of the package: the world config validates ``scenario`` against
:data:`SCENARIOS` and builds the :class:`ScenarioConfig`, so nothing here knows the config.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

#: Redraw rounds before placement gives up.
MAX_ROUNDS = 500


def _uniform(gen: torch.Generator, shape: tuple[int, ...], low: float, high: float, device: torch.device) -> Tensor:
    return torch.rand(shape, generator=gen, device=device) * (high - low) + low


@dataclass(frozen=True)
class ScenarioConfig:
    """What a scenario reads of its world, in metres.

    Attributes:
        arena_size: side of the square arena, centred on the origin.
        robot_radius, pedestrian_radius: radii of the agents, by which uniform positions are
            inset from the arena's edges.
    """

    arena_size: float
    robot_radius: float
    pedestrian_radius: float


class Scenario:
    """Base scenario: uniform positions in the arena (inset by the agent radius)."""

    def __init__(self, config: ScenarioConfig, device: torch.device) -> None:
        self.config = config
        self.device = device
        self.half = config.arena_size / 2

    def _in_arena(self, gen: torch.Generator, shape: tuple[int, ...], inset: float) -> Tensor:
        return _uniform(gen, (*shape, 2), -self.half + inset, self.half - inset, self.device)

    def robot_candidates(self, gen: torch.Generator, n: int, count: int) -> tuple[Tensor, Tensor]:
        """(start, goal) proposals for ``count`` robots of ``n`` worlds, each (n, count, 2) metres."""
        inset = self.config.robot_radius
        return self._in_arena(gen, (n, count), inset), self._in_arena(gen, (n, count), inset)

    def pedestrian_candidates(self, gen: torch.Generator, n: int, count: int) -> Tensor:
        """Start proposals (n, count, 2) metres."""
        return self._in_arena(gen, (n, count), self.config.pedestrian_radius)

    def pedestrian_goals(self, gen: torch.Generator, positions: Tensor, goals: Tensor | None) -> Tensor:
        """New goals (..., 2) for pedestrians at ``positions`` (..., 2); ``goals`` are the ones they
        reached (None at reset)."""
        return self._in_arena(gen, tuple(positions.shape[:-1]), self.config.pedestrian_radius)


class RandomScenario(Scenario):
    """The paper's sampling: uniform starts and goals in the arena, robot start-goal >= d_min."""


class CircleCrossing(Scenario):
    """Agents start on a circle (radius 0.4 x arena) and head for the antipodal point."""

    jitter = 0.25  # metres of uniform noise on each point, so that crossings are not all exact

    @property
    def radius(self) -> float:
        return 0.4 * self.config.arena_size

    def _on_circle(self, gen: torch.Generator, shape: tuple[int, ...]) -> Tensor:
        angle = _uniform(gen, shape, -math.pi, math.pi, self.device)
        return torch.stack([angle.cos(), angle.sin()], dim=-1) * self.radius + self._jitter(gen, shape)

    def _jitter(self, gen: torch.Generator, shape: tuple[int, ...]) -> Tensor:
        return _uniform(gen, (*shape, 2), -self.jitter, self.jitter, self.device)

    def robot_candidates(self, gen: torch.Generator, n: int, count: int) -> tuple[Tensor, Tensor]:
        start = self._on_circle(gen, (n, count))
        return start, -start + self._jitter(gen, (n, count))

    def pedestrian_candidates(self, gen: torch.Generator, n: int, count: int) -> Tensor:
        return self._on_circle(gen, (n, count))

    def pedestrian_goals(self, gen: torch.Generator, positions: Tensor, goals: Tensor | None) -> Tensor:
        origin = positions if goals is None else goals
        return -origin + self._jitter(gen, tuple(positions.shape[:-1]))


class SquareCrossing(Scenario):
    """Pedestrians start near the left or right edge and cross to the opposite one."""

    edge = 0.4  # fraction of the arena size from the centre to a start/goal line

    def _edge_points(self, gen: torch.Generator, side: Tensor) -> Tensor:
        x = side * self.edge * self.config.arena_size
        y = _uniform(gen, tuple(side.shape), -self.half + 1.0, self.half - 1.0, self.device)
        return torch.stack([x, y], dim=-1)

    def _random_side(self, gen: torch.Generator, shape: tuple[int, ...]) -> Tensor:
        return torch.randint(0, 2, shape, generator=gen, device=self.device).float() * 2 - 1

    def pedestrian_candidates(self, gen: torch.Generator, n: int, count: int) -> Tensor:
        side = self._random_side(gen, (n, count))
        start = self._edge_points(gen, side)
        # spread starts over the half-arena so that a full crowd fits
        start[..., 0] += _uniform(gen, tuple(side.shape), -1.0, 1.0, self.device) * side
        return start

    def pedestrian_goals(self, gen: torch.Generator, positions: Tensor, goals: Tensor | None) -> Tensor:
        origin = positions if goals is None else goals
        return self._edge_points(gen, -torch.sign(origin[..., 0]).masked_fill(origin[..., 0] == 0, 1.0))


SCENARIOS: dict[str, type[Scenario]] = {
    "random": RandomScenario,
    "circle_crossing": CircleCrossing,
    "square_crossing": SquareCrossing,
}


def overlaps(a: Tensor, a_radius: Tensor, b: Tensor, b_radius: Tensor, gap: float) -> Tensor:
    """(n, A, K) bool: disc i of ``a`` (n, A, 2) comes closer than ``gap`` metres to disc k of ``b``
    (n, K, 2); radii (n, A) and (n, K) metres."""
    offset = a.unsqueeze(2) - b.unsqueeze(1)
    reach = a_radius[..., None] + b_radius[:, None, :] + gap
    return offset.square().sum(-1) < reach.square()


def overlaps_earlier(positions: Tensor, radii: Tensor, gap: float) -> Tensor:
    """(n, A) bool: disc i of ``positions`` (n, A, 2) overlaps one of the discs 0..i-1."""
    A = positions.shape[1]
    earlier = torch.ones(A, A, dtype=torch.bool, device=positions.device).tril(-1)
    return (overlaps(positions, radii, positions, radii, gap) & earlier).any(dim=-1)


def place_agents(
    gen: torch.Generator,
    propose: Callable[[torch.Generator, int, int], Tensor],
    conflicts: Callable[[Tensor], Tensor],
    num_worlds: int,
    num_agents: int,
    what: str,
) -> Tensor:
    """Draw agents until none conflicts, redrawing only the conflicting ones each round.

    Args:
        propose: ``propose(gen, n, A) -> (n, A, D)`` proposals (D = 2 for a position, 4 for a
            start-goal pair).
        conflicts: ``conflicts(proposals) -> (n, A) bool``; agent i may only conflict with
            agents before it (and fixed ones), so agent 0 settles first, then agent 1, ...
    Returns:
        (n, A, D).
    Raises:
        RuntimeError when a world still has conflicts after :data:`MAX_ROUNDS` rounds.
    """
    positions = propose(gen, num_worlds, num_agents)
    for _ in range(MAX_ROUNDS):
        bad = conflicts(positions)
        if not bool(bad.any()):
            return positions
        positions = torch.where(bad.unsqueeze(-1), propose(gen, num_worlds, num_agents), positions)
    worlds = int(bad.any(dim=1).sum())
    raise RuntimeError(
        f"could not place the {what}s without overlap in {worlds} world(s) after {MAX_ROUNDS} rounds; "
        f"lower the number or radius of the agents"
    )
