"""Drive straight at the goal at full speed, ignoring everyone: the crowd-blind reference robot.

It reads only the observation (layout as data, see ``ObservationLayout.to_dict``), like every
robot policy, so it runs unchanged on the batched world, the PettingZoo view or a recording.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


class GoalSeeking:
    """u = v_max toward the goal (single integrator); for the unicycle, turn toward the goal with
    gain ``heading_gain`` and drive forward with the speed scaled by cos(heading error)."""

    def __init__(self, layout: dict, v_max: float = 1.5, omega_max: float = 1.5, heading_gain: float = 2.0) -> None:
        if layout["frame"] != "world":
            # controls act in the world frame, and the robot-frame observation hides the heading
            raise ValueError("GoalSeeking needs observation_frame='world'")
        self.robot_model = layout["robot_model"]
        self.v_max, self.omega_max, self.heading_gain = v_max, omega_max, heading_gain

    def __call__(self, observations: Tensor) -> Tensor:
        """observations (..., D) -> controls (..., 2)."""
        position, goal, theta = observations[..., 0:2], observations[..., 2:4], observations[..., 6]
        to_goal = goal - position
        distance = to_goal.norm(dim=-1, keepdim=True)
        if self.robot_model == "single_integrator":
            return to_goal / distance.clamp_min(1e-9) * self.v_max
        bearing = torch.atan2(to_goal[..., 1], to_goal[..., 0])
        error = torch.remainder(bearing - theta + math.pi, 2 * math.pi) - math.pi
        v = self.v_max * torch.clamp(torch.cos(error), min=0.0)
        omega = torch.clamp(self.heading_gain * error, -self.omega_max, self.omega_max)
        return torch.stack([v, omega], dim=-1)
