"""Rule: the robots' observations of the state after the step
(:func:`~marl_crowd.policies.observation.robot_observations`: own state, goal, the K nearest present
agents within the sensing radius, nearest first, in the world or the robot's frame, and the static
geometry's nearest segment points and range scan where the layout has them).

The twin ranks equally near segment points by segment index, the lower first, as torch's stable
sort does (ties are common there: a corner is nearest to both of its segments); it takes the scan's
beam directions from torch (their cos / sin). It ranks equally near agents by index, the lower
first; torch's ``topk`` gives exact ties no set order, so on an exact tie the two may fill the tied
slots with other agents at the same distance (``tests/test_rules.py`` checks what they share;
continuous states do not tie). The twin writes +0 in empty slots where torch may write -0 (equal
values), and takes the robot frame's cos / sin from torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np
import torch

from marl_crowd.policies.observation.robot import segment_origins
from marl_crowd.policies.observation.segments import beam_directions
from marl_crowd.policies.segments import nearest_on_segment
from marl_crowd.rules.numerics import distance, float32s, norm, robot_distances
from marl_crowd.rules.rule import FusedRule, Rule, Step

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld


@numba.njit(cache=True)
def nearest(positions, present, distances, sensing, w, i, lo, hi, k, index, found):
    """The up to k nearest present agents of [lo, hi) other than i within ``sensing`` m, nearest first
    (ties: the lower index), written to ``index`` / ``found`` (their distances); returns how many."""
    count = 0
    for j in range(lo, hi):
        if j == i or not present[w, j]:
            continue
        d = distance(positions, distances, w, i, j)
        if not d <= sensing or (count == k and not d < found[k - 1]):
            continue
        slot = min(count, k - 1)  # insertion into the sorted prefix, dropping the farthest when full
        while slot > 0 and found[slot - 1] > d:
            found[slot], index[slot] = found[slot - 1], index[slot - 1]
            slot -= 1
        found[slot], index[slot] = d, j
        count = min(count + 1, k)
    return count


@numba.njit(cache=True)
def _fill_slots(
    positions,
    velocities,
    radii,
    present,
    distances,
    sensing,
    w,
    i,
    lo,
    hi,
    k,
    first_slot,
    frame,
    c,
    s,
    index,
    found,
    out,
):
    """Obstacle slots first_slot.. of robot i: its k nearest agents of [lo, hi), as robot_observations
    writes them; returns how many (their agents in ``index``)."""
    px, py = positions[w, i, 0], positions[w, i, 1]
    count = nearest(positions, present, distances, sensing, w, i, lo, hi, k, index, found)
    for slot in range(count):
        j = index[slot]
        ox, oy = positions[w, j, 0], positions[w, j, 1]
        ovx, ovy = velocities[w, j, 0], velocities[w, j, 1]
        if frame:
            ox, oy = ox - px, oy - py
            ox, oy = c * ox - s * oy, s * ox + c * oy
            ovx, ovy = c * ovx - s * ovy, s * ovx + c * ovy
        base = 8 + 6 * (first_slot + slot)
        out[base], out[base + 1], out[base + 2], out[base + 3] = ox, oy, ovx, ovy
        out[base + 4], out[base + 5] = radii[w, j], 1.0
    return count


@numba.njit(cache=True)
def _intents(positions, goals, w, count, frame, c, s, index, out, base):
    """The robot slots' intents from ``base``: the unit vector from each of the ``count`` robots in
    ``index`` to its goal, as robot_observations.goal_directions gives it (zero within 1e-6 m)."""
    for slot in range(count):
        j = index[slot]
        dx, dy = goals[w, j, 0] - positions[w, j, 0], goals[w, j, 1] - positions[w, j, 1]
        length = norm(dx, dy)
        if not length > 1e-6:
            continue
        ux, uy = dx / length, dy / length
        if frame:
            ux, uy = c * ux - s * uy, s * ux + c * uy
        out[base + 2 * slot], out[base + 2 * slot + 1] = ux, uy


@numba.njit(cache=True)
def _segment_points(segments, segment_mask, sensing, w, ox, oy, px, py, k, frame, c, s, index, found, out, base):
    """The k nearest per-segment points of world w within ``sensing`` m of the origin (ox, oy),
    nearest first (ties: the lower segment), as ``[x, y, 1]`` slots from ``out[base]`` on, relative to
    the robot's centre (px, py) in the robot frame."""
    count = 0
    for j in range(segments.shape[1]):
        if not segment_mask[w, j]:
            continue
        qx, qy = nearest_on_segment(
            ox, oy, segments[w, j, 0, 0], segments[w, j, 0, 1], segments[w, j, 1, 0], segments[w, j, 1, 1]
        )
        d = norm(ox - qx, oy - qy)
        if not d <= sensing or (count == k and not d < found[k - 1]):
            continue
        slot = min(count, k - 1)
        while slot > 0 and found[slot - 1] > d:
            found[slot], index[slot] = found[slot - 1], index[slot - 1]
            slot -= 1
        found[slot], index[slot] = d, j
        count = min(count + 1, k)
    for slot in range(count):
        j = index[slot]
        qx, qy = nearest_on_segment(
            ox, oy, segments[w, j, 0, 0], segments[w, j, 0, 1], segments[w, j, 1, 0], segments[w, j, 1, 1]
        )
        if frame:
            qx, qy = qx - px, qy - py
            qx, qy = c * qx - s * qy, s * qx + c * qy
        out[base + 3 * slot], out[base + 3 * slot + 1], out[base + 3 * slot + 2] = qx, qy, 1.0


