"""Registry of the scripted pedestrian models a world can be built with (``pedestrians.policy``).

An entry builds its model from one block of model parameters and the ``react_to_robots`` flag,
nothing else. Which pedestrian gets which driver (``"external"``, mixtures, learned checkpoints)
is :mod:`marl_crowd.drivers`.

This module is a leaf of the package: the world config validates policy names against
:data:`PEDESTRIAN_POLICIES`, so nothing here knows the config.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from marl_crowd.policies.pedestrians import ORCA, PedestrianPolicy, RVO2Reference, SocialForce


@dataclass(frozen=True)
class PedestrianModel:
    """A registered pedestrian model.

    Attributes:
        build: ``build(parameters, react_to_robots) -> PedestrianPolicy``.
        parameters: the block of parameters it is built from: ``"sfm"`` (a ``SocialForceConfig``)
            or ``"orca"`` (an ``ORCAConfig``); the name of the pedestrian config's field and the
            prefix of its flat options (``sfm_ki``, ``orca_time_horizon``...).
    """

    build: Callable[[Any, bool], PedestrianPolicy]
    parameters: str


PEDESTRIAN_POLICIES: dict[str, PedestrianModel] = {
    "sfm": PedestrianModel(SocialForce, "sfm"),
    "orca": PedestrianModel(ORCA, "orca"),
    # RVO2 itself through pyrvo, world by world: slow, for tests and benchmarks
    "orca_rvo2": PedestrianModel(RVO2Reference, "orca"),
}
