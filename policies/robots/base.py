"""What a robot controller is: the protocol every controller follows, and what it is built from.

A controller maps a batch of robot observations (N, D) to controls (N, 2) of the robot model --
``[v_x, v_y]`` m/s (single integrator) or ``[v, omega]`` m/s, rad/s (unicycle); the registered
controllers drive a model with another control (``unicycle_dynamic``) through its velocity-level
twin (:class:`~marl_crowd.policies.robots.tracking.VelocityTracking`). After each call its ``safety_pass``
describes what its safety layer did (None for a controller without one); ``reset(mask)`` clears
the memory of the robots whose episodes restart. A controller is built from a
:class:`ControllerContext` -- the observation layout, the robot's limits and the pedestrians' GMM
-- which the world supplies as data (``marl_crowd.make_controller``), so ``policies/`` never
imports the world.

A *privileged* controller (the oracle) also reads the worlds themselves: it has a
``bind(worlds)`` method, which whoever steps worlds with it calls through :func:`bind_worlds`
(the evaluation protocol, the viewer, the benchmark) to say which worlds its observation rows
come from. Every other controller is untouched by it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from torch import Tensor

from marl_crowd.policies.observation import ObservationLayout
from marl_crowd.policies.obstacle_motion import ROBOT_GMM_STDS
from marl_crowd.policies.robot_models import RobotLimits
from marl_crowd.policies.safety_pass import SafetyPass
from marl_crowd.safety.gmm import PAPER_GMM_LATERAL_RATIO, PAPER_GMM_STDS, PAPER_GMM_WEIGHTS


@dataclass(frozen=True)
class MotionGMM:
    """The pedestrians' velocity-perturbation GMM a safety layer is given as its oracle: mode
    weights (forward, left, right), isotropic stds m/s and the lateral modes' ``lateral_ratio``."""

    weights: tuple[float, ...] = PAPER_GMM_WEIGHTS
    stds: tuple[float, ...] = PAPER_GMM_STDS
    lateral_ratio: float = PAPER_GMM_LATERAL_RATIO


@dataclass(frozen=True)
class ControllerContext:
    """Everything a controller may read about the world it drives (a world's time step ``dt`` s);
    ``robot_gmm`` is the GMM of the other robots, for the layout's robot slots."""

    layout: ObservationLayout
    robot: RobotLimits = field(default_factory=RobotLimits)
    gmm: MotionGMM = field(default_factory=MotionGMM)
    dt: float = 0.1
    robot_gmm: MotionGMM = field(default_factory=lambda: MotionGMM(stds=ROBOT_GMM_STDS))

    def __post_init__(self) -> None:
        if self.layout.robot_model != self.robot.model:
            raise ValueError(
                f"the observation layout describes a {self.layout.robot_model} robot, the robot limits "
                f"a {self.robot.model}"
            )


@runtime_checkable
class RobotController(Protocol):
    """``controller(observations (N, D)) -> controls (N, 2)``; see the module docstring."""

    safety_pass: SafetyPass | None

    def __call__(self, observations: Tensor) -> Tensor: ...

    def reset(self, mask: Tensor) -> None:
        """Forget the memory of the robots ``mask`` (N,) bool, whose episodes restart."""


class Controller:
    """Convenience base of a memoryless controller without a safety layer: subclasses set
    ``safety_pass`` when they have one and override ``reset`` when they keep memory."""

    safety_pass: SafetyPass | None = None

    def reset(self, mask: Tensor) -> None:
        """Nothing to forget."""


def bind_worlds(controller: RobotController, worlds: Sequence[Any]) -> None:
    """Tell a privileged controller (one with a ``bind`` method) that its observation rows are the
    robots of ``worlds`` (``CrowdWorld`` batches), world batch after world batch, each in ``(B, R)``
    order; nothing for any other controller."""
    bind = getattr(controller, "bind", None)
    if callable(bind):
        bind(list(worlds))
