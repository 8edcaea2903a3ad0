"""Robot rewards, by reward set (the paper's text or its code), and the rewards of learned pedestrians (social or
adversarial)."""

from __future__ import annotations

import torch
from torch import Tensor

from marl_crowd.config import RewardConfig
from marl_crowd.policies.observation import distances_to_others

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
        return paper_code_reward(
            reached, collided, previous_distance, distance, clearance, controls, unicycle, dt, v_max, omega_max
        )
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
        limited = torch.stack(
            [controls[..., 0].clamp(-v_max, v_max), controls[..., 1].clamp(-omega_max, omega_max)], dim=-1
        )
        reward = _minus_unicycle_penalties(reward, limited, dt, CODE_SPIN_WEIGHT, CODE_BACKWARD_WEIGHT)
    return (reward + CODE_STEP_PENALTY) / CODE_DIVISOR


def intrusion_penalty(
    config: RewardConfig,
    positions: Tensor,
    velocities: Tensor,
    radii: Tensor,
    present: Tensor,
    num_robots: int,
    dt: float,
) -> Tensor:
    """CrowdNav++'s penalty (their ``CrowdSimPred.calc_reward``) on predicted positions, (B, R).

    Every other present agent moves on at its current velocity for H =
    ``config.future_intrusion_steps`` steps of ``dt``; a robot whose disc overlaps one of them at
    step k (its position held where it is now) gets ``collision / 2^(k + 1)``, the earliest such
    step counting (theirs: 1/4 of the collision penalty one step ahead, 1/64 five steps ahead); 0
    without an intrusion or with H = 0.
    ``collision`` is the set's: ``config.collision * config.scale`` (paper_text) or the code's
    -20 / 10 (paper_code). Their predictions come from the policy's predictor; the world's are
    constant-velocity ones, the same for every policy.

    Args: positions, velocities (B, N, 2) m, m/s of the N agents after the step (robots first);
    radii (B, N) m; present (B, N) bool.
    """
    B, R, H = positions.shape[0], num_robots, config.future_intrusion_steps
    if H == 0:
        return positions.new_zeros(B, R)
    collision = config.collision * config.scale if config.set == "paper_text" else CODE_COLLISION / CODE_DIVISOR
    steps = torch.arange(1, H + 1, dtype=positions.dtype, device=positions.device)
    future = positions.unsqueeze(1) + (dt * steps)[None, :, None, None] * velocities.unsqueeze(1)  # (B, H, N, 2)
    gap = (future.unsqueeze(2) - positions[:, None, :R, None]).norm(dim=-1)  # (B, H, R, N)
    _, others = distances_to_others(positions, present, slice(0, R))  # (B, R, N)
    reach = radii[:, :R, None] + radii[:, None, :]
    intrudes = ((gap < reach.unsqueeze(1)) & others.unsqueeze(1)).any(-1)  # (B, H, R)
    penalties = collision / 2.0 ** (steps + 1)  # (H,), the nearest step the most negative
    return torch.where(intrudes, penalties[None, :, None], torch.zeros_like(gap[..., 0])).amin(1)


def _terminal_or(reached: Tensor, collided: Tensor, goal: float, collision: float, otherwise: Tensor) -> Tensor:
    """``collision`` where collided, else ``goal`` where reached, else ``otherwise`` (B, R)."""
    return torch.where(
        collided,
        torch.full_like(otherwise, collision),
        torch.where(reached, torch.full_like(otherwise, goal), otherwise),
    )


def _minus_unicycle_penalties(
    reward: Tensor, controls: Tensor, dt: float, rotation_weight: float, backward_weight: float
) -> Tensor:
    """``reward`` (B, R) minus ``rotation_weight (omega dt)^2`` and ``backward_weight |v|`` (for
    v < 0) of the executed [v, omega] controls (B, R, 2)."""
    v, omega = controls[..., 0], controls[..., 1]
    reward = reward - rotation_weight * (omega * dt) ** 2
    return reward - backward_weight * torch.where(v < 0, -v, torch.zeros_like(v))


def pedestrian_reward(
    config: RewardConfig,
    previous_distance: Tensor,
    distance: Tensor,
    reached: Tensor,
    previous_robot_gap: Tensor,
    robot_gap: Tensor,
    pedestrian_gap: Tensor,
) -> Tensor:
    """Reward (B, P) of a pedestrian's step, by ``config.pedestrian_objective``.

    ``"social"``: ``progress_weight (d_{k-1} - d_k)`` toward its goal, ``pedestrian_goal`` when it
    reaches it, ``pedestrian_collision`` while its disc touches anyone's, and, while its clearance
    c to the nearest agent is in (0, ``pedestrian_personal_space``), the personal-space intrusion
    ``pedestrian_intrusion (1 - c / pedestrian_personal_space)`` (0 at the edge, the full penalty
    at contact).

    ``"adversarial"`` (a stress test of robot policies): ``adversary_approach (g_{k-1} - g_k)``,
    closing the gap g (clipped at 0) to the nearest present robot (0 where no robot was present at
    either end), ``adversary_contact`` while touching a robot, and ``pedestrian_collision`` while
    touching another pedestrian: overlapping the crowd stays penalised, and the world bounds its
    speed at v_pref, so that an adversary stays a plausible pedestrian.

    Args:
        previous_distance, distance: (B, P) metres to its goal before and after the step;
        reached: (B, P) bool, it arrived; previous_robot_gap, robot_gap: (B, P) metres between its
        disc and the nearest present robot's before and after the step (inf without one);
        pedestrian_gap: (B, P) metres to the nearest other pedestrian's disc after the step.
    """
    touching_robot, touching_pedestrian = robot_gap <= 0, pedestrian_gap <= 0
    if config.pedestrian_objective == "adversarial":
        closing = previous_robot_gap.clamp_min(0) - robot_gap.clamp_min(0)
        closing = torch.where(torch.isfinite(closing), closing, torch.zeros_like(closing))  # a robot came or left
        return (
            config.adversary_approach * closing
            + config.adversary_contact * touching_robot.to(closing.dtype)
            + config.pedestrian_collision * touching_pedestrian.to(closing.dtype)
        )
    reward = config.progress_weight * (previous_distance - distance)
    reward = reward + config.pedestrian_goal * reached.to(reward.dtype)
    reward = reward + config.pedestrian_collision * (touching_robot | touching_pedestrian).to(reward.dtype)
    space = config.pedestrian_personal_space
    if space > 0:
        clearance = torch.minimum(robot_gap, pedestrian_gap)
        inside = (clearance > 0) & (clearance < space)
        reward = reward + torch.where(
            inside, config.pedestrian_intrusion * (1 - clearance / space), torch.zeros_like(reward)
        )
    return reward
