"""What the learned predictor reads about one agent: its own state and its M nearest neighbours.

Per predicted agent::

    own        (..., 5)     [x, y, v_x, v_y, r]                  world frame, m, m/s, m
    neighbours (..., M, 6)  [x - x_own, y - y_own, v_x, v_y, r, mask]  nearest first, empty slots 0

The same inputs are built from two sources, through :func:`nearest_candidates`, so that training
and use cannot drift apart:

* the world's state (:func:`inputs_from_state`): every pedestrian, its neighbours the nearest
  other agents within ``sensing_radius`` -- how ``scripts/train_predictor.py`` builds its data;
* a robot observation (:func:`inputs_from_observation`): every observed slot, its neighbours the
  nearest of the *other observed slots* (and the observing robot with ``see_robots``) -- what an
  actor has. A neighbour outside the robot's K slots is unknown there, so with a small K the
  actor's inputs see fewer neighbours than the training data did; the nearest ones, which push
  hardest, are the ones most often observed.
"""

from __future__ import annotations

import torch
from torch import Tensor

from marl_crowd.policies.observation import RobotObservation

OWN_DIM = 5
NEIGHBOUR_DIM = 6


def nearest_candidates(own_pos: Tensor, candidates: Tensor, valid: Tensor, count: int, sensing_radius: float) -> Tensor:
    """(..., count, 6) neighbour inputs: the ``count`` nearest valid candidates within ``sensing_radius``.

    Args: own_pos (..., 2) m; candidates (..., C, 5) ``[x, y, v_x, v_y, r]`` of C candidates (m,
    m/s, m); valid (..., C) bool (False: not a candidate, e.g. the agent itself).
    """
    relative = torch.cat([candidates[..., :2] - own_pos.unsqueeze(-2), candidates[..., 2:]], dim=-1)
    distance = relative[..., :2].norm(dim=-1)
    distance = distance.masked_fill(~(valid & (distance <= sensing_radius)), float("inf"))
    k = min(count, distance.shape[-1])
    nearest, index = torch.topk(distance, k, dim=-1, largest=False)
    mask = torch.isfinite(nearest).unsqueeze(-1)
    slots = torch.cat(
        [torch.gather(relative, -2, index.unsqueeze(-1).expand(*index.shape, OWN_DIM)), mask.to(relative.dtype)], dim=-1
    )
    # where() rather than a product: a masked candidate's values never reach the output, whatever they are
    slots = torch.where(mask, slots, torch.zeros_like(slots))
    if k < count:  # fewer candidates than neighbour slots: pad with empty ones
        slots = torch.cat([slots, slots.new_zeros(*slots.shape[:-2], count - k, NEIGHBOUR_DIM)], dim=-2)
    return slots


def inputs_from_state(
    positions: Tensor,
    velocities: Tensor,
    radii: Tensor,
    present: Tensor,
    num_robots: int,
    count: int,
    sensing_radius: float,
    see_robots: bool,
) -> tuple[Tensor, Tensor]:
    """(own (B, P, 5), neighbours (B, P, count, 6)) of the P pedestrians of a world batch.

    Args: positions, velocities (B, N, 2) m, m/s of the N agents (robots first); radii (B, N) m;
    present (B, N) bool; ``see_robots``: robots are candidate neighbours.
    """
    B, N, _ = positions.shape
    pedestrians = slice(num_robots, N)
    own = torch.cat([positions[:, pedestrians], velocities[:, pedestrians], radii[:, pedestrians, None]], dim=-1)
    P = own.shape[1]
    index = torch.arange(N, device=positions.device)
    valid = present[:, None, :] & (index[None, :] != index[pedestrians, None]).unsqueeze(0)  # (B, P, N)
    if not see_robots:
        valid = valid & (index >= num_robots)
    agents = torch.cat([positions, velocities, radii.unsqueeze(-1)], dim=-1).unsqueeze(1).expand(B, P, N, OWN_DIM)
    return own, nearest_candidates(own[..., :2], agents, valid, count, sensing_radius)


def inputs_from_observation(
    parts: RobotObservation, count: int, sensing_radius: float, see_robots: bool
) -> tuple[Tensor, Tensor]:
    """(own (N, K, 5), neighbours (N, K, count, 6)) of the K observed slots of N robot observations.

    The candidates of slot j are the other present slots, and the observing robot itself with
    ``see_robots``. Empty slots get inputs too (their own part is the observation's zeros); their
    predictions are the caller's to mask.
    """
    own = torch.cat([parts.obstacle_pos, parts.obstacle_vel, parts.obstacle_radius.unsqueeze(-1)], dim=-1)
    N, K, _ = own.shape
    eye = torch.eye(K, dtype=own.dtype, device=own.device) > 0  # a float eye: onnxruntime has no boolean EyeLike
    valid = parts.obstacle_mask.unsqueeze(1) & ~eye  # (N, K, K): candidate i of slot j
    candidates = own.unsqueeze(1).expand(N, K, K, OWN_DIM)
    if see_robots:
        robot = torch.cat([parts.position, parts.velocity, parts.radius.unsqueeze(-1)], dim=-1)
        candidates = torch.cat([candidates, robot.reshape(N, 1, 1, OWN_DIM).expand(N, K, 1, OWN_DIM)], dim=2)
        valid = torch.cat([valid, valid.new_ones(N, K, 1)], dim=2)
    return own, nearest_candidates(own[..., :2], candidates, valid, count, sensing_radius)
