"""Compiled ORCA (van den Berg et al. 2011) for many worlds at once: half-planes and linear programs.

The semantics are RVO2's: the same neighbour selection, the same half-plane ("ORCA line") per
neighbour, static obstacles' lines first (RVO2's obstacle algorithm on the world's segments, with
their own horizon), the same incremental linear program 2 over the speed disc and the same fallback
linear program 3, which keeps the obstacle lines hard. Every line is a
row ``[direction_x, direction_y, point_x, point_y]`` of a float32 array; the permitted half-plane
lies to the left of ``direction`` through ``point``.

Arithmetic is float32 in the order RVO2 evaluates it (a division by a vector's length is a
multiplication by its reciprocal, as in RVO2's ``Vector2``). ORCA's LP3 meets near-parallel lines
whose intersection lies hundreds of metres away, where float32 and float64 answers differ by
centimetres per second; matching RVO2's rounding is what makes the two agree to ~1e-6 m/s and
whole runs coincide. All constants are float32 so that numba keeps every operation in float32.
The one known difference: neighbours at exactly the same float32 distance are taken in index
order here and in k-d tree order by RVO2, which changes the LP's rounding (~1e-10 m/s). For
obstacle edges, whose ties decide more than rounding (which of a vertex's two edges is already
covered), the kernel builds and walks RVO2's obstacle k-d tree itself, edge cuts included.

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
_INF = np.float32(np.inf)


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
def linear_program3(lines, num_lines, num_obst_lines, begin, radius, x, y, projected):
    """Fallback when LP2 fails at line ``begin``: starting from LP2's partial result ``(x, y)``,
    the velocity in the disc that minimises the largest violation of the half-planes from
    ``begin`` on (``projected``: scratch of at least ``num_lines`` rows). The first
    ``num_obst_lines`` lines (static obstacles) stay hard: only the others may be violated.
    Returns ``(x, y)``.
    """
    distance = _ZERO
    for i in range(begin, num_lines):
        dix, diy, pix, piy = lines[i, 0], lines[i, 1], lines[i, 2], lines[i, 3]
        if _det(dix, diy, pix - x, piy - y) <= distance:
            continue
        # The obstacle lines as they are, then the lines bisecting line i and each earlier agent
        # line j: on them both are violated equally.
        for j in range(num_obst_lines):
            projected[j, 0], projected[j, 1], projected[j, 2], projected[j, 3] = (
                lines[j, 0],
                lines[j, 1],
                lines[j, 2],
                lines[j, 3],
            )
        count = num_obst_lines
        for j in range(num_obst_lines, i):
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


@numba.njit(cache=True)
def obstacle_vertices(segments, mask, points, directions, next_vertex, previous, convex):
    """RVO2's obstacle vertices of one world's segments, as ``addObstacle`` makes them; returns their
    count V.

    ``segments`` (S, 2, 2) float32 metres and ``mask`` (S,) bool are one world's geometry
    (:mod:`marl_crowd.policies.segments`). A segment whose chain of successors (the segment that
    starts exactly where it ends, the first such in index order) comes back to it belongs to a
    closed polygon, counter-clockwise: one obstacle, a vertex at each segment's start. Any other
    segment (a lone wall, or a piece of an open chain) is RVO2's two-vertex obstacle: both ends,
    each the other's next and previous. Obstacles are numbered in the order of their first segment,
    each one's vertices consecutively along the chain (the order RVO2 is given them in). A vertex is
    convex where ``leftOf(previous, vertex, next) >= 0`` (always for two vertices). Zero-length
    segments have no direction and are skipped.

    Writes rows ``0..V-1`` of ``points`` (2S, 2) metres, ``directions`` (2S, 2) (unit vector to the
    next vertex), ``next_vertex`` and ``previous`` (2S,) int64 vertex indices, ``convex`` (2S,) bool.
    """
    S = segments.shape[0]
    real = np.zeros(S, dtype=np.bool_)
    for s in range(S):
        real[s] = mask[s] and (segments[s, 0, 0] != segments[s, 1, 0] or segments[s, 0, 1] != segments[s, 1, 1])
    successor = np.full(S, -1, dtype=np.int64)
    for s in range(S):
        for t in range(S):
            if (
                real[s]
                and real[t]
                and t != s
                and segments[t, 0, 0] == segments[s, 1, 0]
                and segments[t, 0, 1] == segments[s, 1, 1]
            ):
                successor[s] = t
                break
    numbered = np.zeros(S, dtype=np.bool_)
    count = 0
    for s in range(S):
        if not real[s] or numbered[s]:
            continue
        t, steps = successor[s], 0
        while t != -1 and t != s and steps < S:
            t, steps = successor[t], steps + 1
        first = count
        if t == s:  # a closed chain: number it from s on
            while True:
                numbered[t] = True
                points[count, 0], points[count, 1] = segments[t, 0, 0], segments[t, 0, 1]
                count += 1
                t = successor[t]
                if t == s:
                    break
        else:
            points[count, 0], points[count, 1] = segments[s, 0, 0], segments[s, 0, 1]
            points[count + 1, 0], points[count + 1, 1] = segments[s, 1, 0], segments[s, 1, 1]
            count += 2
        for v in range(first, count):
            next_vertex[v] = v + 1 if v + 1 < count else first
            previous[v] = v - 1 if v > first else count - 1
    for v in range(count):
        n, p = next_vertex[v], previous[v]
        ex, ey = points[n, 0] - points[v, 0], points[n, 1] - points[v, 1]
        inv_length = _ONE / math.sqrt(ex * ex + ey * ey)
        directions[v, 0], directions[v, 1] = ex * inv_length, ey * inv_length
        convex[v] = (
            _left_of(points[p, 0], points[p, 1], points[v, 0], points[v, 1], points[n, 0], points[n, 1]) >= _ZERO
        )
    return count


@numba.njit(cache=True)
def _left_of(ax, ay, bx, by, cx, cy):
    """RVO2's ``leftOf(a, b, c)``: positive when c lies left of the line a -> b."""
    return _det(ax - cx, ay - cy, bx - ax, by - ay)


