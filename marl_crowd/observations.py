"""Observations of robots (the paper's vector) and of pedestrians (for learned pedestrians).

Robot observation (paper §V-A), ``8 + 6 K`` floats::

    [x, y, x_g, y_g, v_x, v_y, theta, R_r]  +  K x [x_o, y_o, v_ox, v_oy, R_o, mask]

over the K nearest present agents (pedestrians and other robots) whose centre is within the
sensing radius, nearest first; empty slots are zero with mask 0. In the ``robot`` frame every
position is taken relative to the robot and every vector is rotated by -theta (so the robot's own
x, y, theta read 0).

Pedestrian observation, ``8 + 6 K_p`` floats, always in the pedestrian's own translated frame::

    [x, y, v_x, v_y, x_g - x, y_g - y, v_pref, r]  +  K_p x [dx, dy, v_x, v_y, r, mask]
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from marl_crowd.geometry import rotate

ROBOT_STATE_DIM = 8
OBSTACLE_DIM = 6
PEDESTRIAN_STATE_DIM = 8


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


def nearest_neighbours(
    positions: Tensor, present: Tensor, agents: slice, k: int, radius: float | None, visible: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """The k nearest present agents to each agent of ``agents``.

    Args:
        positions: (B, N, 2) metres; present: (B, N) bool.
        agents: the observers, a slice of the N agents.
        radius: sensing radius (metres) or None for unlimited.
        visible: optional (B, N) bool, agents the observers may see at all.
    Returns:
        index (B, A, k) into N and mask (B, A, k) bool (False for empty slots).
    """
    B, N, _ = positions.shape
    observers = positions[:, agents]
    dist = torch.cdist(observers, positions)  # (B, A, N)
    seen = present if visible is None else present & visible
    seen = seen.unsqueeze(1).expand_as(dist).clone()
    own = torch.arange(N, device=positions.device)[agents]
    seen[:, torch.arange(own.numel(), device=positions.device), own] = False
    if radius is not None:
        seen &= dist <= radius
    dist = dist.masked_fill(~seen, float("inf"))
    k_eff = min(k, N)
    nearest, index = torch.topk(dist, k_eff, dim=-1, largest=False)
    mask = torch.isfinite(nearest)
    if k_eff < k:  # fewer agents than slots: pad
        pad = k - k_eff
        index = torch.cat([index, index.new_zeros(B, index.shape[1], pad)], dim=-1)
        mask = torch.cat([mask, mask.new_zeros(B, mask.shape[1], pad)], dim=-1)
    return index, mask


def _gather(values: Tensor, index: Tensor) -> Tensor:
    """values (B, N, ...) gathered at index (B, A, k) -> (B, A, k, ...)."""
    B, A, k = index.shape
    flat = index.reshape(B, A * k)
    gathered = values[torch.arange(B, device=values.device)[:, None], flat]
    return gathered.reshape(B, A, k, *values.shape[2:])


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
    obs_pos, obs_vel, obs_radius = _gather(positions, index), _gather(velocities, index), _gather(radii, index)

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


def pedestrian_observations(
    positions: Tensor,
    velocities: Tensor,
    radii: Tensor,
    present: Tensor,
    goals: Tensor,
    preferred_speeds: Tensor,
    num_robots: int,
    num_neighbors: int,
    see_robots: bool,
    sensing_radius: float,
) -> Tensor:
    """(B, P, 8 + 6 K_p) observations of the pedestrians (agents ``R..N-1``); goals, preferred
    speeds are the pedestrians' own (B, P, 2), (B, P)."""
    pedestrians = slice(num_robots, positions.shape[1])
    visible = None
    if not see_robots:
        visible = torch.ones_like(present)
        visible[:, :num_robots] = False
    index, mask = nearest_neighbours(positions, present, pedestrians, num_neighbors, sensing_radius, visible)
    own_pos, own_vel = positions[:, pedestrians], velocities[:, pedestrians]
    state = torch.cat([own_pos, own_vel, goals - own_pos, preferred_speeds.unsqueeze(-1),
                       radii[:, pedestrians].unsqueeze(-1)], dim=-1)
    rel = _gather(positions, index) - own_pos.unsqueeze(2)
    neighbours = torch.cat([rel, _gather(velocities, index), _gather(radii, index).unsqueeze(-1),
                            torch.ones_like(rel[..., :1])], dim=-1) * mask.unsqueeze(-1).to(positions.dtype)
    B, P = state.shape[:2]
    return torch.cat([state, neighbours.reshape(B, P, -1)], dim=-1)
