"""Compiled ORCA (van den Berg et al. 2011) for many worlds at once: half-planes and linear programs.

The semantics are RVO2's (agent-agent part; this project has no static obstacles): the same
neighbour selection, the same half-plane ("ORCA line") per neighbour, the same incremental
linear program 2 over the speed disc and the same fallback linear program 3. Every line is a
row ``[direction_x, direction_y, point_x, point_y]`` of a float32 array; the permitted half-plane
lies to the left of ``direction`` through ``point``.

Arithmetic is float32 in the order RVO2 evaluates it (a division by a vector's length is a
multiplication by its reciprocal, as in RVO2's ``Vector2``). ORCA's LP3 meets near-parallel lines
whose intersection lies hundreds of metres away, where float32 and float64 answers differ by
centimetres per second; matching RVO2's rounding is what makes the two agree to ~1e-6 m/s and
whole runs coincide. All constants are float32 so that numba keeps every operation in float32.
The one known difference: neighbours at exactly the same float32 distance are taken in index
order here and in k-d tree order by RVO2, which changes the LP's rounding (~1e-10 m/s).

One world per ``prange`` iteration: the LP of an agent is sequential, so parallelism comes from
the batch, and each world gets its own scratch buffers. :func:`orca_kernel_serial` runs the same
worlds in the calling thread, for small batches.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from marl_crowd.safety.qp._parallel import numba_threads

#: RVO2's tolerance for (almost) parallel lines.
EPSILON = np.float32(1e-5)
_ZERO, _HALF, _ONE, _TINY = np.float32(0.0), np.float32(0.5), np.float32(1.0), np.float32(1e-9)


@numba.njit(cache=True)
def _det(ax, ay, bx, by):
    return ax * by - ay * bx


@numba.njit(cache=True)
def _preferred(px, py, gx, gy, speed):
    """Toward the goal at ``speed``, zero at the goal (the rule of ``CrowdState.preferred_velocities``)."""
    ex, ey = gx - px, gy - py
    dist = math.sqrt(ex * ex + ey * ey)
    if dist > _TINY:
        return ex / dist * speed, ey / dist * speed
    return _ZERO, _ZERO


@numba.njit(cache=True)
def preferred_velocities(positions, goals, speeds, num_robots, out):
    """Preferred velocities ``out`` (B, P, 2) m/s as the kernel computes them, for the RVO2
    reference: both backends then start from the same float32 values."""
    B, P = speeds.shape
    for w in range(B):
        for p in range(P):
            i = num_robots + p
            out[w, p, 0], out[w, p, 1] = _preferred(
                positions[w, i, 0], positions[w, i, 1], goals[w, p, 0], goals[w, p, 1], speeds[w, p]
            )


@numba.njit(cache=True)
def linear_program1(lines, line_no, radius, opt_x, opt_y, direction_opt):
    """Optimum on line ``line_no`` within the disc ``radius`` and lines ``0..line_no-1``.

    Returns ``(feasible, x, y)``; with ``direction_opt`` the point furthest along ``opt``
    (a unit vector), else the point closest to ``opt``.
    """
    dx, dy, px, py = lines[line_no, 0], lines[line_no, 1], lines[line_no, 2], lines[line_no, 3]
    dot = px * dx + py * dy
    discriminant = dot * dot + radius * radius - (px * px + py * py)
    if discriminant < _ZERO:
        return False, _ZERO, _ZERO  # the speed disc misses the line
    root = math.sqrt(discriminant)
    t_left, t_right = -dot - root, -dot + root
    for i in range(line_no):
        denominator = _det(dx, dy, lines[i, 0], lines[i, 1])
        numerator = _det(lines[i, 0], lines[i, 1], px - lines[i, 2], py - lines[i, 3])
        if abs(denominator) <= EPSILON:
            if numerator < _ZERO:
                return False, _ZERO, _ZERO  # parallel and on the forbidden side of line i
            continue
        t = numerator / denominator
        if denominator >= _ZERO:
            t_right = min(t_right, t)
        else:
            t_left = max(t_left, t)
        if t_left > t_right:
            return False, _ZERO, _ZERO
    if direction_opt:
        t = t_right if opt_x * dx + opt_y * dy > _ZERO else t_left
    else:
        t = min(max(dx * (opt_x - px) + dy * (opt_y - py), t_left), t_right)
    return True, px + t * dx, py + t * dy


@numba.njit(cache=True)
def linear_program2(lines, num_lines, radius, opt_x, opt_y, direction_opt):
    """Optimum within the disc ``radius`` and the half-planes ``lines[:num_lines]``.

    Returns ``(fail, x, y)``: ``fail == num_lines`` on success, else the first line that could
    not be satisfied, with ``(x, y)`` the optimum of the lines before it.
    """
    if direction_opt:
        x, y = opt_x * radius, opt_y * radius
    elif opt_x * opt_x + opt_y * opt_y > radius * radius:
        inv_norm = _ONE / math.sqrt(opt_x * opt_x + opt_y * opt_y)
        x, y = opt_x * inv_norm * radius, opt_y * inv_norm * radius
    else:
        x, y = opt_x, opt_y
    for i in range(num_lines):
        if _det(lines[i, 0], lines[i, 1], lines[i, 2] - x, lines[i, 3] - y) > _ZERO:
            feasible, nx, ny = linear_program1(lines, i, radius, opt_x, opt_y, direction_opt)
            if not feasible:
                return i, x, y
            x, y = nx, ny
    return num_lines, x, y


@numba.njit(cache=True)
def linear_program3(lines, num_lines, begin, radius, x, y, projected):
    """Fallback when LP2 fails at line ``begin``: starting from LP2's partial result ``(x, y)``,
    the velocity in the disc that minimises the largest violation of the half-planes from
    ``begin`` on (``projected``: scratch of at least ``num_lines`` rows). Returns ``(x, y)``.
    """
    distance = _ZERO
    for i in range(begin, num_lines):
        dix, diy, pix, piy = lines[i, 0], lines[i, 1], lines[i, 2], lines[i, 3]
        if _det(dix, diy, pix - x, piy - y) <= distance:
            continue
        # Lines bisecting line i and each earlier line j: on them both are violated equally.
        count = 0
        for j in range(i):
            djx, djy, pjx, pjy = lines[j, 0], lines[j, 1], lines[j, 2], lines[j, 3]
            determinant = _det(dix, diy, djx, djy)
            if abs(determinant) <= EPSILON:
                if dix * djx + diy * djy > _ZERO:
                    continue  # same direction: line j adds nothing
                qx, qy = _HALF * (pix + pjx), _HALF * (piy + pjy)
            else:
                s = _det(djx, djy, pix - pjx, piy - pjy) / determinant
                qx, qy = pix + s * dix, piy + s * diy
            ex, ey = djx - dix, djy - diy
            inv_norm = _ONE / math.sqrt(ex * ex + ey * ey)
            projected[count, 0], projected[count, 1] = ex * inv_norm, ey * inv_norm
            projected[count, 2], projected[count, 3] = qx, qy
            count += 1
        fail, nx, ny = linear_program2(projected, count, radius, -diy, dix, True)
        # Failure can only come from rounding (the current result is feasible): keep it then.
        if fail == count:
            x, y = nx, ny
        distance = _det(dix, diy, pix - x, piy - y)
    return x, y


@numba.njit(cache=True)
def orca_line(rel_px, rel_py, rel_vx, rel_vy, combined_radius, inv_time_horizon, inv_dt, share, vx, vy, line):
    """Write into ``line`` the ORCA half-plane of an agent with velocity (vx, vy) against one
    neighbour at relative position ``rel_p`` (neighbour minus agent) and relative velocity
    ``rel_v`` (agent minus neighbour); ``share`` is the agent's part of the avoidance (1/2 is
    reciprocal). Overlapping agents get the cut-off disc of one time step, ``inv_dt``."""
    dist_sq = rel_px * rel_px + rel_py * rel_py
    r_sq = combined_radius * combined_radius
    if dist_sq > r_sq:
        wx, wy = rel_vx - inv_time_horizon * rel_px, rel_vy - inv_time_horizon * rel_py
        w_sq = wx * wx + wy * wy
        dot = wx * rel_px + wy * rel_py
        if dot < _ZERO and dot * dot > r_sq * w_sq:
            # closest boundary point is on the cut-off disc
            w_len = math.sqrt(w_sq)
            inv_w = _ONE / w_len
            ux, uy = wx * inv_w, wy * inv_w
            dx, dy = uy, -ux
            scale = combined_radius * inv_time_horizon - w_len
            bx, by = scale * ux, scale * uy
        else:
            # closest boundary point is on a leg of the cone
            leg = math.sqrt(dist_sq - r_sq)
            inv_d = _ONE / dist_sq
            if _det(rel_px, rel_py, wx, wy) > _ZERO:
                dx = (rel_px * leg - rel_py * combined_radius) * inv_d
                dy = (rel_px * combined_radius + rel_py * leg) * inv_d
            else:
                dx = -(rel_px * leg + rel_py * combined_radius) * inv_d
                dy = -(-rel_px * combined_radius + rel_py * leg) * inv_d
            along = rel_vx * dx + rel_vy * dy
            bx, by = along * dx - rel_vx, along * dy - rel_vy
    else:
        wx, wy = rel_vx - inv_dt * rel_px, rel_vy - inv_dt * rel_py
        w_len = math.sqrt(wx * wx + wy * wy)
        if w_len > _ZERO:
            inv_w = _ONE / w_len
            ux, uy = wx * inv_w, wy * inv_w
        else:  # RVO2 divides by zero here; any unit vector is as good
            ux, uy = _ONE, _ZERO
        dx, dy = uy, -ux
        scale = combined_radius * inv_dt - w_len
        bx, by = scale * ux, scale * uy
    line[0], line[1] = dx, dy
    line[2], line[3] = vx + share * bx, vy + share * by


def orca_kernel(
    positions,
    velocities,
    radii,
    present,
    goals,
    speeds,
    num_robots,
    first,
    neighbor_dist,
    max_neighbors,
    time_horizon,
    robot_share,
    dt,
    out,
):
    """New velocities ``out`` (B, P, 2) m/s of all pedestrians; every array float32 except
    ``present``, every scalar float32 except the counts.

    positions, velocities (B, N, 2); radii (B, N) m, safety space included; present (B, N) bool;
    goals (B, P, 2) m; speeds (B, P) m/s preferred speeds, also the speed limits; partners are
    agents ``first..N-1``; ``robot_share`` is a pedestrian's part of the avoidance of a robot.

    Parallel over worlds with at most torch's thread count (the process's thread budget).
    """
    with numba_threads(radii.shape[0], min_batch=1):
        _orca_kernel_parallel(
            positions,
            velocities,
            radii,
            present,
            goals,
            speeds,
            num_robots,
            first,
            neighbor_dist,
            max_neighbors,
            time_horizon,
            robot_share,
            dt,
            out,
        )


@numba.njit(parallel=True, cache=True)
def _orca_kernel_parallel(
    positions,
    velocities,
    radii,
    present,
    goals,
    speeds,
    num_robots,
    first,
    neighbor_dist,
    max_neighbors,
    time_horizon,
    robot_share,
    dt,
    out,
):
    for w in numba.prange(radii.shape[0]):
        _orca_world(
            w,
            positions,
            velocities,
            radii,
            present,
            goals,
            speeds,
            num_robots,
            first,
            neighbor_dist,
            max_neighbors,
            time_horizon,
            robot_share,
            dt,
            out,
        )


@numba.njit(cache=True)
def orca_kernel_serial(
    positions,
    velocities,
    radii,
    present,
    goals,
    speeds,
    num_robots,
    first,
    neighbor_dist,
    max_neighbors,
    time_horizon,
    robot_share,
    dt,
    out,
):
    """:func:`orca_kernel` in the calling thread: for a few worlds, waking the thread pool costs
    more than the work (milliseconds when other processes hold the cores)."""
    for w in range(radii.shape[0]):
        _orca_world(
            w,
            positions,
            velocities,
            radii,
            present,
            goals,
            speeds,
            num_robots,
            first,
            neighbor_dist,
            max_neighbors,
            time_horizon,
            robot_share,
            dt,
            out,
        )


@numba.njit(cache=True)
def _orca_world(
    w,
    positions,
    velocities,
    radii,
    present,
    goals,
    speeds,
    num_robots,
    first,
    neighbor_dist,
    max_neighbors,
    time_horizon,
    robot_share,
    dt,
    out,
):
    N, P = radii.shape[1], speeds.shape[1]
    range_sq_max = neighbor_dist * neighbor_dist
    inv_th, inv_dt = _ONE / time_horizon, _ONE / dt
    lines = np.empty((N, 4), dtype=np.float32)
    projected = np.empty((N, 4), dtype=np.float32)
    near_sq = np.empty(N, dtype=np.float32)
    near = np.empty(N, dtype=np.int64)
    for p in range(P):
        i = num_robots + p
        px, py = positions[w, i, 0], positions[w, i, 1]
        vx, vy = velocities[w, i, 0], velocities[w, i, 1]
        # the max_neighbors nearest partners strictly within neighbor_dist, nearest first
        count, range_sq = 0, range_sq_max
        for j in range(first, N):
            if j == i or not present[w, j]:
                continue
            ex, ey = px - positions[w, j, 0], py - positions[w, j, 1]
            d_sq = ex * ex + ey * ey
            if d_sq >= range_sq:
                continue
            if count < max_neighbors:
                count += 1
            k = count - 1
            while k > 0 and d_sq < near_sq[k - 1]:
                near_sq[k], near[k] = near_sq[k - 1], near[k - 1]
                k -= 1
            near_sq[k], near[k] = d_sq, j
            if count == max_neighbors:
                range_sq = near_sq[count - 1]
        for k in range(count):
            j = near[k]
            orca_line(
                positions[w, j, 0] - px,
                positions[w, j, 1] - py,
                vx - velocities[w, j, 0],
                vy - velocities[w, j, 1],
                radii[w, i] + radii[w, j],
                inv_th,
                inv_dt,
                robot_share if j < num_robots else _HALF,
                vx,
                vy,
                lines[k],
            )
        speed = speeds[w, p]
        opt_x, opt_y = _preferred(px, py, goals[w, p, 0], goals[w, p, 1], speed)
        fail, x, y = linear_program2(lines, count, speed, opt_x, opt_y, False)
        if fail < count:
            x, y = linear_program3(lines, count, fail, speed, x, y, projected)
        out[w, p, 0], out[w, p, 1] = x, y