@numba.njit(cache=True)
def _pair_less(a_max, a_min, b_max, b_min):
    return a_max < b_max or (a_max == b_max and a_min < b_min)


@numba.njit(cache=True)
def _side(points, next_vertex, a, c):
    """Where edge c lies from the line of edge a, as RVO2's tree files it: 0 left, 1 right, 2 across."""
    b, n = next_vertex[a], next_vertex[c]
    side1 = _left_of(points[a, 0], points[a, 1], points[b, 0], points[b, 1], points[c, 0], points[c, 1])
    side2 = _left_of(points[a, 0], points[a, 1], points[b, 0], points[b, 1], points[n, 0], points[n, 1])
    if side1 >= -EPSILON and side2 >= -EPSILON:
        return 0
    if side1 <= EPSILON and side2 <= EPSILON:
        return 1
    return 2


@numba.njit(cache=True)
def _grown(array, rows):
    """``array`` with room for ``rows`` rows along its first axis, its rows copied."""
    out = np.empty((rows,) + array.shape[1:], dtype=array.dtype)
    out[: array.shape[0]] = array
    return out


@numba.njit(cache=True)
def obstacle_tree(points, directions, next_vertex, previous, convex, num_vertices):
    """RVO2's obstacle k-d tree (``processObstacles``) over the edges (vertex v to its next) of
    :func:`obstacle_vertices`. Its order decides which of two edges at the same distance an agent
    meets first (a vertex's two edges always are), hence whether the second is already covered; and
    like RVO2 it cuts an edge that crosses a node's line in two, at a new convex vertex.

    Each node holds the edge whose line splits the others most evenly (RVO2's choice, first best in
    order); the edges left of its line (and pieces) go left, the others right. Returns the vertex
    arrays (new rows appended for the cuts, reallocated when full), the vertex count and the tree:
    ``node_vertex`` (the edge of node k), ``left_child``, ``right_child`` (-1: none), node 0 the root.
    """
    capacity = points.shape[0]
    node_vertex = np.empty(capacity, dtype=np.int64)
    left_child, right_child = np.empty(capacity, dtype=np.int64), np.empty(capacity, dtype=np.int64)
    pool = np.empty(max(4 * num_vertices, 16), dtype=np.int64)  # every node's edge list, appended
    pool[:num_vertices] = np.arange(num_vertices)
    pool_end = num_vertices
    stack = np.empty((capacity + 1, 4), dtype=np.int64)  # pending nodes: edge list begin, end; parent, side
    stack[0, 0], stack[0, 1], stack[0, 2], stack[0, 3] = 0, num_vertices, -1, 0
    top, nodes = (1 if num_vertices else 0), 0
    while top > 0:
        top -= 1
        begin, end, parent, parent_side = stack[top, 0], stack[top, 1], stack[top, 2], stack[top, 3]
        size = end - begin
        best, min_left, min_right = 0, size, size
        for i in range(size):
            n_left = n_right = 0
            for j in range(size):
                if j == i:
                    continue
                side = _side(points, next_vertex, pool[begin + i], pool[begin + j])
                n_left += side != 1
                n_right += side != 0
                if not _pair_less(
                    max(n_left, n_right), min(n_left, n_right), max(min_left, min_right), min(min_left, min_right)
                ):
                    break
            if _pair_less(
                max(n_left, n_right), min(n_left, n_right), max(min_left, min_right), min(min_left, min_right)
            ):
                best, min_left, min_right = i, n_left, n_right
        node = nodes
        nodes += 1
        a = pool[begin + best]
        b = next_vertex[a]
        node_vertex[node], left_child[node], right_child[node] = a, -1, -1
        if parent >= 0 and parent_side == 0:
            left_child[parent] = node
        elif parent >= 0:
            right_child[parent] = node
        if pool_end + min_left + min_right > pool.shape[0]:
            pool = _grown(pool, 2 * (pool_end + min_left + min_right))
        left_begin, right_begin = pool_end, pool_end + min_left
        pool_end += min_left + min_right
        n_left = n_right = 0
        ux, uy = points[b, 0] - points[a, 0], points[b, 1] - points[a, 1]
        for j in range(size):
            if j == best:
                continue
            c = pool[begin + j]
            side = _side(points, next_vertex, a, c)
            if side == 0:
                pool[left_begin + n_left] = c
                n_left += 1
                continue
            if side == 1:
                pool[right_begin + n_right] = c
                n_right += 1
                continue
            # cut edge c -> n where it crosses the node's line
            if num_vertices == capacity:
                capacity *= 2
                points, directions = _grown(points, capacity), _grown(directions, capacity)
                next_vertex, previous, convex = (
                    _grown(next_vertex, capacity),
                    _grown(previous, capacity),
                    _grown(convex, capacity),
                )
                node_vertex, left_child = _grown(node_vertex, capacity), _grown(left_child, capacity)
                right_child, stack = _grown(right_child, capacity), _grown(stack, capacity + 1)
            n = next_vertex[c]
            t = _det(ux, uy, points[c, 0] - points[a, 0], points[c, 1] - points[a, 1]) / _det(
                ux, uy, points[c, 0] - points[n, 0], points[c, 1] - points[n, 1]
            )
            cut = num_vertices
            num_vertices += 1
            points[cut, 0] = points[c, 0] + t * (points[n, 0] - points[c, 0])
            points[cut, 1] = points[c, 1] + t * (points[n, 1] - points[c, 1])
            directions[cut, 0], directions[cut, 1] = directions[c, 0], directions[c, 1]
            next_vertex[cut], previous[cut], convex[cut] = n, c, True
            next_vertex[c], previous[n] = cut, cut
            c_left = _left_of(points[a, 0], points[a, 1], points[b, 0], points[b, 1], points[c, 0], points[c, 1])
            if c_left > _ZERO:
                pool[left_begin + n_left], pool[right_begin + n_right] = c, cut
            else:
                pool[left_begin + n_left], pool[right_begin + n_right] = cut, c
            n_left += 1
            n_right += 1
        # the left subtree is built first (RVO2 recurses into it first; the cuts it makes come first)
        if n_right:
            stack[top, 0], stack[top, 1], stack[top, 2], stack[top, 3] = right_begin, right_begin + n_right, node, 1
            top += 1
        if n_left:
            stack[top, 0], stack[top, 1], stack[top, 2], stack[top, 3] = left_begin, left_begin + n_left, node, 0
            top += 1
    return points, directions, next_vertex, previous, convex, num_vertices, node_vertex, left_child, right_child


