"""The safety layer's motion model of each observed obstacle: the constant-velocity GMM
(:func:`marl_crowd.safety.gmm.constant_velocity_gmm`), a pedestrian's or another robot's by the kind of the
observation slot the obstacle sits in (:attr:`~marl_crowd.policies.observation.RobotObservation.robot_slots`)."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from marl_crowd.policies.observation import RobotObservation
from marl_crowd.safety.gmm import PAPER_GMM_STDS, GaussianMixture, constant_velocity_gmm

#: A 3-mode constant-velocity GMM: (weights, isotropic stds m/s, lateral_ratio).
GMMParameters = tuple[Sequence[float], Sequence[float], float]

#: Factor on the pedestrian GMM's stds that gives the default GMM of another robot's velocity: a
#: robot executes its control exactly (no motion noise) and changes it smoothly, so it is more
#: predictable than a pedestrian. The default robot GMM is the paper's pedestrian GMM (same
#: weights and lateral modes) with these stds.
ROBOT_GMM_STD_SCALE = 0.5
ROBOT_GMM_STDS: tuple[float, ...] = tuple(ROBOT_GMM_STD_SCALE * s for s in PAPER_GMM_STDS)


def obstacle_gmm(parts: RobotObservation, pedestrian: GMMParameters, robot: GMMParameters) -> GaussianMixture:
    """The GMM (N, K, 3 modes) of every obstacle slot of ``parts``: ``robot``'s in the robot slots,
    ``pedestrian``'s in the others (all of them when the layout keeps no robot slots)."""
    slots = parts.robot_slots
    if slots.start == slots.stop:
        return constant_velocity_gmm(parts.obstacle_vel, *pedestrian)
    people = constant_velocity_gmm(parts.obstacle_vel[:, : slots.start], *pedestrian)
    robots = constant_velocity_gmm(parts.obstacle_vel[:, slots], *robot)
    return GaussianMixture(
        **{
            name: torch.cat([getattr(people, name), getattr(robots, name)], dim=1)
            for name in ("weights", "means", "stds")
        }
    )
