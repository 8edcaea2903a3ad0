"""Robot models by name; adding one is a file beside these and a line in :data:`ROBOT_MODELS`.

See :mod:`marl_crowd.policies.robot_models.base` for what a model holds.
"""

from __future__ import annotations

from marl_crowd.policies.robot_models.base import RobotLimits, RobotModel, RobotMotion
from marl_crowd.policies.robot_models.single_integrator import SingleIntegrator
from marl_crowd.policies.robot_models.unicycle import Unicycle
from marl_crowd.policies.robot_models.unicycle_dynamic import UnicycleDynamic

#: Registered robot models, name -> class.
ROBOT_MODELS: dict[str, type[RobotModel]] = {
    model.name: model for model in (SingleIntegrator, Unicycle, UnicycleDynamic)
}

#: The models whose control is a velocity (the safety filter's control point is written in it).
VELOCITY_MODELS = tuple(name for name, model in ROBOT_MODELS.items() if model.velocity_model == name)


def robot_model_class(name: str) -> type[RobotModel]:
    """The class of the robot model ``name``; a ValueError naming the registered ones otherwise."""
    if not isinstance(name, str) or name not in ROBOT_MODELS:
        raise ValueError(f"robot model must be one of {tuple(ROBOT_MODELS)}, got {name!r}")
    return ROBOT_MODELS[name]


def robot_model(limits: RobotLimits) -> RobotModel:
    """The model of the robot ``limits`` describe (``limits.model`` names it)."""
    return robot_model_class(limits.model)(limits)


__all__ = [
    "ROBOT_MODELS",
    "VELOCITY_MODELS",
    "RobotLimits",
    "RobotModel",
    "RobotMotion",
    "SingleIntegrator",
    "Unicycle",
    "UnicycleDynamic",
    "robot_model",
    "robot_model_class",
]