@numba.njit(cache=True)
def refresh_obstacles(segments, mask, known, obstacles):
    """Bring ``obstacles``, RVO2's obstacle structure per world, up to date with the geometry
    ``segments`` (B, S, 2, 2) float32 metres, ``mask`` (B, S) bool: a world is rebuilt
    (:func:`obstacle_vertices`, :func:`obstacle_tree`) only when its geometry differs from the one it
    was built from, which ``known`` = (segments (B, S, 2, 2), mask (B, S), built (B,) bool) records.

    ``obstacles`` = (counts (B,) vertices; points, directions (B, C, 2); next_vertex, previous (B, C);
    convex (B, C) bool; node_vertex, left_child, right_child (B, C)), rows ``0..counts[w]-1`` valid.
    Returns 0, or the capacity C a world needs that these arrays lack (that world stays unbuilt).
    """
    known_segments, known_mask, built = known
    counts, all_points, all_directions, all_next, all_previous, all_convex, all_nodes, all_left, all_right = obstacles
    B, S = mask.shape
    capacity, need = all_points.shape[1], 0
    for w in range(B):
        if built[w] and np.array_equal(known_mask[w], mask[w]) and np.array_equal(known_segments[w], segments[w]):
            continue
        built[w] = False
        points, directions = np.empty((2 * S, 2), dtype=np.float32), np.empty((2 * S, 2), dtype=np.float32)
        next_vertex, previous = np.empty(2 * S, dtype=np.int64), np.empty(2 * S, dtype=np.int64)
        convex = np.empty(2 * S, dtype=np.bool_)
        n = obstacle_vertices(segments[w], mask[w], points, directions, next_vertex, previous, convex)
        points, directions, next_vertex, previous, convex, n, node_vertex, left_child, right_child = obstacle_tree(
            points, directions, next_vertex, previous, convex, n
        )
        if n > capacity:
            need = max(need, n)
            continue
        counts[w] = n
        all_points[w, :n], all_directions[w, :n] = points[:n], directions[:n]
        all_next[w, :n], all_previous[w, :n], all_convex[w, :n] = next_vertex[:n], previous[:n], convex[:n]
        all_nodes[w, :n], all_left[w, :n], all_right[w, :n] = node_vertex[:n], left_child[:n], right_child[:n]
        known_segments[w], known_mask[w] = segments[w], mask[w]
        built[w] = True
    return need


