"""Implicit differentiation of the projection QP on its active set (OptNet-style), batched in numba.

At the solution ``x`` of ``min ½‖x − x0‖²  s.t.  a_k·x ≤ b_k`` with active normals ``N`` (columns
``a_k``, ``k ∈ S``) and multipliers ``λ_S``, the KKT conditions ``x = x0 − N λ_S``, ``Nᵀ x = b_S``
are differentiated. For an upstream gradient ``v = ∂L/∂x`` the adjoint system gives

    ν = (NᵀN)⁻¹ Nᵀ v,   w = v − N ν   (v projected onto the null space of the active normals)
    ∂L/∂x0 = w,   ∂L/∂b_k = ν_k,   ∂L/∂a_k = −λ_k w − ν_k x.

Degenerate cases: the set ``S`` consists of rows with a *positive* multiplier only (weakly active
rows — tight with zero multiplier — are treated as inactive); of those, rows are taken in order of
decreasing ``λ_k ‖a_k‖`` and kept only when linearly independent of the ones already kept (at most
``dim x`` rows), and ``λ_S`` is then recomputed from stationarity on that subset, so duplicate rows
or more than ``n`` rows through one vertex give a well-defined, finite gradient. Active box rows
fix their coordinate (their ``ν`` is simply not reported: bounds are constants). For relaxed
elements ``x = (u, t)`` and ``x0 = (u0, −weight)``: the relaxed problem is differentiated.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ._parallel import launch
from ._problem import Problem, Solution
from ._rows import add_column, back_solve, bounds_of, residual, row, row_count

LAM_TOL = 1e-10  # λ_k ‖a_k‖ ≤ this × max(1, ‖x0 − x‖∞): weakly active, treated as inactive
TIGHT_TOL = 1e-7  # |a_k·x − b_k| / ‖a_k‖ ≤ this × max(1, ‖x‖∞): tight (PIQP's polished accuracy)
INDEP_TOL = 1e-9  # a row within this relative distance of the span of the kept rows is dependent


# numba finds this file's cached kernels by its path, mtime and size, not by the package it is imported
# as: a cache written before policies/ and safety/ moved under marl_crowd (issue 26) names the old
# top-level modules, so this file changed with the move, which invalidates such a cache.
@njit(cache=True)
def _strength(k, G, h, lb, ub, hard, relaxed, x, lam_k, spread, size, tight_tol):
    """``λ_k ‖a_k‖`` if row ``k`` is strongly active (tight, multiplier clearly positive), else 0.

    ``spread = max(1, ‖x0 − x‖∞)`` and ``size = max(1, ‖x‖∞)`` set the scales of the tests. The
    tightness test matters for ``piqp``, whose inactive rows carry tiny positive multipliers.
    """
    if lam_k <= 0.0:
        return 0.0
    res, nrm = residual(k, G, h, lb, ub, hard, relaxed, x)
    if nrm == 0.0 or abs(res) > tight_tol * size * nrm:
        return 0.0
    s = lam_k * nrm
    return s if s > LAM_TOL * spread else 0.0


@njit(cache=True)
def _scales(u0, x, n, rel, weight):
    """``(spread, size) = (max(1, ‖x0 − x‖∞), max(1, ‖x‖∞))`` with ``x0 = (u0, −weight)``."""
    spread = 1.0
    size = 1.0
    for j in range(n + rel):
        spread = max(spread, abs((u0[j] if j < n else -weight) - x[j]))
        size = max(size, abs(x[j]))
    return spread, size


@njit(parallel=True, cache=True)
def _active_batch(u0, G, h, lb, ub, weight, x, lam, relaxed, hard_used, out, chunks):
    B, m, n = G.shape
    for c in prange(chunks):
        for b in range(c * B // chunks, (c + 1) * B // chunks):
            lbb, ubb = bounds_of(lb, ub, b)
            spread, size = _scales(u0[b], x[b], n, relaxed[b], weight)
            for k in range(m):
                s = _strength(
                    k, G[b], h[b], lbb, ubb, hard_used[b], relaxed[b], x[b], lam[b, k], spread, size, TIGHT_TOL
                )
                out[b, k] = s > 0.0


@njit(cache=True)
def select_active(u0, G, h, lb, ub, hard, rel, weight, x, lam, tight_tol, Q, R, sel, order, score, w):
    """Factor the rows the gradient uses as ``N = Q R``; return their count ``q`` (``sel[:q]``).

    Strongly active rows are taken by decreasing ``λ_k ‖a_k‖`` and kept while linearly
    independent of those already kept. ``order``, ``score`` (m + 2n + 1) and ``w`` are scratch.
    """
    m, n = G.shape
    nx = n + rel
    spread, size = _scales(u0, x, n, rel, weight)
    cnt = 0
    for k in range(row_count(m, n, rel)):
        s = _strength(k, G, h, lb, ub, hard, rel, x, lam[k], spread, size, tight_tol)
        if s > 0.0:  # insertion keeps the rows sorted by decreasing λ‖a‖
            i = cnt
            while i > 0 and score[i - 1] < s:
                score[i] = score[i - 1]
                order[i] = order[i - 1]
                i -= 1
            score[i] = s
            order[i] = k
            cnt += 1
    q = 0
    for i in range(cnt):
        if q == nx:
            break
        row(order[i], G, h, lb, ub, hard, rel, w)
        full = 0.0
        for j in range(nx):
            full += w[j] * w[j]
        nrm = add_column(Q, R, q, w, nx)
        if nrm > INDEP_TOL * np.sqrt(full):
            for j in range(nx):
                Q[j, q] = w[j] / nrm
            R[q, q] = nrm
            sel[q] = order[i]
            q += 1
    return q


@njit(parallel=True, cache=True)
def _backward_batch(gu, u0, G, h, lb, ub, weight, x, lam, relaxed, hard_used, g_u0, g_G, g_h, chunks):
    B, m, n = G.shape
    for c in prange(chunks):
        order = np.empty(m + 2 * n + 1, dtype=np.int64)
        score = np.empty(m + 2 * n + 1)
        sel = np.empty(n + 1, dtype=np.int64)
        Q = np.empty((n + 1, n + 1))
        R = np.empty((n + 1, n + 2))
        V = np.empty((7, n + 1))
        w, v, dx, coef, qdx, nu, lam_s = V[0], V[1], V[2], V[3], V[4], V[5], V[6]
        for b in range(c * B // chunks, (c + 1) * B // chunks):
            rel = relaxed[b]
            nx = n + rel
            lbb, ubb = bounds_of(lb, ub, b)
            xb = x[b]
            q = select_active(
                u0[b],
                G[b],
                h[b],
                lbb,
                ubb,
                hard_used[b],
                rel,
                weight,
                xb,
                lam[b],
                TIGHT_TOL,
                Q,
                R,
                sel,
                order,
                score,
                w,
            )
            for j in range(nx):
                v[j] = gu[b, j] if j < n else 0.0
                dx[j] = (u0[b, j] if j < n else -weight) - xb[j]  # x0 − x = N λ
            # coef = Qᵀ v, w = v − Q coef, ν = R⁻¹ coef; λ_S = R⁻¹ Qᵀ (x0 − x)
            for j in range(nx):
                w[j] = v[j]
            for i in range(q):
                ci = 0.0
                di = 0.0
                for j in range(nx):
                    ci += Q[j, i] * v[j]
                    di += Q[j, i] * dx[j]
                coef[i] = ci
                qdx[i] = di
                for j in range(nx):
                    w[j] -= ci * Q[j, i]
            back_solve(R, q, coef, nu)
            back_solve(R, q, qdx, lam_s)
            for j in range(n):
                g_u0[b, j] = w[j]
            for i in range(q):
                k = sel[i]
                if k < m:
                    g_h[b, k] = nu[i]
                    for j in range(n):
                        g_G[b, k, j] = -lam_s[i] * w[j] - nu[i] * xb[j]


def backward(
    problem: Problem, solution: Solution, grad_u: np.ndarray, weight: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gradients ``(∂L/∂u_nom (B, n), ∂L/∂G (B, m, n), ∂L/∂h (B, m))`` for ``grad_u = ∂L/∂u (B, n)``."""
    p, s = problem, solution
    B, m, n = p.G.shape
    g_u0 = np.empty((B, n))
    g_G = np.zeros((B, m, n))
    g_h = np.zeros((B, m))
    launch(
        _backward_batch,
        B,
        np.ascontiguousarray(grad_u),
        p.u0,
        p.G,
        p.h,
        p.lb,
        p.ub,
        float(weight),
        s.x,
        s.lam,
        s.relaxed,
        s.hard,
        g_u0,
        g_G,
        g_h,
    )
    return g_u0, g_G, g_h


def active_mask(problem: Problem, solution: Solution, weight: float) -> np.ndarray:
    """``(B, m)`` bool: rows of ``G`` that are strongly active (the rows the gradient may use)."""
    p, s = problem, solution
    out = np.empty(p.h.shape, dtype=np.bool_)
    launch(_active_batch, p.h.shape[0], p.u0, p.G, p.h, p.lb, p.ub, float(weight), s.x, s.lam, s.relaxed, s.hard, out)
    return out