@numba.njit(cache=True)
def _scan(segments, segment_mask, sensing, w, px, py, directions, out, base):
    """Ranges from (px, py) along ``directions`` (beams, 2) to the first segment of world w, capped
    at ``sensing`` m, into ``out[base:base + beams]`` (range_scan's arithmetic)."""
    for beam in range(directions.shape[0]):
        dx, dy = directions[beam, 0], directions[beam, 1]
        best = sensing
        for j in range(segments.shape[1]):
            if not segment_mask[w, j]:
                continue
            ax, ay = segments[w, j, 0, 0], segments[w, j, 0, 1]
            ex, ey = segments[w, j, 1, 0] - ax, segments[w, j, 1, 1] - ay
            wx, wy = ax - px, ay - py
            denominator = dx * ey - dy * ex
            if denominator == 0:
                continue
            along = (wx * ey - wy * ex) / denominator
            across = (wx * dy - wy * dx) / denominator
            if along >= 0 and across >= 0 and across <= 1 and along < best:
                best = along
        out[base + beam] = best


@numba.njit(cache=True)
def observations_kernel(
    positions,
    velocities,
    headings,
    goals,
    radii,
    present,
    distances,
    cos,
    sin,
    sensing,
    frame,
    K,
    K_robots,
    segments,
    segment_mask,
    K_s,
    segment_origins,
    directions,
    intent,
    out,
):
    """Robot observations into ``out`` (B, R, 8 + 6 K + 3 K_s + N_b (+ 2 K_robots)) zeros: K obstacle
    slots, the last ``K_robots`` of them kept for robots (0: one ranking of everyone), and their
    ``intent`` (goal directions) after the scan when it is set, K_s nearest points on the
    ``segments`` (B, S, 2, 2) marked by ``segment_mask`` (B, S) nearest to ``segment_origins``
    (B, >= R, 2) (the robots' centres or their look-ahead points), and the scan along ``directions``
    (B, R, N_b, 2); ``cos``, ``sin`` (B, R) of minus the robots' headings (robot frame only)."""
    B, R = out.shape[0], out.shape[1]
    N = headings.shape[1]
    index, found = np.zeros(K, dtype=np.int64), np.zeros(K, dtype=np.float32)
    segment_index, segment_found = np.zeros(max(K_s, 1), dtype=np.int64), np.zeros(max(K_s, 1), dtype=np.float32)
    points_base, scan_base = 8 + 6 * K, 8 + 6 * K + 3 * K_s
    intent_base = scan_base + directions.shape[2]
    for w in range(B):
        for i in range(R):
            o = out[w, i]
            px, py = positions[w, i, 0], positions[w, i, 1]
            gx, gy, vx, vy = goals[w, i, 0], goals[w, i, 1], velocities[w, i, 0], velocities[w, i, 1]
            c, s = cos[w, i], sin[w, i]
            if frame:
                gx, gy = gx - px, gy - py
                gx, gy = c * gx - s * gy, s * gx + c * gy
                vx, vy = c * vx - s * vy, s * vx + c * vy
                o[6] = 0.0
            else:
                o[0], o[1], o[6] = px, py, headings[w, i]
            o[2], o[3], o[4], o[5], o[7] = gx, gy, vx, vy, radii[w, i]
            args = (positions, velocities, radii, present, distances, sensing, w, i)
            if K_robots == 0:
                _fill_slots(*args, 0, N, K, 0, frame, c, s, index, found, o)
            else:  # pedestrians first, then the slots kept for robots
                _fill_slots(*args, R, N, K - K_robots, 0, frame, c, s, index, found, o)
                count = _fill_slots(*args, 0, R, K_robots, K - K_robots, frame, c, s, index, found, o)
                if intent:
                    _intents(positions, goals, w, count, frame, c, s, index, o, intent_base)
            if K_s:
                found_at = (segment_index, segment_found, o, points_base)
                ox, oy = segment_origins[w, i, 0], segment_origins[w, i, 1]
                _segment_points(segments, segment_mask, sensing, w, ox, oy, px, py, K_s, frame, c, s, *found_at)
            _scan(segments, segment_mask, sensing, w, px, py, directions[w, i], o, scan_base)