@numba.njit(cache=True)
def obstacle_neighbors(
    points, next_vertex, node_vertex, left_child, right_child, num_nodes, px, py, range_sq, near_sq, near
):
    """RVO2's obstacle neighbours of an agent at (px, py): the obstacle edges (vertex v to its next)
    it sees from their outer side (strictly right of the edge) closer than ``sqrt(range_sq)``, nearest
    first, written to ``near`` (their first vertices) and ``near_sq`` (squared distances, m^2).
    Returns their count. Edges are met in RVO2's order, the in-order walk of :func:`obstacle_tree`
    that takes the agent's side of each node's line first, so that ties are broken as RVO2 breaks
    them (RVO2 skips subtrees out of range, which holds no edge in range)."""
    count = 0
    stack = np.empty((2 * num_nodes + 1, 2), dtype=np.int64)  # node, whether expanded
    stack[0, 0], stack[0, 1] = 0, 0
    top = 1 if num_nodes else 0
    while top > 0:
        top -= 1
        node, expanded = stack[top, 0], stack[top, 1]
        v = node_vertex[node]
        n = next_vertex[v]
        ax, ay, bx, by = points[v, 0], points[v, 1], points[n, 0], points[n, 1]
        left = _left_of(ax, ay, bx, by, px, py)
        if not expanded:
            near_child, far_child = (
                (left_child[node], right_child[node]) if left >= _ZERO else (right_child[node], left_child[node])
            )
            if far_child >= 0:
                stack[top, 0], stack[top, 1] = far_child, 0
                top += 1
            stack[top, 0], stack[top, 1] = node, 1
            top += 1
            if near_child >= 0:
                stack[top, 0], stack[top, 1] = near_child, 0
                top += 1
            continue
        ex, ey = bx - ax, by - ay
        length_sq = ex * ex + ey * ey
        if left >= _ZERO or left * left / length_sq >= range_sq:
            continue
        r = ((px - ax) * ex + (py - ay) * ey) / length_sq
        if r < _ZERO:
            qx, qy = px - ax, py - ay
        elif r > _ONE:
            qx, qy = px - bx, py - by
        else:
            qx, qy = px - (ax + r * ex), py - (ay + r * ey)
        d_sq = qx * qx + qy * qy
        if d_sq >= range_sq:
            continue
        k = count
        while k > 0 and d_sq < near_sq[k - 1]:
            near_sq[k], near[k] = near_sq[k - 1], near[k - 1]
            k -= 1
        near_sq[k], near[k] = d_sq, v
        count += 1
    return count


