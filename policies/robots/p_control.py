"""The paper's code's nominal control: proportional to the goal offset, saturated at v_max.

``SingleIntegrator.nominal_input`` of the authors' ``robot.py``: per axis, the offset to the goal
less a dead zone of 0.05 m, times the gain (1/s; the code's k_v = 1), the vector saturated at
v_max. For the unicycle the code's CBF-QP uses the same velocity for the look-ahead point
(``nominal_input_SI``); here it is mapped to ``[v, omega]`` by the inverse of the look-ahead
point's kinematics, ``v = c v_x + s v_y``, ``omega = (-s v_x + c v_y) / l``, then clipped to the
limits (the model's ``from_point_velocity``). Crowd-blind, like goal seeking; it is the nominal of
the baselines' ``nominal="p_control"``.
"""

from __future__ import annotations

from torch import Tensor

from marl_crowd.policies.observation import split_observation
from marl_crowd.policies.robot_models import robot_model
from marl_crowd.policies.robots.base import Controller, ControllerContext


class PControl(Controller):
    """u = sat_{v_max}(gain * deadzone(goal - p)); ``dead_zone`` m per axis, ``gain`` 1/s."""

    def __init__(self, context: ControllerContext, gain: float = 1.0, dead_zone: float = 0.05) -> None:
        if context.layout.frame != "world":
            raise ValueError("p_control needs observation_frame='world'")
        if not gain > 0:
            raise ValueError(f"gain must be > 0 1/s, got {gain!r}")
        if not dead_zone >= 0:
            raise ValueError(f"dead_zone must be >= 0 m, got {dead_zone!r}")
        self.model = robot_model(context.robot)
        if self.model.steers and not context.robot.lookahead > 0:
            raise ValueError(f"p_control for the {self.model.name} needs a look-ahead distance > 0 (lookahead)")
        self.layout, self.robot, self.gain, self.dead_zone = context.layout, context.robot, gain, dead_zone

    def __call__(self, observations: Tensor) -> Tensor:
        """observations (N, D) -> controls (N, 2)."""
        parts = split_observation(observations, self.layout)
        offset = parts.goal - parts.position
        offset = offset.sign() * (offset.abs() - self.dead_zone).clamp_min(0.0)
        velocity = self.gain * offset
        velocity = velocity * (self.robot.v_max / velocity.norm(dim=-1, keepdim=True).clamp_min(1e-12)).clamp(max=1.0)
        return self.model.from_point_velocity(velocity, parts.heading)