class Observations(Rule):
    """The robots' observations of the state after the step."""

    name = "observations"

    def torch(self, world: CrowdWorld, step: Step) -> None:
        step.observations = world.observations()

    def fused(self, world: CrowdWorld) -> FusedRule:
        """Writes ``step.observations``."""
        obs, B, R = world.config.observation, world.num_worlds, world.num_robots
        sensing, frame = float32s(obs.sensing_radius)[0], obs.frame == "robot"
        K, K_robots, size = obs.num_obstacles, obs.num_robot_obstacles, world.layout.size
        K_s, beams, intent = obs.num_segment_points, obs.scan_beams, obs.robot_intent
        lookahead = world.layout.segment_lookahead
        unit = np.zeros((B, R), dtype=np.float32)  # read-only placeholder of cos / sin
        no_beams = np.zeros((B, R, 0, 2), dtype=np.float32)

        def run(world: CrowdWorld, step: Step) -> None:
            state, cos, sin, directions = step.state, unit, unit, no_beams
            if frame:
                theta = world.headings[:, :R]
                cos, sin = torch.cos(-theta).numpy(), torch.sin(-theta).numpy()
            if beams:
                directions = beam_directions(world.headings[:, :R], beams, relative=frame).numpy()
            step.observations = np.zeros((B, R, size), dtype=np.float32)
            origins = state.positions  # the centres, or (B, R, 2) look-ahead points computed as torch does
            if K_s and lookahead:
                origins = segment_origins(world.positions[:, :R], world.headings[:, :R], lookahead).numpy()
            observations_kernel(
                state.positions,
                state.velocities,
                state.headings,
                state.goals,
                state.radii,
                state.present,
                robot_distances(world.positions, R),
                cos,
                sin,
                sensing,
                frame,
                K,
                K_robots,
                state.static_segments,
                state.static_segment_mask,
                K_s,
                origins,
                directions,
                intent,
                step.observations,
            )

        return run


OBSERVATIONS = Observations()
