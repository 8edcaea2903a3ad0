"""The acceleration-limited unicycle (the authors' ``UnicycleDynamic``, ``crowd_sim/env/robot/robot.py``).

State ``[x, y, theta, v]``: the forward speed ``v`` is kept between steps
(``CrowdWorld.robot_state[..., 0]``, 0 m/s at each episode's start). Control
``u = [a, omega]``: acceleration m/s^2 with ``|a| <= acceleration_max`` (3 m/s^2, the authors'
default) and turn rate rad/s with ``|omega| <= omega_max``. The authors order it ``[omega, a]``;
ours puts the longitudinal component first, as the unicycle's ``[v, omega]``.

One explicit Euler step in the authors' order: the robot moves with the speed and heading it had,
``x' = x + dt v cos(theta)``, ``y' = y + dt v sin(theta)``; then ``v' = clip(v + dt a, 0, v_max)``
(forward only, as theirs) and ``theta' = wrap(theta + dt omega)``. The reported velocity is the
state's, ``v' [cos theta', sin theta']`` (their ``get_vel``): the observation carries the speed
the robot has now.

Controllers and the safety filter compute the unicycle's ``[v, omega]`` for it, at the same
look-ahead point; :meth:`UnicycleDynamic.from_velocity_control` turns that into the acceleration
that reaches ``v`` in one step, ``a = (v - v_now) / dt`` (saturating at ``acceleration_max``), and
passes ``omega`` through. A barrier condition therefore holds exactly only while the speed change
the filter asks for is within ``dt acceleration_max``; beyond it the robot lags by the rest.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from marl_crowd.policies.geometry import wrap_angle
from marl_crowd.policies.robot_models.base import RobotModel, RobotMotion
from marl_crowd.policies.robot_models.unicycle import Unicycle


class UnicycleDynamic(RobotModel):
    """The acceleration-limited unicycle (module docstring); ``robot_state[..., 0]`` is its speed, m/s."""

    name = "unicycle_dynamic"
    steers = True
    velocity_model = "unicycle"
    state_names = ("speed",)
    goal_radius = 0.6
    start_goal_distance = 6.0

    def step(self, position: Tensor, heading: Tensor, state: Tensor, control: Tensor, dt: float) -> RobotMotion:
        limits = self.limits
        a = control[..., 0].clamp(-limits.acceleration_max, limits.acceleration_max)
        omega = control[..., 1].clamp(-limits.omega_max, limits.omega_max)
        v = state[..., 0]
        moved = torch.stack([v * torch.cos(heading), v * torch.sin(heading)], dim=-1)
        new_v = (v + dt * a).clamp(0.0, limits.v_max)
        new_heading = wrap_angle(heading + dt * omega)
        velocity = torch.stack([new_v * torch.cos(new_heading), new_v * torch.sin(new_heading)], dim=-1)
        return RobotMotion(
            position + dt * moved,
            new_heading,
            new_v.unsqueeze(-1),
            velocity,
            torch.stack([a, omega], dim=-1),
            torch.stack([v, omega], dim=-1),
        )

    def action_bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        a, omega = self.limits.acceleration_max, self.limits.omega_max
        return (-a, -omega), (a, omega)

    def from_point_velocity(self, point_velocity: Tensor, heading: Tensor) -> Tensor:
        """The kinematic unicycle's ``[v, omega]`` at the same look-ahead point."""
        return Unicycle(dataclasses.replace(self.limits, model="unicycle")).from_point_velocity(point_velocity, heading)

    def from_velocity_control(self, control: Tensor, velocity: Tensor, heading: Tensor, dt: float) -> Tensor:
        speed = velocity[..., 0] * torch.cos(heading) + velocity[..., 1] * torch.sin(heading)
        return torch.stack([(control[..., 0] - speed) / dt, control[..., 1]], dim=-1)
