"""Pedestrian models behind one interface (:class:`PedestrianPolicy`)."""

from marl_crowd.policies.pedestrians.base import CrowdState, PedestrianPolicy
from marl_crowd.policies.pedestrians.learned import LearnedPedestrian, PedestrianNet, PedestrianObservationSpec
from marl_crowd.policies.pedestrians.orca import ORCA, ORCAConfig
from marl_crowd.policies.pedestrians.orca_rvo2 import RVO2Reference
from marl_crowd.policies.pedestrians.sfm import SocialForce, SocialForceConfig

__all__ = [
    "ORCA",
    "CrowdState",
    "LearnedPedestrian",
    "ORCAConfig",
    "PedestrianNet",
    "PedestrianObservationSpec",
    "PedestrianPolicy",
    "RVO2Reference",
    "SocialForce",
    "SocialForceConfig",
]
