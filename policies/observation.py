"""Observations built from the crowd's state: neighbour queries and the pedestrian observation.

They live in ``policies/`` because a learned pedestrian rebuilds its own observation from the
:class:`~policies.pedestrians.CrowdState` it is driven with; the world (``marl_crowd``) uses the
same functions, so the two can never drift apart.

Pedestrian observation, ``8 + 6 K_p`` floats, in the pedestrian's own translated frame::

    [x, y, v_x, v_y, x_g - x, y_g - y, v_pref, r]  +  K_p x [dx, dy, v_x, v_y, r, mask]
"""

from __future__ import annotations

import torch
from torch import Tensor

PEDESTRIAN_STATE_DIM = 8
NEIGHBOUR_DIM = 6


def distances_to_others(positions: Tensor, present: Tensor, agents: slice) -> tuple[Tensor, Tensor]:
    """Centre distances (B, A, N) metres from each agent of ``agents`` to all N agents, and (B, A, N)
    bool: the other agent is present and is not the observer itself."""
    dist = torch.cdist(positions[:, agents], positions)
    others = present.unsqueeze(1).expand_as(dist).clone()
    own = torch.arange(positions.shape[1], device=positions.device)[agents]
    others[:, torch.arange(own.numel(), device=positions.device), own] = False
    return dist, others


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
    dist, seen = distances_to_others(positions, present if visible is None else present & visible, agents)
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


def gather(values: Tensor, index: Tensor) -> Tensor:
    """values (B, N, ...) gathered at index (B, A, k) -> (B, A, k, ...)."""
    B, A, k = index.shape
    flat = index.reshape(B, A * k)
    gathered = values[torch.arange(B, device=values.device)[:, None], flat]
    return gathered.reshape(B, A, k, *values.shape[2:])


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
    rel = gather(positions, index) - own_pos.unsqueeze(2)
    neighbours = torch.cat([rel, gather(velocities, index), gather(radii, index).unsqueeze(-1),
                            torch.ones_like(rel[..., :1])], dim=-1) * mask.unsqueeze(-1).to(positions.dtype)
    B, P = state.shape[:2]
    return torch.cat([state, neighbours.reshape(B, P, -1)], dim=-1)
