"""Pedestrian models behind one interface (:class:`PedestrianPolicy`)."""

from policies.pedestrians.base import CrowdState, PedestrianPolicy
from policies.pedestrians.sfm import SocialForce, SocialForceConfig

__all__ = ["CrowdState", "PedestrianPolicy", "SocialForce", "SocialForceConfig"]
