"""Small batched 2-D geometry helpers."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def rotate(vectors: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate (..., 2) vectors by the angle whose ``cos`` and ``sin`` broadcast against (...)."""
    x, y = vectors[..., 0], vectors[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)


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


def wrap_angle(angle: Tensor) -> Tensor:
    """Angles (...) rad wrapped to [-pi, pi)."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi
