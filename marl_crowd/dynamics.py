"""Robot and pedestrian kinematics (explicit Euler over one step dt).

Controls beyond a robot's limits saturate, as its actuators would: the single integrator's speed
at ``v_max`` (the norm, keeping the direction), the unicycle's ``|v| <= v_max``,
``|omega| <= omega_max``; a finite control of any size (1e20, 3e38) saturates, in its direction.
Non-finite controls never get here: the world rejects them.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from marl_crowd.config import MotionNoiseConfig
from marl_crowd.policies.geometry import rotate


def safe_speed(dtype: torch.dtype) -> float:
    """The power of two below which a (..., 2) velocity of ``dtype`` has a finite norm: 2^63 m/s in float32."""
    return 2.0 ** (math.frexp(torch.finfo(dtype).max)[1] // 2 - 1)


def shrink_huge(velocity: Tensor) -> Tensor:
    """(..., 2) commanded velocities whose norm :func:`saturate_speed` can take, directions kept.

    The norm of a finite float32 velocity overflows to inf beyond ~1.8e19 m/s, and limit / inf
    would stop the agent instead of saturating it: a velocity whose largest component exceeds
    :func:`safe_speed` (a power of two, so these scalings are exact) is divided down to it; every
    other one is divided by exactly 1, so that its result keeps its bits. For what a user commands
    (robot controls, external pedestrians' actions); the models' velocities never come near.
    """
    safe = safe_speed(velocity.dtype)
    return velocity / (velocity.abs().amax(dim=-1, keepdim=True).clamp_min(safe) / safe)


def saturate_speed(velocity: Tensor, limit: Tensor | float) -> Tensor:
    """Scale (..., 2) velocities (of finite norm: :func:`shrink_huge`) down to at most ``limit``
    (broadcast against (...)) m/s."""
    speed = velocity.norm(dim=-1)
    scale = torch.clamp(
        torch.as_tensor(limit, dtype=velocity.dtype, device=velocity.device) / speed.clamp_min(1e-12), max=1.0
    )
    return velocity * scale.unsqueeze(-1)


def single_integrator_step(position: Tensor, control: Tensor, v_max: float, dt: float) -> tuple[Tensor, Tensor]:
    """p' = p + dt u with ||u|| <= v_max. Returns (new position, executed velocity), (..., 2) each."""
    velocity = saturate_speed(shrink_huge(control), v_max)
    return position + dt * velocity, velocity


def unicycle_step(
    position: Tensor, heading: Tensor, control: Tensor, v_max: float, omega_max: float, dt: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """x' = x + dt v cos(theta), y' = y + dt v sin(theta), theta' = wrap(theta + dt omega).

    Args: position (..., 2) m, heading (...) rad, control (..., 2) [v m/s, omega rad/s].
    Returns: new position, new heading, world-frame velocity (..., 2), executed control (..., 2).
    """
    v = control[..., 0].clamp(-v_max, v_max)
    omega = control[..., 1].clamp(-omega_max, omega_max)
    velocity = torch.stack([v * torch.cos(heading), v * torch.sin(heading)], dim=-1)
    new_heading = torch.remainder(heading + dt * omega + math.pi, 2 * math.pi) - math.pi
    return position + dt * velocity, new_heading, velocity, torch.stack([v, omega], dim=-1)


def perturb_velocities(nominal: Tensor, noise: MotionNoiseConfig, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """Sample executed velocities from the 3-mode GMM around the nominal ones.

    Mode m (drawn with ``noise.weights``) rotates the nominal velocity by ``noise.mode_angles[m]``
    (speed kept) and adds isotropic Gaussian noise of std ``noise.stds[m]``.

    Args: nominal (B, P, 2) m/s. Returns (executed velocities (B, P, 2), modes (B, P) long).
    """
    weights = torch.tensor(noise.weights, dtype=nominal.dtype, device=nominal.device)
    draw = torch.rand(nominal.shape[:-1], generator=gen, device=nominal.device, dtype=nominal.dtype)
    modes = torch.searchsorted(torch.cumsum(weights, 0)[:-1].contiguous(), draw.contiguous(), right=True)
    angles = torch.tensor(noise.mode_angles, dtype=nominal.dtype, device=nominal.device)[modes]
    stds = torch.tensor(noise.stds, dtype=nominal.dtype, device=nominal.device)[modes]
    rotated = rotate(nominal, torch.cos(angles), torch.sin(angles))
    gaussian = torch.randn(nominal.shape, generator=gen, device=nominal.device, dtype=nominal.dtype)
    return rotated + stds.unsqueeze(-1) * gaussian, modes
