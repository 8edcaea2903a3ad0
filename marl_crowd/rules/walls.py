"""Rule: the walls. Positions are clamped per axis to +/- ``world.wall_half_extent`` after the move
(velocities stay as executed; no box when it is None), then every agent's disc is pushed out of the
world's static segments (:mod:`marl_crowd.policies.segments`).

A disc overlapping segments is moved, :data:`PUSH_PASSES` times, along the direction from the nearest
point of its most deeply overlapped segment to its centre until it just touches it (across a segment it
stands on, to the segment's left); a disc that still overlaps one by more than :data:`STUCK_DEPTH` (it
was squeezed into a gap narrower than itself) goes back to where it stood before the move. Its velocity
becomes what it moved in the step (the push over ``dt`` added), so that a model reads how fast it really
went. Agents move less than a radius per step,
so a disc kept out of a segment cannot cross it. Before the push, each robot's gap to the nearest
segment (its centre distance minus its radius; <= 0 touches) is left in ``step.static_gap`` for the
collisions rule.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np
import torch
from torch import Tensor

from marl_crowd.policies.segments import nearest_on_segment, nearest_segment_distance, segment_distances
from marl_crowd.rules.numerics import float32s, norm
from marl_crowd.rules.rule import FusedRule, Rule, Step

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld

#: Push rounds per step: one resolves a wall, the later ones a corner where two segments meet.
PUSH_PASSES = 3
#: Below this centre distance (m) to a segment, a disc is pushed along the segment's left normal.
ON_SEGMENT = 1e-6
#: Metres of overlap left after the pushes beyond which a disc goes back to its place before the move.
STUCK_DEPTH = 1e-4


@numba.njit(cache=True)
def clamp_kernel(positions, wall):
    """``positions`` (B, N, 2) m clamped in place to [-wall, wall] (float32), as torch's ``clamp``."""
    flat = positions.reshape(-1)
    for k in range(flat.shape[0]):
        flat[k] = min(max(flat[k], -wall), wall)


@numba.njit(cache=True)
def _deepest(x, y, radius, segments, mask, w):
    """(index, nearest x, nearest y, distance) of world ``w``'s real segment that the disc at (x, y) of
    ``radius`` overlaps most (index -1: none), as :func:`push_out` picks it (the first of equals)."""
    best, best_depth, qx, qy, best_distance = -1, np.float32(0.0), x, y, np.float32(0.0)
    for s in range(segments.shape[1]):
        if not mask[w, s]:
            continue
        nx, ny = nearest_on_segment(
            x, y, segments[w, s, 0, 0], segments[w, s, 0, 1], segments[w, s, 1, 0], segments[w, s, 1, 1]
        )
        distance = norm(x - nx, y - ny)
        depth = radius - distance
        if depth > best_depth:
            best, best_depth, qx, qy, best_distance = s, depth, nx, ny, distance
    return best, qx, qy, best_distance


