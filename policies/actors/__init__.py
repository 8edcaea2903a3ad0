"""Learned robot actors (rsl-rl models) and their export format."""

from marl_crowd.policies.actors.export import RobotPolicy, export_policy, load_policy, read_policy_file

__all__ = ["RobotPolicy", "export_policy", "load_policy", "read_policy_file"]
