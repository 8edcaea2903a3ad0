"""Active-set polishing of interior-point solutions (as OSQP does), so that ``piqp`` is exact.

An interior-point solution is only accurate to its tolerance, and much less on ill-conditioned
vertices or on the relaxed problem, whose feasible set is often a single point. From its
strongly active rows (``marl_crowd.safety.qp.implicit.select_active``) the equality-constrained projection
``x = argmin ½‖x − x0‖²  s.t.  a_k·x = b_k (k ∈ S)`` is solved exactly; it replaces the
interior-point solution only if it passes the KKT test — every row satisfied, every multiplier
non-negative — which proves it optimal. At a vertex of the relaxed problem it also removes the
rounding that the far-off target ``(u0, −weight)`` leaves in the solvers' iterates.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ._parallel import launch
from ._problem import Problem, Solution
from ._rows import back_solve, bounds_of, forward_solve_transposed, residual, row, row_count
from .implicit import select_active

# Tightness tolerances tried in turn to guess the active set: strict first (a loose one may take a
# nearly tight inactive row), then looser for ill-conditioned vertices; the KKT test decides.
SELECT_TIGHT_TOLS = (1e-7, 1e-5, 1e-3)
CHECK_TOL = 1e-9  # KKT test: row violation / ‖a‖ and −λ‖a‖ allowed, relative to the problem's scale


@njit(cache=True)
def polish_one(u0, G, h, lb, ub, weight, x, lam, rel, hard, order, score, sel, Q, R, V):
    """Polish one solution ``x (n + 1)``, ``lam (m + 2n + 1)`` in place; return whether accepted."""
    m, n = G.shape
    nx = n + rel
    w, x0, bs, c, qx0, mu = V[0], V[1], V[2], V[3], V[4], V[5]
    for j in range(nx):
        x0[j] = u0[j] if j < n else -weight
    for tight_tol in SELECT_TIGHT_TOLS:
        q = select_active(u0, G, h, lb, ub, hard, rel, weight, x, lam, tight_tol, Q, R, sel, order, score, w)
        for i in range(q):
            bs[i] = row(sel[i], G, h, lb, ub, hard, rel, w)
        forward_solve_transposed(R, q, bs, c)  # Qᵀ x = R⁻ᵀ b_S on the active rows
        for i in range(q):
            s = 0.0
            for j in range(nx):
                s += Q[j, i] * x0[j]
            qx0[i] = s - c[i]
        for j in range(nx):  # x = x0 − Q (Qᵀ x0 − c) = (I − Q Qᵀ) x0 + Q c
            s = x0[j] if q < nx else 0.0  # at a vertex x = Q c: x0 (far off when relaxed) drops out
            for i in range(q):
                s -= Q[j, i] * (qx0[i] if q < nx else -c[i])
            w[j] = s
        back_solve(R, q, qx0, mu)  # multipliers: x0 − x = N μ
        scale = 1.0
        for j in range(nx):
            scale = max(scale, abs(w[j]), abs(x0[j] - w[j]))
        ok = True
        for i in range(q):
            _, nrm = residual(sel[i], G, h, lb, ub, hard, rel, w)
            ok = ok and mu[i] * nrm >= -CHECK_TOL * scale
        for k in range(row_count(m, n, rel)):
            res, nrm = residual(k, G, h, lb, ub, hard, rel, w)
            ok = ok and res <= CHECK_TOL * scale * max(nrm, 1.0)
        if ok:
            for j in range(nx):
                x[j] = w[j]
            for k in range(lam.shape[0]):
                lam[k] = 0.0
            for i in range(q):
                lam[sel[i]] = mu[i]
            return True
    return False


@njit(parallel=True, cache=True)
def _polish_batch(u0, G, h, lb, ub, weight, x, lam, relaxed, hard_used, todo, polished, chunks):
    B, m, n = G.shape
    for chunk in prange(chunks):
        order = np.empty(m + 2 * n + 1, dtype=np.int64)
        score = np.empty(m + 2 * n + 1)
        sel = np.empty(n + 1, dtype=np.int64)
        Q = np.empty((n + 1, n + 1))
        R = np.empty((n + 1, n + 2))
        V = np.empty((6, n + 1))
        for b in range(chunk * B // chunks, (chunk + 1) * B // chunks):
            polished[b] = False
            if todo[b]:
                lbb, ubb = bounds_of(lb, ub, b)
                polished[b] = polish_one(
                    u0[b],
                    G[b],
                    h[b],
                    lbb,
                    ubb,
                    weight,
                    x[b],
                    lam[b],
                    relaxed[b],
                    hard_used[b],
                    order,
                    score,
                    sel,
                    Q,
                    R,
                    V,
                )


def polish(problem: Problem, solution: Solution, weight: float, todo: np.ndarray) -> np.ndarray:
    """Polish the elements where ``todo (B,)`` in place; return ``(B,)`` bool, where accepted."""
    p, s = problem, solution
    B = p.h.shape[0]
    out = np.empty(B, dtype=np.bool_)
    launch(_polish_batch, B, p.u0, p.G, p.h, p.lb, p.ub, float(weight), s.x, s.lam, s.relaxed, s.hard, todo, out)
    return out