@numba.njit(cache=True)
def segments_kernel(positions, velocities, radii, segments, mask, previous, num_robots, dt, static_gap):
    """:meth:`Walls.torch`'s segment part in place on ``positions``, ``velocities`` (B, N, 2) (float32):
    ``static_gap`` (B, R) m written before the push, then each disc pushed out as :func:`push_out` does
    (``previous`` (B, N, 2) m, the positions before the move)."""
    B, N = radii.shape
    on_segment, stuck_depth = np.float32(ON_SEGMENT), np.float32(STUCK_DEPTH)
    for w in range(B):
        for i in range(N):
            x, y, radius = positions[w, i, 0], positions[w, i, 1], radii[w, i]
            if i < num_robots:
                nearest = np.float32(np.inf)
                for s in range(segments.shape[1]):
                    if mask[w, s]:
                        ax, ay, bx, by = (
                            segments[w, s, 0, 0],
                            segments[w, s, 0, 1],
                            segments[w, s, 1, 0],
                            segments[w, s, 1, 1],
                        )
                        nx, ny = nearest_on_segment(x, y, ax, ay, bx, by)
                        nearest = min(nearest, norm(x - nx, y - ny))
                static_gap[w, i] = nearest - radius
            for _ in range(PUSH_PASSES):
                s, qx, qy, distance = _deepest(x, y, radius, segments, mask, w)
                if s < 0:
                    break
                if distance > on_segment:
                    ax_, ay_ = (x - qx) / max(distance, on_segment), (y - qy) / max(distance, on_segment)
                else:
                    lx, ly = -(segments[w, s, 1, 1] - segments[w, s, 0, 1]), segments[w, s, 1, 0] - segments[w, s, 0, 0]
                    length = max(norm(lx, ly), np.float32(1e-30))
                    ax_, ay_ = lx / length, ly / length
                x, y = qx + ax_ * radius, qy + ay_ * radius
            else:
                nearest = np.float32(np.inf)
                for s in range(segments.shape[1]):
                    if mask[w, s]:
                        ax, ay, bx, by = (
                            segments[w, s, 0, 0],
                            segments[w, s, 0, 1],
                            segments[w, s, 1, 0],
                            segments[w, s, 1, 1],
                        )
                        nx, ny = nearest_on_segment(x, y, ax, ay, bx, by)
                        nearest = min(nearest, norm(x - nx, y - ny))
                if nearest < radius - stuck_depth:
                    x, y = previous[w, i, 0], previous[w, i, 1]
            velocities[w, i, 0] += (x - positions[w, i, 0]) / dt
            velocities[w, i, 1] += (y - positions[w, i, 1]) / dt
            positions[w, i, 0], positions[w, i, 1] = x, y


def push_out(positions: Tensor, radii: Tensor, segments: Tensor, mask: Tensor, previous: Tensor) -> Tensor:
    """(B, N, 2) m: ``positions`` with every disc of ``radii`` (B, N) m pushed out of the real
    ``segments`` (B, S, 2, 2) m of ``mask`` (B, S), as the module says; ``previous`` (B, N, 2) m, where
    the discs stood before the move."""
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
        segment = (
            segments.unsqueeze(1)
            .expand(B, N, S, 2, 2)
            .gather(2, deepest[..., None, None].expand(B, N, 1, 2, 2))
            .squeeze(2)
        )
        direction = segment[..., 1, :] - segment[..., 0, :]
        left = torch.stack((-direction[..., 1], direction[..., 0]), dim=-1)
        left = left / left.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        away = torch.where(distance > ON_SEGMENT, (positions - point) / distance.clamp_min(ON_SEGMENT), left)
        pushed = point + away * radii.unsqueeze(-1)
        positions = torch.where(overlapping.unsqueeze(-1), pushed, positions)
    else:
        stuck = nearest_segment_distance(positions, segments, mask) < radii - STUCK_DEPTH
        positions = torch.where(stuck.unsqueeze(-1), previous, positions)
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
            moved = push_out(world.positions, world.radii, segments, mask, step.previous_positions)
            world.velocities = world.velocities + (moved - world.positions) / world.config.dt
            world.positions = moved

    def fused(self, world: CrowdWorld) -> FusedRule | None:
        """Clamps to the box; with segments, writes ``step.static_gap`` and pushes the discs out."""
        box, segments = world.wall_half_extent, world.num_segments
        if box is None and not segments:
            return None
        wall, dt = float32s(box or 0.0, world.config.dt)
        B, R = world.num_worlds, world.num_robots

        def run(world: CrowdWorld, step: Step) -> None:
            state = step.state
            if box is not None:
                clamp_kernel(state.positions, wall)
            if segments:
                step.static_gap = np.empty((B, R), dtype=np.float32)
                segments_kernel(
                    state.positions,
                    state.velocities,
                    state.radii,
                    state.static_segments,
                    state.static_segment_mask,
                    step.previous_positions,
                    R,
                    dt,
                    step.static_gap,
                )

        return run


WALLS = Walls()
