"""ORCA (van den Berg et al. 2011) in torch ops for tensors on any device, vectorised over worlds x pedestrians.

The same neighbour selection, half-planes and linear programs as the numba kernel
(:mod:`marl_crowd.policies.pedestrians._orca_kernels`, RVO2's semantics), in float32 in the kernel's order of
operations, so that the two agree to float32 rounding (bit for bit on the runs the tests check). Each
pedestrian's linear program is one *problem*; the problems of a chunk of worlds are solved together:

* the kernel's branches become masked selections (``torch.where``), its loops over earlier lines
  min/max reductions: linear program 1 of every line against the lines before it is computed at
  once (:func:`_lp1_all`), leaving only a short sequential pass over the line index
  (:func:`_lp2_pass`) that decides which results linear program 2 keeps;
* linear program 3 (the fallback when the half-planes conflict) needs, for each line i, a linear
  program 2 over the lines "between" i and the earlier lines. Those programs do not depend on LP3's
  running state, so they are solved for every i together; one more pass over i then applies LP3's
  sequential rule. Problems that do not need LP3 compute it too and discard it: the price of having
  no data-dependent control flow, hence no host synchronisation anywhere (in the default crowd about
  a quarter of the problems need LP3, so the waste is about 4x).

The work per problem is O(K^3) for K lines (LP3's programs), against the kernel's O(K^2) when no LP3
is needed, so on the CPU the numba kernel stays the default; this is the path for accelerators.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

#: RVO2's tolerance for (almost) parallel lines, as the kernel rounds it.
EPSILON = float(np.float32(1e-5))
#: Pedestrians (linear programs) solved at once: bounds LP3's (problems, K, K) buffers and
#: temporaries, about 30 MB per 1,000 problems for K = 19 lines (2 GB per chunk).
PROBLEMS_PER_CHUNK = 1 << 16


def _f32(value: float) -> float:
    """``value`` rounded to float32, as the kernel's scalar arguments are (exact as a Python float)."""
    return float(np.float32(value))


def _sqrt(x: Tensor) -> Tensor:
    """Correctly rounded float32 square root, as the kernel's. torch's float32 ``sqrt`` on the CPU is
    not (about 0.6 % of values come out one ulp off); the float64 root rounded to float32 is, on every
    device (the double rounding is innocuous for a square root)."""
    return torch.sqrt(x.double()).to(x.dtype)


def _det(ax: Tensor, ay: Tensor, bx: Tensor, by: Tensor) -> Tensor:
    return ax * by - ay * bx


