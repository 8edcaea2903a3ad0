"""The kinematic unicycle: ``u = [v, omega]`` (m/s, rad/s), ``|v| <= v_max``, ``|omega| <= omega_max``.

Explicit Euler: ``x' = x + dt v cos(theta)``, ``y' = y + dt v sin(theta)``,
``theta' = wrap(theta + dt omega)`` to [-pi, pi). The safety filter controls the look-ahead point
``p + lookahead [cos theta, sin theta]``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from marl_crowd.policies.geometry import wrap_angle
from marl_crowd.policies.robot_models.base import RobotModel, RobotMotion


class Unicycle(RobotModel):
    """The kinematic unicycle (module docstring): its motion, action bounds and defaults."""

    name = "unicycle"
    steers = True
    velocity_model = "unicycle"
    fused = True
    goal_radius = 0.6
    start_goal_distance = 6.0

    def step(self, position: Tensor, heading: Tensor, state: Tensor, control: Tensor, dt: float) -> RobotMotion:
        v = control[..., 0].clamp(-self.limits.v_max, self.limits.v_max)
        omega = control[..., 1].clamp(-self.limits.omega_max, self.limits.omega_max)
        velocity = torch.stack([v * torch.cos(heading), v * torch.sin(heading)], dim=-1)
        executed = torch.stack([v, omega], dim=-1)
        return RobotMotion(
            position + dt * velocity, wrap_angle(heading + dt * omega), state, velocity, executed, executed
        )

    def from_point_velocity(self, point_velocity: Tensor, heading: Tensor) -> Tensor:
        """``g^-1 p_dot``: ``v`` the component along the heading, ``omega`` the normal one over
        the look-ahead distance (which must be > 0), each clamped to its limit."""
        limits = self.limits
        cos, sin = torch.cos(heading), torch.sin(heading)
        v = (cos * point_velocity[..., 0] + sin * point_velocity[..., 1]).clamp(-limits.v_max, limits.v_max)
        omega = (-sin * point_velocity[..., 0] + cos * point_velocity[..., 1]) / limits.lookahead
        return torch.stack([v, omega.clamp(-limits.omega_max, limits.omega_max)], dim=-1)

    def action_bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        return (-self.limits.v_max, -self.limits.omega_max), (self.limits.v_max, self.limits.omega_max)
