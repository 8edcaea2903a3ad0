"""Registry of the pedestrian drivers a world can be built with (``pedestrians.policy``).

A factory takes the :class:`~marl_crowd.config.PedestrianConfig` and returns the model, or None
for ``"external"`` pedestrians, whose velocities come through the env's ``step``. Which pedestrian
gets which driver (mixtures, checkpoints) is :mod:`marl_crowd.drivers`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

from policies.pedestrians import ORCA, PedestrianPolicy, RVO2Reference, SocialForce

if TYPE_CHECKING:
    from marl_crowd.config import PedestrianConfig


def _social_force(config: "PedestrianConfig") -> PedestrianPolicy:
    return SocialForce(config.sfm, react_to_robots=config.react_to_robots)


def _orca(config: "PedestrianConfig") -> PedestrianPolicy:
    return ORCA(config.orca, react_to_robots=config.react_to_robots)


def _orca_rvo2(config: "PedestrianConfig") -> PedestrianPolicy:
    # RVO2 itself through pyrvo, world by world: slow, for tests and benchmarks
    return RVO2Reference(config.orca, react_to_robots=config.react_to_robots)


PEDESTRIAN_POLICIES: dict[str, Callable[["PedestrianConfig"], PedestrianPolicy | None]] = {
    "sfm": _social_force,
    "orca": _orca,
    "orca_rvo2": _orca_rvo2,
    "external": lambda config: None,
}

