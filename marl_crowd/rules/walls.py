"""Rule: the walls. Positions are clamped per axis to +/- ``world.wall_half_extent`` after the move
(velocities stay as executed; no box when it is None), then every agent's disc is pushed out of the
world's static segments (:mod:`marl_crowd.policies.segments`).

A disc overlapping segments is moved, :data:`PUSH_PASSES` times, along the direction from the nearest
point of its most deeply overlapped segment to its centre until it just touches it (across a segment it
stands on, to the segment's left), and its velocity becomes what it moved in the step (the push over
``dt`` added), so that a model reads how fast it really went. Agents move less than a radius per step,
so a disc kept out of a segment cannot cross it. Before the push, each robot's gap to the nearest
segment (its centre distance minus its radius; <= 0 touches) is left in ``step.static_gap`` for the
collisions rule.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import torch
from torch import Tensor

from marl_crowd.policies.segments import nearest_segment_distance, segment_distances
from marl_crowd.rules.numerics import float32s
from marl_crowd.rules.rule import FusedRule, Rule, Step

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld

#: Push rounds per step: one resolves a wall, the later ones a corner where two segments meet.
PUSH_PASSES = 3
#: Below this centre distance (m) to a segment, a disc is pushed along the segment's left normal.
ON_SEGMENT = 1e-6


@numba.njit(cache=True)
def clamp_kernel(positions, wall):
    """``positions`` (B, N, 2) m clamped in place to [-wall, wall] (float32), as torch's ``clamp``."""
    flat = positions.reshape(-1)
    for k in range(flat.shape[0]):
        flat[k] = min(max(flat[k], -wall), wall)


def push_out(positions: Tensor, radii: Tensor, segments: Tensor, mask: Tensor) -> Tensor:
    """(B, N, 2) m: ``positions`` with every disc of ``radii`` (B, N) m pushed out of the real
    ``segments`` (B, S, 2, 2) m of ``mask`` (B, S), as the module says."""
    B, N, S = positions.shape[0], positions.shape[1], segments.shape[1]
    for _ in range(PUSH_PASSES):
        distances, nearest = segment_distances(positions, segments, mask)  # (B, N, S), (B, N, S, 2)
        depth = radii.unsqueeze(-1) - distances
        deepest = depth.argmax(dim=-1, keepdim=True)  # (B, N, 1): the first of equals
        overlapping = depth.gather(-1, deepest).squeeze(-1) > 0
        if not bool(overlapping.any()):
            break
        point = nearest.gather(2, deepest.unsqueeze(-1).expand(B, N, 1, 2)).squeeze(2)
        distance = distances.gather(-1, deepest).squeeze(-1).unsqueeze(-1)
        segment = segments.unsqueeze(1).expand(B, N, S, 2, 2).gather(
            2, deepest[..., None, None].expand(B, N, 1, 2, 2)
        ).squeeze(2)
        direction = segment[..., 1, :] - segment[..., 0, :]
        left = torch.stack((-direction[..., 1], direction[..., 0]), dim=-1)
        left = left / torch.sqrt(left[..., 0] * left[..., 0] + left[..., 1] * left[..., 1]).clamp_min(1e-30).unsqueeze(-1)
        away = torch.where(distance > ON_SEGMENT, (positions - point) / distance.clamp_min(ON_SEGMENT), left)
        pushed = point + away * radii.unsqueeze(-1)
        positions = torch.where(overlapping.unsqueeze(-1), pushed, positions)
    return positions


class Walls(Rule):
    """Positions clamped to the walls' box, discs pushed out of the static segments."""

    name = "walls"

    def torch(self, world: CrowdWorld, step: Step) -> None:
        wall = world.wall_half_extent
        if wall is not None:
            world.positions = world.positions.clamp(-wall, wall)
        if world.num_segments:
            segments, mask, R = world.static_segments, world.static_segment_mask, world.num_robots
            step.static_gap = nearest_segment_distance(world.positions[:, :R], segments, mask) - world.radii[:, :R]
            moved = push_out(world.positions, world.radii, segments, mask)
            world.velocities = world.velocities + (moved - world.positions) / world.config.dt
            world.positions = moved

    def fused(self, world: CrowdWorld) -> FusedRule | None:
        # worlds with static segments take the batched step (marl_crowd.fast_step.unsupported)
        if world.wall_half_extent is None:
            return None
        wall = float32s(world.wall_half_extent)[0]

        def run(world: CrowdWorld, step: Step) -> None:
            clamp_kernel(step.state.positions, wall)

        return run


WALLS = Walls()
