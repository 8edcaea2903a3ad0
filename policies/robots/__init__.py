"""Robot controllers that need no training: the crowd-blind reference and the optimisation baselines."""

from policies.robots.filtered import FilteredGoalSeeking
from policies.safety_pass import SafetyPass
from policies.robots.goal_seeking import GoalSeeking

__all__ = ["FilteredGoalSeeking", "GoalSeeking", "SafetyPass"]