def orca_velocities(
    positions: Tensor,
    velocities: Tensor,
    radii: Tensor,
    present: Tensor,
    goals: Tensor,
    speeds: Tensor,
    num_robots: int,
    first: int,
    neighbor_dist: float,
    max_neighbors: int,
    time_horizon: float,
    robot_share: float,
    dt: float,
) -> Tensor:
    """New velocities (B, P, 2) m/s of all pedestrians, as :func:`~._orca_kernels.orca_kernel` computes them.

    positions, velocities (B, N, 2) float32; radii (B, N) float32 metres, safety space included;
    present (B, N) bool; goals (B, P, 2) metres; speeds (B, P) m/s preferred speeds, also the speed
    limits; partners are agents ``first..N-1``; ``robot_share`` is a pedestrian's part of the
    avoidance of a robot. Scalars are rounded to float32 as the kernel takes them.
    """
    B, P = speeds.shape
    scalars = (num_robots, first, _f32(neighbor_dist), max_neighbors, _f32(time_horizon), _f32(robot_share), _f32(dt))
    step = max(1, PROBLEMS_PER_CHUNK // max(P, 1))
    parts = [
        _orca_worlds(
            positions[w : w + step],
            velocities[w : w + step],
            radii[w : w + step],
            present[w : w + step],
            goals[w : w + step],
            speeds[w : w + step],
            *scalars,
        )
        for w in range(0, B, step)
    ]
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def _orca_worlds(
    positions: Tensor,
    velocities: Tensor,
    radii: Tensor,
    present: Tensor,
    goals: Tensor,
    speeds: Tensor,
    num_robots: int,
    first: int,
    neighbor_dist: float,
    max_neighbors: int,
    time_horizon: float,
    robot_share: float,
    dt: float,
) -> Tensor:
    B, N = radii.shape
    P, R = speeds.shape[1], num_robots
    K = min(max_neighbors, N - first - 1)  # at most this many lines per pedestrian (itself excluded)
    own_pos, own_vel, own_radii = positions[:, R:], velocities[:, R:], radii[:, R:]
    px, py = own_pos[..., 0], own_pos[..., 1]  # (B, P)
    opt_x, opt_y = _preferred(px, py, goals[..., 0], goals[..., 1], speeds)
    if K <= 0:
        x, y = _clip_to_disc(opt_x, opt_y, speeds)
        return torch.stack([x, y], dim=-1)

    # the K nearest partners strictly within neighbor_dist, nearest first, ties in index order (the
    # kernel's insertion sort); fewer where fewer qualify
    ex = px[..., None] - positions[:, None, first:, 0]  # (B, P, M)
    ey = py[..., None] - positions[:, None, first:, 1]
    d_sq = ex * ex + ey * ey
    partner = torch.arange(N - first, device=positions.device)
    itself = partner == (torch.arange(P, device=positions.device) + R - first)[:, None]  # (P, M)
    valid = present[:, None, first:] & ~itself & (d_sq < neighbor_dist * neighbor_dist)
    order = d_sq.masked_fill(~valid, math.inf).sort(dim=-1, stable=True).indices[..., :K] + first  # (B, P, K)
    count = valid.sum(dim=-1).clamp(max=K)  # (B, P)

    flat = order.reshape(B, P * K)
    gather = lambda values: values.gather(1, flat).reshape(B, P, K)  # noqa: E731  (B, N) -> (B, P, K)
    line = _orca_lines(
        gather(positions[..., 0]) - px[..., None],
        gather(positions[..., 1]) - py[..., None],
        own_vel[..., 0, None] - gather(velocities[..., 0]),
        own_vel[..., 1, None] - gather(velocities[..., 1]),
        # float64 quotient rounded to float32 = the kernel's float32 quotient (innocuous double rounding)
        own_radii[..., None] + gather(radii),
        _f32(1.0 / time_horizon),
        _f32(1.0 / dt),
        torch.where(order < R, robot_share, 0.5),
        own_vel[..., 0, None],
        own_vel[..., 1, None],
    )

    # one linear program per pedestrian: flatten (B, P) to Q problems
    dx, dy, point_x, point_y = (c.reshape(B * P, K) for c in line)
    count, speed = count.reshape(-1), speeds.reshape(-1)
    opt_x, opt_y = opt_x.reshape(-1), opt_y.reshape(-1)
    usable = torch.arange(K, device=positions.device) < count[:, None]  # (Q, K)
    x, y = _clip_to_disc(opt_x, opt_y, speed)
    feasible, lp1_x, lp1_y = _lp1_all(dx, dy, point_x, point_y, usable, speed, opt_x, opt_y, direction_opt=False)
    x, y, fail = _lp2_pass(dx, dy, point_x, point_y, usable, feasible, lp1_x, lp1_y, x, y)
    x, y = _lp3(dx, dy, point_x, point_y, count, fail, speed, x, y)
    return torch.stack([x, y], dim=-1).reshape(B, P, 2)


def _preferred(px: Tensor, py: Tensor, gx: Tensor, gy: Tensor, speed: Tensor) -> tuple[Tensor, Tensor]:
    """Toward the goal at ``speed``, zero at the goal (the kernel's ``_preferred``)."""
    ex, ey = gx - px, gy - py
    dist = _sqrt(ex * ex + ey * ey)
    away = dist > 1e-9
    return torch.where(away, ex / dist * speed, 0.0), torch.where(away, ey / dist * speed, 0.0)


def _clip_to_disc(x: Tensor, y: Tensor, radius: Tensor) -> tuple[Tensor, Tensor]:
    """LP2's start: the optimum pulled onto the disc ``radius`` when outside it."""
    outside = x * x + y * y > radius * radius
    inv_norm = 1.0 / _sqrt(x * x + y * y)
    return torch.where(outside, x * inv_norm * radius, x), torch.where(outside, y * inv_norm * radius, y)


def _orca_lines(
    rel_px: Tensor,
    rel_py: Tensor,
    rel_vx: Tensor,
    rel_vy: Tensor,
    combined_radius: Tensor,
    inv_time_horizon: float,
    inv_dt: float,
    share: Tensor,
    vx: Tensor,
    vy: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The kernel's ``orca_line`` on whole tensors: ``(direction_x, direction_y, point_x, point_y)``.

    Every branch is computed everywhere and the right one selected; the values a branch would not
    reach (square roots of negatives, divisions by zero) are discarded by the selection.
    """
    dist_sq = rel_px * rel_px + rel_py * rel_py
    r_sq = combined_radius * combined_radius
    apart = dist_sq > r_sq

    # apart, closest boundary point on the cut-off disc
    wx, wy = rel_vx - inv_time_horizon * rel_px, rel_vy - inv_time_horizon * rel_py
    w_sq = wx * wx + wy * wy
    dot = wx * rel_px + wy * rel_py
    on_disc = (dot < 0.0) & (dot * dot > r_sq * w_sq)
    w_len = _sqrt(w_sq)
    inv_w = 1.0 / w_len
    ux, uy = wx * inv_w, wy * inv_w
    scale = combined_radius * inv_time_horizon - w_len
    disc = (uy, -ux, scale * ux, scale * uy)

    # apart, closest boundary point on a leg of the cone
    leg = _sqrt(dist_sq - r_sq)
    inv_d = 1.0 / dist_sq
    left = _det(rel_px, rel_py, wx, wy) > 0.0
    dx = torch.where(
        left, (rel_px * leg - rel_py * combined_radius) * inv_d, -(rel_px * leg + rel_py * combined_radius) * inv_d
    )
    dy = torch.where(
        left, (rel_px * combined_radius + rel_py * leg) * inv_d, -(-rel_px * combined_radius + rel_py * leg) * inv_d
    )
    along = rel_vx * dx + rel_vy * dy
    cone = (dx, dy, along * dx - rel_vx, along * dy - rel_vy)

    # overlapping: the cut-off disc of one time step
    wx, wy = rel_vx - inv_dt * rel_px, rel_vy - inv_dt * rel_py
    w_len = _sqrt(wx * wx + wy * wy)
    moving = w_len > 0.0
    inv_w = 1.0 / w_len
    ux, uy = torch.where(moving, wx * inv_w, 1.0), torch.where(moving, wy * inv_w, 0.0)
    scale = combined_radius * inv_dt - w_len
    overlap = (uy, -ux, scale * ux, scale * uy)

    dx, dy, bx, by = (
        torch.where(apart, torch.where(on_disc, a, b), c) for a, b, c in zip(disc, cone, overlap, strict=True)
    )
    return dx, dy, vx + share * bx, vy + share * by


def _lp1_all(
    dx: Tensor,
    dy: Tensor,
    px: Tensor,
    py: Tensor,
    usable: Tensor,
    radius: Tensor,
    opt_x: Tensor,
    opt_y: Tensor,
    direction_opt: bool,
) -> tuple[Tensor, Tensor, Tensor]:
    """Linear program 1 of every line against the usable lines before it, all at once.

    Lines (..., L) (direction, point), ``usable`` (..., L) bool; radius, opt (...). Returns
    ``(feasible, x, y)`` (..., L): the kernel's ``linear_program1(lines, l, ...)`` for each l, with
    the lines the kernel would not have (unusable ones) left out.
    """
    radius, opt_x, opt_y = radius[..., None], opt_x[..., None], opt_y[..., None]
    dot = px * dx + py * dy
    discriminant = dot * dot + radius * radius - (px * px + py * py)
    root = _sqrt(discriminant.clamp_min(0.0))
    t_left, t_right = -dot - root, -dot + root
    # line l (dim -2) against an earlier line m (dim -1)
    denominator = _det(dx[..., :, None], dy[..., :, None], dx[..., None, :], dy[..., None, :])
    numerator = _det(
        dx[..., None, :], dy[..., None, :], px[..., :, None] - px[..., None, :], py[..., :, None] - py[..., None, :]
    )
    L = dx.shape[-1]
    earlier = usable[..., None, :] & torch.ones(L, L, dtype=torch.bool, device=dx.device).tril(-1)
    parallel = denominator.abs() <= EPSILON
    blocked = (earlier & parallel & (numerator < 0.0)).any(dim=-1)  # parallel and on the forbidden side
    t = numerator / denominator
    bounding = earlier & ~parallel
    t_right = torch.minimum(t_right, torch.where(bounding & (denominator >= 0.0), t, math.inf).amin(dim=-1))
    t_left = torch.maximum(t_left, torch.where(bounding & (denominator < 0.0), t, -math.inf).amax(dim=-1))
    feasible = (discriminant >= 0.0) & ~blocked & (t_left <= t_right)
    if direction_opt:
        t = torch.where(opt_x * dx + opt_y * dy > 0.0, t_right, t_left)
    else:
        t = torch.minimum(torch.maximum(dx * (opt_x - px) + dy * (opt_y - py), t_left), t_right)
    return feasible, px + t * dx, py + t * dy


def _lp2_pass(
    dx: Tensor,
    dy: Tensor,
    px: Tensor,
    py: Tensor,
    usable: Tensor,
    feasible: Tensor,
    lp1_x: Tensor,
    lp1_y: Tensor,
    x: Tensor,
    y: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """Linear program 2's pass over the lines (..., L) from the start ``(x, y)`` (...), with the LP1
    results of :func:`_lp1_all`: each usable line the current point violates moves it to that line's
    LP1 optimum, or, where that is infeasible, stops the program.

    Returns ``(x, y, fail)``: ``fail`` (...) long is the first line that could not be satisfied
    (L where none), ``(x, y)`` the optimum of the lines before it.
    """
    L = dx.shape[-1]
    fail = torch.full(x.shape, L, dtype=torch.long, device=x.device)
    running = torch.ones(x.shape, dtype=torch.bool, device=x.device)
    for i in range(L):
        violated = running & usable[..., i] & (_det(dx[..., i], dy[..., i], px[..., i] - x, py[..., i] - y) > 0.0)
        stuck = violated & ~feasible[..., i]
        fail = fail.masked_fill(stuck, i)
        running = running & ~stuck
        moved = violated & feasible[..., i]
        x, y = torch.where(moved, lp1_x[..., i], x), torch.where(moved, lp1_y[..., i], y)
    return x, y, fail


def _lp3(
    dx: Tensor, dy: Tensor, px: Tensor, py: Tensor, count: Tensor, begin: Tensor, radius: Tensor, x: Tensor, y: Tensor
) -> tuple[Tensor, Tensor]:
    """Linear program 3 where LP2 failed (``begin < count``), from LP2's partial result ``(x, y)`` (Q,):
    the velocity in the disc that minimises the largest violation of the lines from ``begin`` on.

    Lines (Q, K). For line i the kernel solves LP2 (direction ``(-d_i.y, d_i.x)``, no start clipping)
    over the lines on which line i and each earlier line j are violated equally; line i itself only
    decides whether that result is used. So the projected lines of every (i, j) are built at once,
    LP1 of each against the earlier ones is solved per i, their LP2 passes run together over j, and
    a last pass over i applies the kernel's rule.
    """
    Q, K = dx.shape
    opt_x, opt_y = -dy, dx  # (Q, K): LP3's direction for each line i
    # per line i, the projected lines j < i and LP1 of each against the earlier ones, in (Q, i, j) buffers
    buffers = [torch.zeros(Q, K, K, device=dx.device) for _ in range(6)]
    usable, feasible = (torch.zeros(Q, K, K, dtype=torch.bool, device=dx.device) for _ in range(2))
    for i in range(1, K):
        projected, use = _projected_lines(dx, dy, px, py, i)
        results = _lp1_all(*projected, use, radius, opt_x[:, i], opt_y[:, i], direction_opt=True)
        for buffer, value in zip(
            [*buffers, usable, feasible], [*projected, *results[1:], use, results[0]], strict=True
        ):
            buffer[:, i, :i] = value
    pdx, pdy, ppx, ppy, lp1_x, lp1_y = buffers  # the projected lines, LP1's results on them
    line_x, line_y, fail = _lp2_pass(
        pdx, pdy, ppx, ppy, usable, feasible, lp1_x, lp1_y, opt_x * radius[:, None], opt_y * radius[:, None]
    )
    solved = fail == K  # a failure can only come from rounding: the kernel keeps its point then

    distance = torch.zeros_like(x)
    for i in range(K):
        run = (begin <= i) & (i < count) & (_det(dx[:, i], dy[:, i], px[:, i] - x, py[:, i] - y) > distance)
        take = run & solved[:, i]
        x, y = torch.where(take, line_x[:, i], x), torch.where(take, line_y[:, i], y)
        distance = torch.where(run, _det(dx[:, i], dy[:, i], px[:, i] - x, py[:, i] - y), distance)
    return x, y


def _projected_lines(
    dx: Tensor, dy: Tensor, px: Tensor, py: Tensor, i: int
) -> tuple[tuple[Tensor, Tensor, Tensor, Tensor], Tensor]:
    """LP3's lines for line i of the lines (Q, K): on line j < i, lines i and j are violated equally.

    Returns the lines (direction, point; (Q, i) each) and whether each counts (Q, i) bool: a line j of the
    same direction as line i adds nothing.
    """
    dix, diy, pix, piy = dx[:, i, None], dy[:, i, None], px[:, i, None], py[:, i, None]
    djx, djy, pjx, pjy = dx[:, :i], dy[:, :i], px[:, :i], py[:, :i]
    determinant = _det(dix, diy, djx, djy)
    parallel = determinant.abs() <= EPSILON
    s = _det(djx, djy, pix - pjx, piy - pjy) / determinant
    qx = torch.where(parallel, 0.5 * (pix + pjx), pix + s * dix)
    qy = torch.where(parallel, 0.5 * (piy + pjy), piy + s * diy)
    ex, ey = djx - dix, djy - diy
    inv_norm = 1.0 / _sqrt(ex * ex + ey * ey)
    return (ex * inv_norm, ey * inv_norm, qx, qy), ~(parallel & (dix * djx + diy * djy > 0.0))
