"""Observations built from the crowd's state: the robot observation (layout, writer and reader),
the pedestrian observation, the neighbour queries both use, and the robot's view of the static
geometry (nearest segment points, range scan)."""

from marl_crowd.policies.observation.neighbours import NEIGHBOUR_DIM, distances_to_others, gather, nearest_neighbours
from marl_crowd.policies.observation.pedestrian import PEDESTRIAN_STATE_DIM, pedestrian_observations
from marl_crowd.policies.observation.robot import (
    OBSERVATION_FRAMES,
    OBSTACLE_DIM,
    ROBOT_MODELS,
    ROBOT_STATE_DIM,
    SEGMENT_POINT_DIM,
    ObservationLayout,
    RobotObservation,
    robot_observations,
    segment_lookahead_for,
    split_observation,
)

__all__ = [
    "NEIGHBOUR_DIM",
    "OBSERVATION_FRAMES",
    "OBSTACLE_DIM",
    "PEDESTRIAN_STATE_DIM",
    "ROBOT_MODELS",
    "ROBOT_STATE_DIM",
    "SEGMENT_POINT_DIM",
    "ObservationLayout",
    "RobotObservation",
    "distances_to_others",
    "gather",
    "nearest_neighbours",
    "pedestrian_observations",
    "robot_observations",
    "segment_lookahead_for",
    "split_observation",
]
