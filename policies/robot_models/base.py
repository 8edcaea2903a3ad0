"""What a robot model is: its limits, its motion over one step, its control point and its action space.

A model is one class (one file beside this one, an entry in ``__init__``'s registry). The world
asks it to integrate the robots; the PettingZoo view asks it for the action space; the
controllers and the safety filter work through its control point, in the control of its
*velocity-level* model (:attr:`RobotModel.velocity_model`): ``[v_x, v_y]`` for a holonomic robot,
``[v, omega]`` for one that steers -- the two the barrier rows of :mod:`marl_crowd.safety.barrier`
are written for. A model whose own control is not that one (an acceleration) maps a
velocity-level control to its own with :meth:`RobotModel.from_velocity_control`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

from torch import Tensor

from marl_crowd.safety.barrier import RobotModel as VelocityModel
from marl_crowd.safety.barrier import control_point


@dataclass(frozen=True)
class RobotLimits:
    """The controlled robot: ``model`` (a name of :data:`marl_crowd.policies.robot_models.ROBOT_MODELS`),
    ``radius`` m, ``v_max`` m/s, ``omega_max`` rad/s, the look-ahead distance ``lookahead`` m of a
    robot that steers, and ``acceleration_max`` m/s^2 of one whose control is an acceleration."""

    model: str = "single_integrator"
    radius: float = 0.3
    v_max: float = 1.5
    omega_max: float = math.pi / 2
    lookahead: float = 0.2
    acceleration_max: float = 3.0


class RobotMotion(NamedTuple):
    """One step of a batch of robots, shapes (...) as the inputs'.

    ``position`` (..., 2) m and ``heading`` (...) rad after the step; ``state`` (..., S) the
    model's extra state after it; ``velocity`` (..., 2) m/s the world-frame velocity the world
    reports (and observes) for the robot; ``control`` (..., 2) the executed (saturated) control in
    the model's own coordinates; ``drive`` (..., 2) ``[v m/s, omega rad/s]``, the speed along the
    heading and the turn rate the robot moved with (what a steering robot's rewards penalise; the
    executed velocity for a holonomic one).
    """

    position: Tensor
    heading: Tensor
    state: Tensor
    velocity: Tensor
    control: Tensor
    drive: Tensor


class RobotModel:
    """A robot model over :class:`RobotLimits` (see the module docstring). Subclasses set the class
    attributes and implement :meth:`step` and :meth:`action_bounds`."""

    #: The name ``RobotConfig.model`` and the command line use.
    name: ClassVar[str]
    #: Whether the robot steers a heading (nonholonomic): the rewards' turn and backward penalties,
    #: the paper scenario's unicycle placement and the unicycle's goal radius follow it.
    steers: ClassVar[bool]
    #: The velocity-level model whose control the controllers and the safety filter compute.
    velocity_model: ClassVar[VelocityModel]
    #: Names of the extra per-robot state (``CrowdWorld.robot_state``, zero at each episode's start).
    state_names: ClassVar[tuple[str, ...]] = ()
    #: Whether the fused numba step (:mod:`marl_crowd.fast_step`) has this model's twin.
    fused: ClassVar[bool] = False
    #: The defaults of ``RobotConfig.goal_tolerance`` and ``min_start_goal_distance``, metres.
    goal_radius: ClassVar[float]
    start_goal_distance: ClassVar[float]

    def __init__(self, limits: RobotLimits) -> None:
        if limits.model != self.name:
            raise ValueError(f"{type(self).__name__} models a {self.name} robot, the limits describe a {limits.model}")
        self.limits = limits

    @property
    def state_size(self) -> int:
        """S, the number of extra state values per robot."""
        return len(self.state_names)

    def step(self, position: Tensor, heading: Tensor, state: Tensor, control: Tensor, dt: float) -> RobotMotion:
        """Move robots at ``position`` (..., 2) m with ``heading`` (...) rad and extra ``state``
        (..., S) by ``control`` (..., 2) for ``dt`` s; controls beyond the limits saturate."""
        raise NotImplementedError

    def action_bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """``(low, high)`` of the two control components, what the action spaces declare."""
        raise NotImplementedError

    def control_point(self, robot_state: Tensor) -> tuple[Tensor, Tensor]:
        """The point the safety filter keeps clear and its input matrix in the velocity-level control,
        ``p (B, 2)`` m and ``g (B, 2, 2)``, from ``robot_state`` (B, 3) ``[x, y, theta]``."""
        return control_point(robot_state, self.velocity_model, self.limits.lookahead)

    def from_point_velocity(self, point_velocity: Tensor, heading: Tensor) -> Tensor:
        """The velocity-level control (N, 2) that moves the control point at ``point_velocity``
        (N, 2) m/s (as near as the limits allow) for robots with ``heading`` (N,) rad."""
        raise NotImplementedError

    def from_velocity_control(self, control: Tensor, velocity: Tensor, heading: Tensor, dt: float) -> Tensor:
        """The model's control (N, 2) that realises the velocity-level ``control`` (N, 2) of a robot
        observed moving at ``velocity`` (N, 2) m/s with ``heading`` (N,) rad (in one frame, world or
        robot), over one step of ``dt`` s. The velocity-level models' control is that one."""
        return control
