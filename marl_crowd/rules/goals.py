"""Rule: a present robot that has not collided reaches its goal when its centre is within
``robot.goal_radius`` of it."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np

from marl_crowd.rules.numerics import float32s, norm
from marl_crowd.rules.rule import FusedRule, Rule, Step

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld


@numba.njit(cache=True)
def goals_kernel(positions, goals, present, collided, goal_radius, distance, reached):
    """``distance`` (B, R) m of each robot to its goal and ``reached`` (B, R) bool."""
    B, R = distance.shape
    for w in range(B):
        for i in range(R):
            distance[w, i] = norm(positions[w, i, 0] - goals[w, i, 0], positions[w, i, 1] - goals[w, i, 1])
            reached[w, i] = present[w, i] and not collided[w, i] and distance[w, i] < goal_radius


class Goals(Rule):
    """The robots' distances to their goals, and which reached them."""

    name = "goals"

    def torch(self, world: CrowdWorld, step: Step) -> None:
        R = world.num_robots
        step.distance = (world.positions[:, :R] - world.goals[:, :R]).norm(dim=-1)
        step.reached = step.active & ~step.collided & (step.distance < world.config.robot.goal_radius)

    def fused(self, world: CrowdWorld) -> FusedRule:
        """Writes ``step.distance``, ``step.reached``."""
        B, R, goal_radius = world.num_worlds, world.num_robots, float32s(world.config.robot.goal_radius)[0]

        def run(world: CrowdWorld, step: Step) -> None:
            state = step.state
            step.distance, step.reached = np.empty((B, R), dtype=np.float32), np.empty((B, R), dtype=np.bool_)
            goals_kernel(
                state.positions,
                state.goals,
                state.present,
                step.collided,
                goal_radius,
                step.distance,
                step.reached,
            )

        return run


GOALS = Goals()
