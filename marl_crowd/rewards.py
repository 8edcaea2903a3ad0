"""Robot rewards, by reward set (the paper's text or its code), and a progress reward for learned pedestrians."""

from __future__ import annotations

import torch
from torch import Tensor

from marl_crowd.config import RewardConfig

# The constants of the paper code's reward (its social_nav_var_num.yaml and config/robot/*.yaml).
CODE_SUCCESS = 20.0
CODE_COLLISION = -20.0
CODE_DISCOMFORT_DISTANCE = 0.25  # m of clearance below which the discomfort term replaces progress
CODE_DISCOMFORT_WEIGHT = 10.0
CODE_PROGRESS_WEIGHT = {False: 2.0, True: 3.0}  # single integrator, unicycle
CODE_SPIN_WEIGHT = 4.5  # unicycle only, as the backward weight
CODE_BACKWARD_WEIGHT = 0.1
CODE_STEP_PENALTY = -0.025
CODE_DIVISOR = 10.0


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
    v_max: float,
    omega_max: float,
) -> Tensor:
    """Reward (B, R) of one transition, of the set ``config.set``.

    Args:
        reached, collided: (B, R) bool (collision wins over arrival in the same step);
        previous_distance, distance: (B, R) metres to the goal; clearance: (B, R) metres to the
        nearest agent surface; controls: (B, R, 2) executed; dt s; v_max m/s, omega_max rad/s:
        the robot's limits.
    """
    if config.set == "paper_code":
        return paper_code_reward(reached, collided, previous_distance, distance, clearance, controls, unicycle, dt,
                                 v_max, omega_max)
    return paper_text_reward(config, reached, collided, previous_distance, distance, clearance, controls, unicycle, dt)


def paper_text_reward(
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
    """The paper's text: +goal on arrival, collision (negative) on contact, otherwise
    ``progress_weight (d_{k-1} - d_k)``; the unicycle always adds the rotation and backward-motion
    penalties; the optional discomfort penalty applies below ``discomfort_distance`` of
    clearance. Everything is scaled by ``config.scale``. Arguments as :func:`robot_reward`'s.
    """
    progress = config.progress_weight * (previous_distance - distance)
    reward = _terminal_or(reached, collided, config.goal, config.collision, progress)
    if unicycle:
        reward = _minus_unicycle_penalties(reward, controls, dt, config.rotation_weight, config.backward_weight)
    if config.discomfort_weight > 0 and config.discomfort_distance > 0:
        too_close = (clearance < config.discomfort_distance) & ~collided
        discomfort = config.discomfort_weight * (clearance - config.discomfort_distance) * dt
        reward = reward + torch.where(too_close, discomfort, torch.zeros_like(reward))
    return reward * config.scale


def paper_code_reward(
    reached: Tensor,
    collided: Tensor,
    previous_distance: Tensor,
    distance: Tensor,
    clearance: Tensor,
    controls: Tensor,
    unicycle: bool,
    dt: float,
    v_max: float,
    omega_max: float,
) -> Tensor:
    """The paper's code (``SocialNav._compute_reward_and_done``), divided by 10:

    +20 on arrival, -20 on contact; otherwise, below 0.25 m of clearance, the discomfort term
    ``10 (clearance - 0.25) dt`` *instead of* progress, else the progress ``k_p (d_{k-1} - d_k)``
    clipped to +/- ``dt v_max k_p`` (k_p = 2 single integrator, 3 unicycle). The unicycle adds
    ``-4.5 (omega dt)^2`` and ``-0.1 |v|`` for v < 0, clipped at their values at omega_max and
    v_max; every step, terminal ones too, adds -0.025. Arguments as :func:`robot_reward`'s.

    The clips are the code's; the world's motion never reaches them (a step moves at most
    ``v_max dt``, executed controls are within the limits).
    """
    k_p = CODE_PROGRESS_WEIGHT[unicycle]
    bound = dt * v_max * k_p
    progress = (k_p * (previous_distance - distance)).clamp(-bound, bound)
    discomfort = CODE_DISCOMFORT_WEIGHT * (clearance - CODE_DISCOMFORT_DISTANCE) * dt
    shaping = torch.where(clearance < CODE_DISCOMFORT_DISTANCE, discomfort, progress)
    reward = _terminal_or(reached, collided, CODE_SUCCESS, CODE_COLLISION, shaping)
    if unicycle:
        limited = torch.stack([controls[..., 0].clamp(-v_max, v_max), controls[..., 1].clamp(-omega_max, omega_max)],
                              dim=-1)
        reward = _minus_unicycle_penalties(reward, limited, dt, CODE_SPIN_WEIGHT, CODE_BACKWARD_WEIGHT)
    return (reward + CODE_STEP_PENALTY) / CODE_DIVISOR


def _terminal_or(reached: Tensor, collided: Tensor, goal: float, collision: float, otherwise: Tensor) -> Tensor:
    """``collision`` where collided, else ``goal`` where reached, else ``otherwise`` (B, R)."""
    return torch.where(collided, torch.full_like(otherwise, collision),
                       torch.where(reached, torch.full_like(otherwise, goal), otherwise))


def _minus_unicycle_penalties(reward: Tensor, controls: Tensor, dt: float, rotation_weight: float,
                              backward_weight: float) -> Tensor:
    """``reward`` (B, R) minus ``rotation_weight (omega dt)^2`` and ``backward_weight |v|`` (for
    v < 0) of the executed [v, omega] controls (B, R, 2)."""
    v, omega = controls[..., 0], controls[..., 1]
    reward = reward - rotation_weight * (omega * dt) ** 2
    return reward - backward_weight * torch.where(v < 0, -v, torch.zeros_like(v))


def pedestrian_reward(
    config: RewardConfig, previous_distance: Tensor, distance: Tensor, reached: Tensor, in_contact: Tensor
) -> Tensor:
    """Reward (B, P) of a pedestrian: progress toward its goal (distances before and after the
    step, metres), a bonus when it reaches it, a penalty per step in contact with anyone."""
    reward = config.progress_weight * (previous_distance - distance)
    reward = reward + config.pedestrian_goal * reached.to(reward.dtype)
    return reward + config.pedestrian_collision * in_contact.to(reward.dtype)
