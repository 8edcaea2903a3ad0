"""The single integrator: ``p' = p + dt u``, ``u = [v_x, v_y]`` m/s with ``||u|| <= v_max``.

A command beyond ``v_max`` saturates along its direction, however large (1e20, 3e38: shrunk to a
finite norm first, :func:`~marl_crowd.policies.geometry.shrink_huge`). The heading is the executed
velocity's direction, kept while the robot stands (the world may report the authors' code's
instead, ``RobotConfig.heading``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from marl_crowd.policies.geometry import saturate_speed, shrink_huge
from marl_crowd.policies.robot_models.base import RobotModel, RobotMotion


class SingleIntegrator(RobotModel):
    """The single integrator (module docstring): its motion, action bounds and defaults."""

    name = "single_integrator"
    steers = False
    velocity_model = "single_integrator"
    fused = True
    goal_radius = 0.3
    start_goal_distance = 8.0

    def step(self, position: Tensor, heading: Tensor, state: Tensor, control: Tensor, dt: float) -> RobotMotion:
        velocity = saturate_speed(shrink_huge(control), self.limits.v_max)
        moving = velocity.norm(dim=-1) > 1e-6
        new_heading = torch.where(moving, torch.atan2(velocity[..., 1], velocity[..., 0]), heading)
        return RobotMotion(position + dt * velocity, new_heading, state, velocity, velocity, velocity)

    def from_point_velocity(self, point_velocity: Tensor, heading: Tensor) -> Tensor:
        return point_velocity  # the control point is the robot, its control the velocity

    def action_bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        v = self.limits.v_max
        return (-v, -v), (v, v)