@numba.njit(cache=True)
def _leg_directions(rx, ry, dist_sq, radius, radius_sq):
    """Unit directions of the left and right tangents from the agent to the disc ``radius`` around a
    vertex at relative position (rx, ry), ``dist_sq`` = |r|^2 > radius^2."""
    leg = math.sqrt(dist_sq - radius_sq)
    inv = _ONE / dist_sq
    left_x, left_y = (rx * leg - ry * radius) * inv, (rx * radius + ry * leg) * inv
    right_x, right_y = (rx * leg + ry * radius) * inv, (-rx * radius + ry * leg) * inv
    return left_x, left_y, right_x, right_y


@numba.njit(cache=True)
def obstacle_line(
    v1, points, directions, next_vertex, previous, convex, px, py, vx, vy, radius, inv_tau, lines, num_lines
):
    """RVO2's ORCA line of an agent (position p, velocity v, radius m) against the obstacle edge from
    vertex ``v1`` to its next, over the horizon 1 / ``inv_tau`` s. Returns whether it wrote one, to
    ``lines[num_lines]``: none when the edge is covered by the lines ``0..num_lines-1`` already, when
    a non-convex vertex or a neighbouring edge is responsible, or when the velocity projects onto a
    leg that belongs to a neighbouring edge. Obstacle lines take the whole avoidance (no sharing).
    """
    v2 = next_vertex[v1]
    r1x, r1y = points[v1, 0] - px, points[v1, 1] - py
    r2x, r2y = points[v2, 0] - px, points[v2, 1] - py
    margin = inv_tau * radius
    for j in range(num_lines):
        dx, dy, qx, qy = lines[j, 0], lines[j, 1], lines[j, 2], lines[j, 3]
        if (
            _det(inv_tau * r1x - qx, inv_tau * r1y - qy, dx, dy) - margin >= -EPSILON
            and _det(inv_tau * r2x - qx, inv_tau * r2y - qy, dx, dy) - margin >= -EPSILON
        ):
            return False  # both ends (with the agent's radius) lie beyond line j already
    dist_sq1, dist_sq2 = r1x * r1x + r1y * r1y, r2x * r2x + r2y * r2y
    radius_sq = radius * radius
    ox, oy = points[v2, 0] - points[v1, 0], points[v2, 1] - points[v1, 1]
    s = (-r1x * ox + -r1y * oy) / (ox * ox + oy * oy)
    ex, ey = -r1x - s * ox, -r1y - s * oy
    dist_sq_line = ex * ex + ey * ey
    line = lines[num_lines]
    # already touching: the line through the origin forbids moving further in
    if s < _ZERO and dist_sq1 <= radius_sq:
        if not convex[v1]:
            return False
        inv = _ONE / math.sqrt(r1y * r1y + r1x * r1x)
        line[0], line[1], line[2], line[3] = -r1y * inv, r1x * inv, _ZERO, _ZERO
        return True
    if s > _ONE and dist_sq2 <= radius_sq:
        # the next edge takes care of its start vertex unless the agent is behind that edge's line
        if not convex[v2] or _det(r2x, r2y, directions[v2, 0], directions[v2, 1]) < _ZERO:
            return False
        inv = _ONE / math.sqrt(r2y * r2y + r2x * r2x)
        line[0], line[1], line[2], line[3] = -r2y * inv, r2x * inv, _ZERO, _ZERO
        return True
    if s >= _ZERO and s <= _ONE and dist_sq_line <= radius_sq:
        line[0], line[1], line[2], line[3] = -directions[v1, 0], -directions[v1, 1], _ZERO, _ZERO
        return True
    # no collision: the velocity obstacle's legs (seen obliquely, both come from one vertex; a
    # non-convex vertex extends the cut-off line instead)
    if s < _ZERO and dist_sq_line <= radius_sq:
        if not convex[v1]:
            return False
        v2 = v1
        lx, ly, rx, ry = _leg_directions(r1x, r1y, dist_sq1, radius, radius_sq)
    elif s > _ONE and dist_sq_line <= radius_sq:
        if not convex[v2]:
            return False
        v1 = v2
        lx, ly, rx, ry = _leg_directions(r2x, r2y, dist_sq2, radius, radius_sq)
    else:
        if convex[v1]:
            lx, ly, _, _ = _leg_directions(r1x, r1y, dist_sq1, radius, radius_sq)
        else:
            lx, ly = -directions[v1, 0], -directions[v1, 1]
        if convex[v2]:
            _, _, rx, ry = _leg_directions(r2x, r2y, dist_sq2, radius, radius_sq)
        else:
            rx, ry = directions[v1, 0], directions[v1, 1]
    # a leg pointing into a neighbouring edge is replaced by that edge ("foreign": no constraint
    # when the velocity projects onto it, the neighbour's own line handles it)
    left_neighbor = previous[v1]
    left_foreign = right_foreign = False
    if convex[v1] and _det(lx, ly, -directions[left_neighbor, 0], -directions[left_neighbor, 1]) >= _ZERO:
        lx, ly = -directions[left_neighbor, 0], -directions[left_neighbor, 1]
        left_foreign = True
    if convex[v2] and _det(rx, ry, directions[v2, 0], directions[v2, 1]) <= _ZERO:
        rx, ry = directions[v2, 0], directions[v2, 1]
        right_foreign = True
    # cut-off centres: the vertices scaled by the horizon
    lcx, lcy = inv_tau * (points[v1, 0] - px), inv_tau * (points[v1, 1] - py)
    rcx, rcy = inv_tau * (points[v2, 0] - px), inv_tau * (points[v2, 1] - py)
    cx, cy = rcx - lcx, rcy - lcy
    one_vertex = v1 == v2
    t = _HALF if one_vertex else ((vx - lcx) * cx + (vy - lcy) * cy) / (cx * cx + cy * cy)
    t_left = (vx - lcx) * lx + (vy - lcy) * ly
    t_right = (vx - rcx) * rx + (vy - rcy) * ry
    if (t < _ZERO and t_left < _ZERO) or (one_vertex and t_left < _ZERO and t_right < _ZERO):
        _cutoff_circle_line(vx - lcx, vy - lcy, lcx, lcy, margin, line)
        return True
    if t > _ONE and t_right < _ZERO:
        _cutoff_circle_line(vx - rcx, vy - rcy, rcx, rcy, margin, line)
        return True
    # otherwise the nearest of the cut-off segment and the two legs
    dist_sq_cutoff, dist_sq_left, dist_sq_right = _INF, _INF, _INF
    if not (t < _ZERO or t > _ONE or one_vertex):
        ex, ey = vx - (lcx + t * cx), vy - (lcy + t * cy)
        dist_sq_cutoff = ex * ex + ey * ey
    if t_left >= _ZERO:
        ex, ey = vx - (lcx + t_left * lx), vy - (lcy + t_left * ly)
        dist_sq_left = ex * ex + ey * ey
    if t_right >= _ZERO:
        ex, ey = vx - (rcx + t_right * rx), vy - (rcy + t_right * ry)
        dist_sq_right = ex * ex + ey * ey
    if dist_sq_cutoff <= dist_sq_left and dist_sq_cutoff <= dist_sq_right:
        dx, dy, cx, cy = -directions[v1, 0], -directions[v1, 1], lcx, lcy
    elif dist_sq_left <= dist_sq_right:
        if left_foreign:
            return False
        dx, dy, cx, cy = lx, ly, lcx, lcy
    else:
        if right_foreign:
            return False
        dx, dy, cx, cy = -rx, -ry, rcx, rcy
    line[0], line[1], line[2], line[3] = dx, dy, cx + margin * -dy, cy + margin * dx
    return True


