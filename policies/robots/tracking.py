"""Drive a robot model whose control is not a velocity with a controller that computes one.

The registered controllers compute the control of a velocity-level model -- the single
integrator's ``[v_x, v_y]`` or the unicycle's ``[v, omega]`` (``RobotModel.velocity_model``), the
two the safety filter's control point is written for. For a model with another control
(``unicycle_dynamic``: ``[a, omega]``) the registry builds the controller for the velocity-level
twin of the robot (:func:`velocity_level_context`: same limits, same observation) and wraps it in
:class:`VelocityTracking`, which maps each velocity-level control to the model's own
(``RobotModel.from_velocity_control``) from the robot's observed velocity and heading.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

from torch import Tensor

from marl_crowd.policies.observation import split_observation
from marl_crowd.policies.robot_models import RobotModel, robot_model
from marl_crowd.policies.robots.base import Controller, ControllerContext, RobotController, bind_worlds
from marl_crowd.policies.safety_pass import SafetyPass


def velocity_level_context(context: ControllerContext) -> ControllerContext:
    """``context`` with its robot (and observation layout) as the robot's velocity-level model."""
    twin = robot_model(context.robot).velocity_model
    return dataclasses.replace(
        context,
        robot=dataclasses.replace(context.robot, model=twin),
        layout=dataclasses.replace(context.layout, robot_model=twin),
    )


class VelocityTracking(Controller):
    """``inner`` (built for :func:`velocity_level_context`) driving the robot of ``context``: each
    of ``inner``'s controls (N, 2) becomes the model's control that realises it over one step.
    ``safety_pass`` is ``inner``'s: its ``u_safe`` is the velocity-level control the filter chose."""

    def __init__(self, inner: RobotController, context: ControllerContext) -> None:
        self.inner, self.layout, self.dt = inner, context.layout, context.dt
        self.model: RobotModel = robot_model(context.robot)
        self.safety_pass: SafetyPass | None = None

    def __call__(self, observations: Tensor) -> Tensor:
        """observations (N, D) -> the model's controls (N, 2)."""
        parts = split_observation(observations, self.layout)
        velocity_control = self.inner(observations)
        self.safety_pass = self.inner.safety_pass
        return self.model.from_velocity_control(velocity_control, parts.velocity, parts.heading, self.dt)

    def reset(self, mask: Tensor) -> None:
        self.inner.reset(mask)

    def bind(self, worlds: Sequence[Any]) -> None:
        bind_worlds(self.inner, worlds)
