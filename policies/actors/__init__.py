"""Learned robot actors (rsl-rl models) and their export format."""

from policies.actors.export import RobotPolicy, export_policy, load_policy
from policies.actors.observation_parts import RobotObservation, split_observation

__all__ = ["RobotObservation", "RobotPolicy", "export_policy", "load_policy", "split_observation"]