@numba.njit(cache=True)
def obstacle_lines(obstacles, w, px, py, vx, vy, radius, max_speed, time_horizon_obst, lines, near_sq, near):
    """Write RVO2's obstacle lines of an agent (position p m, velocity v m/s, radius m, speed limit
    ``max_speed`` m/s) in world ``w`` of ``obstacles`` (:func:`refresh_obstacles`) into ``lines[0..]``;
    returns their count. The edges within RVO2's obstacle range (the distance covered in
    ``time_horizon_obst`` s at full speed, plus the radius), nearest first; ``near_sq``, ``near``:
    scratch of at least ``obstacles[0][w]`` entries."""
    counts, points, directions, next_vertex, previous, convex, node_vertex, left_child, right_child = obstacles
    if counts[w] == 0:
        return 0
    reach = time_horizon_obst * max_speed + radius
    count = obstacle_neighbors(
        points[w],
        next_vertex[w],
        node_vertex[w],
        left_child[w],
        right_child[w],
        counts[w],
        px,
        py,
        reach * reach,
        near_sq,
        near,
    )
    inv_tau, num_lines = _ONE / time_horizon_obst, 0
    for k in range(count):
        if obstacle_line(
            near[k],
            points[w],
            directions[w],
            next_vertex[w],
            previous[w],
            convex[w],
            px,
            py,
            vx,
            vy,
            radius,
            inv_tau,
            lines,
            num_lines,
        ):
            num_lines += 1
    return num_lines


