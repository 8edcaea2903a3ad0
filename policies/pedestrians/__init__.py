"""Pedestrian models behind one interface (:class:`PedestrianPolicy`)."""

from policies.pedestrians.base import CrowdState, PedestrianPolicy
from policies.pedestrians.learned import LearnedPedestrian, PedestrianNet, PedestrianObservationSpec
from policies.pedestrians.sfm import SocialForce, SocialForceConfig

__all__ = [
    "CrowdState", "LearnedPedestrian", "PedestrianNet", "PedestrianObservationSpec", "PedestrianPolicy", "SocialForce",
    "SocialForceConfig",
]
