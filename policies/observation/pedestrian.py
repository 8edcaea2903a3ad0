"""The pedestrian observation, for learned pedestrians.

A learned pedestrian rebuilds its own observation from the :class:`~marl_crowd.policies.pedestrians.CrowdState`
it is driven with, and the world uses the same function, so the two can never drift apart.

Pedestrian observation, ``8 + 6 K_p`` floats, in the pedestrian's own translated frame::

    [x, y, v_x, v_y, x_g - x, y_g - y, v_pref, r]  +  K_p x [dx, dy, v_x, v_y, r, mask]
"""

from __future__ import annotations

import torch
from torch import Tensor

from marl_crowd.policies.observation.neighbours import gather, nearest_neighbours

PEDESTRIAN_STATE_DIM = 8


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
    state = torch.cat(
        [own_pos, own_vel, goals - own_pos, preferred_speeds.unsqueeze(-1), radii[:, pedestrians].unsqueeze(-1)], dim=-1
    )
    rel = gather(positions, index) - own_pos.unsqueeze(2)
    neighbours = torch.cat(
        [rel, gather(velocities, index), gather(radii, index).unsqueeze(-1), torch.ones_like(rel[..., :1])], dim=-1
    ) * mask.unsqueeze(-1).to(positions.dtype)
    B, P = state.shape[:2]
    return torch.cat([state, neighbours.reshape(B, P, -1)], dim=-1)
