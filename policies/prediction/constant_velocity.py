"""Constant-velocity trajectory prediction: each observed agent keeps its current velocity.

``p(t + k dt) = p(t) + k dt v(t)`` for k = 1..H -- CrowdNav++'s ``const_vel`` predictor and the
baseline every learned predictor must beat.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from marl_crowd.policies.observation import RobotObservation


def constant_velocity(positions: Tensor, velocities: Tensor, horizon: int, dt: float) -> Tensor:
    """positions (..., 2) m, velocities (..., 2) m/s -> (..., H, 2) m at t + dt, ..., t + H dt."""
    steps = dt * torch.arange(1, horizon + 1, dtype=positions.dtype, device=positions.device)
    return positions.unsqueeze(-2) + steps.unsqueeze(-1) * velocities.unsqueeze(-2)


class ConstantVelocityPredictor(nn.Module):
    """``predictor(parts) -> (N, K, H, 2)``: the K observed agents' positions over the next H steps
    of ``dt`` s, in the observation's frame (any frame: the motion is straight in all of them)."""

    needs_world_frame = False

    def __init__(self, horizon: int = 5, dt: float = 0.1) -> None:
        super().__init__()
        if not (isinstance(horizon, int) and horizon >= 1):
            raise ValueError(f"horizon must be an integer >= 1 (prediction steps), got {horizon!r}")
        if not dt > 0:
            raise ValueError(f"dt must be > 0 seconds per prediction step, got {dt!r}")
        self.horizon, self.dt = horizon, float(dt)

    def forward(self, parts: RobotObservation) -> Tensor:
        return constant_velocity(parts.obstacle_pos, parts.obstacle_vel, self.horizon, self.dt)
