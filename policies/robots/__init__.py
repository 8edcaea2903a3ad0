"""Robot controllers: the protocol, the registry, the crowd-blind reference and the optimisation
baselines. Learned policies (``marl_crowd.policies.actors``) follow the same protocol."""

from marl_crowd.policies.robots.base import Controller, ControllerContext, MotionGMM, RobotController, RobotLimits
from marl_crowd.policies.robots.filtered import FilteredGoalSeeking, SafetyFiltered
from marl_crowd.policies.robots.goal_seeking import GoalSeeking
from marl_crowd.policies.robots.registry import CONTROLLERS, build_controller, describe_controllers, register_controller
from marl_crowd.policies.safety_pass import SafetyPass

__all__ = [
    "CONTROLLERS",
    "Controller",
    "ControllerContext",
    "FilteredGoalSeeking",
    "GoalSeeking",
    "MotionGMM",
    "RobotController",
    "RobotLimits",
    "SafetyFiltered",
    "SafetyPass",
    "build_controller",
    "describe_controllers",
    "register_controller",
]
