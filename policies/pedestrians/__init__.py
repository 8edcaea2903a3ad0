"""Pedestrian models behind one interface (:class:`PedestrianPolicy`)."""

from policies.pedestrians.base import CrowdState, PedestrianPolicy
from policies.pedestrians.learned import LearnedPedestrian, PedestrianNet, PedestrianObservationSpec
from policies.pedestrians.orca import ORCA, ORCAConfig
from policies.pedestrians.orca_rvo2 import RVO2Reference
from policies.pedestrians.sfm import SocialForce, SocialForceConfig

__all__ = [
    "ORCA", "CrowdState", "LearnedPedestrian", "ORCAConfig", "PedestrianNet", "PedestrianObservationSpec",
    "PedestrianPolicy", "RVO2Reference", "SocialForce", "SocialForceConfig",
]
