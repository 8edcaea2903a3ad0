"""Robot controllers: the protocol, the registry, the crowd-blind reference and the optimisation
baselines. Learned policies (``policies.actors``) follow the same protocol."""

from policies.robots.base import Controller, ControllerContext, MotionGMM, RobotController, RobotLimits
from policies.robots.filtered import FilteredGoalSeeking, SafetyFiltered
from policies.robots.goal_seeking import GoalSeeking
from policies.robots.registry import CONTROLLERS, build_controller, describe_controllers, register_controller
from policies.safety_pass import SafetyPass

__all__ = [
    "CONTROLLERS", "Controller", "ControllerContext", "FilteredGoalSeeking", "GoalSeeking", "MotionGMM",
    "RobotController", "RobotLimits", "SafetyFiltered", "SafetyPass", "build_controller", "describe_controllers",
    "register_controller",
]
