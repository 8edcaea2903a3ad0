"""Observations of robots (the paper's vector) and of pedestrians (for learned pedestrians).

Robot observation (paper §V-A), ``8 + 6 K`` floats::

    [x, y, x_g, y_g, v_x, v_y, theta, R_r]  +  K x [x_o, y_o, v_ox, v_oy, R_o, mask]

over the K nearest present agents (pedestrians and other robots) whose centre is within the
sensing radius, nearest first; empty slots are zero with mask 0. In the ``robot`` frame every
position is taken relative to the robot and every vector is rotated by -theta (so the robot's own
x, y, theta read 0).

Pedestrian observations are built by :mod:`policies.observation` (a learned pedestrian needs them).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from marl_crowd.geometry import rotate
from policies.observation import (  # noqa: F401  (re-exported for the world)
    NEIGHBOUR_DIM,
    PEDESTRIAN_STATE_DIM,
    gather,
    nearest_neighbours,
    pedestrian_observations,
)

ROBOT_STATE_DIM = 8
OBSTACLE_DIM = NEIGHBOUR_DIM


@dataclass(frozen=True)
class ObservationLayout:
    """What an actor must know about the robot observation; travels as data (``to_dict``) so
    ``policies/`` never imports the world."""

    num_obstacles: int
    frame: str
    robot_model: str
    robot_state_dim: int = ROBOT_STATE_DIM
    obstacle_dim: int = OBSTACLE_DIM

    @property
    def size(self) -> int:
        return self.robot_state_dim + self.num_obstacles * self.obstacle_dim

    def to_dict(self) -> dict:
        return asdict(self)


def robot_observations(
    positions: Tensor,
    velocities: Tensor,
    headings: Tensor,
    radii: Tensor,
    goals: Tensor,
    present: Tensor,
    num_robots: int,
    layout: ObservationLayout,
    sensing_radius: float,
) -> Tensor:
    """(B, R, layout.size) float observations of the R robots (agents ``0..R-1``).

    Args: positions, velocities (B, N, 2); headings, radii (B, N); goals (B, N, 2); present (B, N).
    """
    robots = slice(0, num_robots)
    index, mask = nearest_neighbours(positions, present, robots, layout.num_obstacles, sensing_radius)
    own_pos, own_vel, own_goal = positions[:, robots], velocities[:, robots], goals[:, robots]
    theta, own_radius = headings[:, robots], radii[:, robots]
    obs_pos, obs_vel, obs_radius = gather(positions, index), gather(velocities, index), gather(radii, index)

    if layout.frame == "robot":
        cos, sin = torch.cos(-theta), torch.sin(-theta)
        obs_pos = rotate(obs_pos - own_pos.unsqueeze(2), cos.unsqueeze(2), sin.unsqueeze(2))
        obs_vel = rotate(obs_vel, cos.unsqueeze(2), sin.unsqueeze(2))
        own_goal = rotate(own_goal - own_pos, cos, sin)
        own_vel = rotate(own_vel, cos, sin)
        own_pos, theta = torch.zeros_like(own_pos), torch.zeros_like(theta)

    robot_part = torch.cat([own_pos, own_goal, own_vel, theta.unsqueeze(-1), own_radius.unsqueeze(-1)], dim=-1)
    m = mask.unsqueeze(-1).to(positions.dtype)
    obstacle_part = torch.cat([obs_pos, obs_vel, obs_radius.unsqueeze(-1), torch.ones_like(obs_radius).unsqueeze(-1)],
                              dim=-1) * m
    B, R = robot_part.shape[:2]
    return torch.cat([robot_part, obstacle_part.reshape(B, R, -1)], dim=-1)


__all__ = ["ObservationLayout", "PEDESTRIAN_STATE_DIM", "pedestrian_observations", "robot_observations"]