@numba.njit(cache=True)
def _cutoff_circle_line(wx, wy, cx, cy, margin, line):
    """The line tangent to a cut-off circle (centre c, radius ``margin``) where w = v - c points."""
    inv = _ONE / math.sqrt(wx * wx + wy * wy)
    ux, uy = wx * inv, wy * inv
    line[0], line[1], line[2], line[3] = uy, -ux, cx + margin * ux, cy + margin * uy


def orca_kernel(
    positions,
    velocities,
    radii,
    present,
    goals,
    speeds,
    obstacles,
    num_robots,
    first,
    neighbor_dist,
    max_neighbors,
    time_horizon,
    time_horizon_obst,
    robot_share,
    dt,
    out,
):
    """New velocities ``out`` (B, P, 2) m/s of all pedestrians; every array float32 except
    ``present``, every scalar float32 except the counts.

    positions, velocities (B, N, 2); radii (B, N) m, safety space included; present (B, N) bool;
    goals (B, P, 2) m; speeds (B, P) m/s preferred speeds, also the speed limits; ``obstacles`` the
    static geometry as :func:`refresh_obstacles` leaves it (no vertices: open space), avoided over
    ``time_horizon_obst`` s; partners are agents ``first..N-1``; ``robot_share`` is a pedestrian's
    part of the avoidance of a robot.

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
            obstacles,
            num_robots,
            first,
            neighbor_dist,
            max_neighbors,
            time_horizon,
            time_horizon_obst,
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
    obstacles,
    num_robots,
    first,
    neighbor_dist,
    max_neighbors,
    time_horizon,
    time_horizon_obst,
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
            obstacles,
            num_robots,
            first,
            neighbor_dist,
            max_neighbors,
            time_horizon,
            time_horizon_obst,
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
    obstacles,
    num_robots,
    first,
    neighbor_dist,
    max_neighbors,
    time_horizon,
    time_horizon_obst,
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
            obstacles,
            num_robots,
            first,
            neighbor_dist,
            max_neighbors,
            time_horizon,
            time_horizon_obst,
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
    obstacles,
    num_robots,
    first,
    neighbor_dist,
    max_neighbors,
    time_horizon,
    time_horizon_obst,
    robot_share,
    dt,
    out,
):
    N, P = radii.shape[1], speeds.shape[1]
    range_sq_max = neighbor_dist * neighbor_dist
    inv_th, inv_dt = _ONE / time_horizon, _ONE / dt
    num_vertices = obstacles[0][w]
    lines = np.empty((num_vertices + N, 4), dtype=np.float32)
    projected = np.empty((num_vertices + N, 4), dtype=np.float32)
    near_sq = np.empty(max(N, num_vertices), dtype=np.float32)
    near = np.empty(max(N, num_vertices), dtype=np.int64)
    for p in range(P):
        i = num_robots + p
        px, py = positions[w, i, 0], positions[w, i, 1]
        vx, vy = velocities[w, i, 0], velocities[w, i, 1]
        speed = speeds[w, p]
        # obstacle lines first: the LP keeps them hard
        num_obst = obstacle_lines(
            obstacles, w, px, py, vx, vy, radii[w, i], speed, time_horizon_obst, lines, near_sq, near
        )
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
                lines[num_obst + k],
            )
        num_lines = num_obst + count
        opt_x, opt_y = _preferred(px, py, goals[w, p, 0], goals[w, p, 1], speed)
        fail, x, y = linear_program2(lines, num_lines, speed, opt_x, opt_y, False)
        if fail < num_lines:
            x, y = linear_program3(lines, num_lines, num_obst, fail, speed, x, y, projected)
        out[w, p, 0], out[w, p, 1] = x, y
