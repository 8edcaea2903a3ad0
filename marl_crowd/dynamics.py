"""Pedestrian motion noise.

The robots' motion is their model's (:mod:`marl_crowd.policies.robot_models`); the speed saturation
both use lives in :mod:`marl_crowd.policies.geometry`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from marl_crowd.config import MotionNoiseConfig
from marl_crowd.policies.geometry import rotate

__all__ = ["perturb_velocities"]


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
