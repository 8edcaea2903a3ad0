"""Drive straight at the goal at full speed, ignoring everyone: the crowd-blind reference robot.

It reads only the observation (through :func:`~marl_crowd.policies.observation.split_observation`), like
every robot controller, so it runs unchanged on the batched world, the PettingZoo view or a
recording.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from marl_crowd.policies.observation import split_observation
from marl_crowd.policies.robot_models import robot_model
from marl_crowd.policies.robots.base import Controller, ControllerContext


class GoalSeeking(Controller):
    """u = v_max toward the goal (single integrator); for the unicycle, turn toward the goal with
    gain ``heading_gain`` (1/s) and drive forward with the speed scaled by cos(heading error)."""

    def __init__(self, context: ControllerContext, heading_gain: float = 2.0) -> None:
        if context.layout.frame != "world":
            # controls act in the world frame, and the robot-frame observation hides the heading
            raise ValueError("goal seeking needs observation_frame='world'")
        if not heading_gain > 0:
            raise ValueError(f"heading_gain must be > 0 1/s, got {heading_gain!r}")
        self.layout, self.robot, self.heading_gain = context.layout, context.robot, heading_gain
        self.steers = robot_model(context.robot).steers

    def __call__(self, observations: Tensor) -> Tensor:
        """observations (N, D) -> controls (N, 2)."""
        parts = split_observation(observations, self.layout)
        to_goal = parts.goal - parts.position
        if not self.steers:
            return to_goal / to_goal.norm(dim=-1, keepdim=True).clamp_min(1e-9) * self.robot.v_max
        bearing = torch.atan2(to_goal[..., 1], to_goal[..., 0])
        error = torch.remainder(bearing - parts.heading + math.pi, 2 * math.pi) - math.pi
        v = self.robot.v_max * torch.clamp(torch.cos(error), min=0.0)
        omega = torch.clamp(self.heading_gain * error, -self.robot.omega_max, self.robot.omega_max)
        return torch.stack([v, omega], dim=-1)
