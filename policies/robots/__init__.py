"""Robot controllers that need no training (the optimisation baselines grow here)."""

from policies.robots.goal_seeking import GoalSeeking

__all__ = ["GoalSeeking"]
