"""The paper's reward (§V-A) for robots, and a progress reward for learned pedestrians."""

from __future__ import annotations

import torch
from torch import Tensor

from marl_crowd.config import RewardConfig


def robot_reward(
    config: RewardConfig,
    reached: Tensor,
    collided: Tensor,
    previous_distance: Tensor,
    distance: Tensor,
    clearance: Tensor,
    controls: Tensor,
    unicycle: bool,
    dt: float,
) -> Tensor:
    """Reward (B, R) of one transition.

    +goal on arrival, collision (negative) on contact, otherwise ``progress_weight (d_{k-1} - d_k)``
    (collision wins over arrival in the same step); the unicycle always adds the rotation and
    backward-motion penalties; the optional discomfort penalty applies below
    ``discomfort_distance`` of clearance. Everything is scaled by ``config.scale``.

    Args:
        reached, collided: (B, R) bool; previous_distance, distance: (B, R) metres to the goal;
        clearance: (B, R) metres to the nearest agent surface; controls: (B, R, 2) executed.
    """
    progress = config.progress_weight * (previous_distance - distance)
    reward = torch.where(collided, torch.full_like(progress, config.collision),
                         torch.where(reached, torch.full_like(progress, config.goal), progress))
    if unicycle:
        v, omega = controls[..., 0], controls[..., 1]
        reward = reward - config.rotation_weight * (omega * dt) ** 2
        reward = reward - config.backward_weight * torch.where(v < 0, -v, torch.zeros_like(v))
    if config.discomfort_weight > 0 and config.discomfort_distance > 0:
        too_close = (clearance < config.discomfort_distance) & ~collided
        reward = reward + torch.where(too_close, config.discomfort_weight * (clearance - config.discomfort_distance) * dt,
                                      torch.zeros_like(reward))
    return reward * config.scale


def pedestrian_reward(
    config: RewardConfig, previous_distance: Tensor, distance: Tensor, reached: Tensor, in_contact: Tensor
) -> Tensor:
    """Reward (B, P) of a pedestrian: progress toward its goal (distances before and after the
    step, metres), a bonus when it reaches it, a penalty per step in contact with anyone."""
    reward = config.progress_weight * (previous_distance - distance)
    reward = reward + config.pedestrian_goal * reached.to(reward.dtype)
    return reward + config.pedestrian_collision * in_contact.to(reward.dtype)
