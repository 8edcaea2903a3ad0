"""Rule: the externally driven pedestrians' rewards (:func:`~marl_crowd.rewards.pedestrian_reward`) and
observations, for the caller that drives them. Batched path only: the fused path steps no external
pedestrians."""

from __future__ import annotations

from typing import TYPE_CHECKING

from marl_crowd.rewards import pedestrian_reward
from marl_crowd.rules.rule import Rule, Step

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld


class PedestrianRewards(Rule):
    """The external pedestrians' rewards and observations."""

    name = "pedestrian_rewards"

    def torch(self, world: CrowdWorld, step: Step) -> None:
        if not world.external_pedestrians:
            return
        ext = world.external_index
        step.pedestrian_rewards = pedestrian_reward(
            world.config.reward,
            step.ped_distance_before[:, ext],
            step.ped_distance[:, ext],
            step.arrived[:, ext],
            step.ped_robot_gap_before,
            *step.ped_gaps,
        )
        step.pedestrian_observations = world.pedestrian_observations()[:, ext]

    def fused(self, world: CrowdWorld) -> None:
        return None


PEDESTRIAN_REWARDS = PedestrianRewards()
