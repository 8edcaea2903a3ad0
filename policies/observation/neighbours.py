"""Neighbour queries over the agents of a world batch: the k nearest present agents, and gathering
their values. Shared by the robot and pedestrian observations."""

from __future__ import annotations

import torch
from torch import Tensor

#: Floats per observed neighbour: ``[x, y, v_x, v_y, r, mask]``.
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
