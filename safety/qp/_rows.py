"""The implicit constraint rows of one QP and of its relaxation, shared by the numba kernels.

The kernels never build a constraint matrix: box bounds and the slack are rows addressed by index.
The variable is ``x = u (n)`` for the QP and ``x = (u, t) (n + 1)`` for the relaxed problem
(``relaxed = 1``), where ``t`` is one slack shared by all barrier (non-hard) rows. Row ``k``::

    0 <= k < m             G[k] · u  (− t if relaxed and k >= hard)  <=  h[k]
    m <= k < m + n         u[j] <= ub[j]        (j = k − m; never violated when ub[j] = inf)
    m + n <= k < m + 2n    −u[j] <= −lb[j]      (j = k − m − n)
    k = m + 2n             −t <= 0              (relaxed only)

The relaxed problem is ``min ½‖u − u0‖² + ½(t + weight)²`` over these rows: for a large enough
``weight`` its solution is the smallest shared slack ``t*`` and, among the controls that need no
more, the one closest to ``u0`` (see ``marl_crowd.safety.qp.layer``).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def row_count(m: int, n: int, relaxed: int) -> int:
    """Number of rows of the (relaxed) problem."""
    return m + 2 * n + relaxed


@njit(cache=True)
def row(k, G, h, lb, ub, hard, relaxed, out):
    """Write the normal ``a_k`` into ``out[:n + relaxed]`` and return the bound ``b_k``."""
    m, n = G.shape
    for j in range(n + relaxed):
        out[j] = 0.0
    if k < m:
        for j in range(n):
            out[j] = G[k, j]
        if relaxed and k >= hard:
            out[n] = -1.0
        return h[k]
    k -= m
    if k < n:
        out[k] = 1.0
        return ub[k]
    k -= n
    if k < n:
        out[k] = -1.0
        return -lb[k]
    out[n] = -1.0
    return 0.0


@njit(cache=True)
def residual(k, G, h, lb, ub, hard, relaxed, x):
    """Return ``(a_k · x − b_k, ‖a_k‖)`` without materialising the row."""
    m, n = G.shape
    if k < m:
        s = 0.0
        nn = 0.0
        for j in range(n):
            s += G[k, j] * x[j]
            nn += G[k, j] * G[k, j]
        if relaxed and k >= hard:
            s -= x[n]
            nn += 1.0
        return s - h[k], np.sqrt(nn)
    k -= m
    if k < n:
        return x[k] - ub[k], 1.0
    k -= n
    if k < n:
        return lb[k] - x[k], 1.0
    return -x[n], 1.0


@njit(cache=True)
def bounds_of(lb, ub, b):
    """Rows of the (possibly broadcast, ``(1, n)``) bound arrays for batch element ``b``."""
    i = np.int64(b)  # a prange index may be unsigned; mixing it with 0 would type as float
    return lb[i if lb.shape[0] > 1 else 0], ub[i if ub.shape[0] > 1 else 0]


@njit(cache=True)
def add_column(Q, R, q, v, nx):
    """Orthogonalise ``v`` against ``Q[:, :q]`` (two Gram–Schmidt passes, so that nearly
    dependent rows are judged correctly), storing the coefficients in ``R[:q, q]``; ``v`` is
    overwritten by the residual and its norm is returned. The caller decides whether to keep it
    (``Q[:, q] = v / norm``, ``R[q, q] = norm``)."""
    for i in range(q):
        R[i, q] = 0.0
    for _ in range(2):
        for i in range(q):
            c = 0.0
            for j in range(nx):
                c += Q[j, i] * v[j]
            R[i, q] += c
            for j in range(nx):
                v[j] -= c * Q[j, i]
    s = 0.0
    for j in range(nx):
        s += v[j] * v[j]
    return np.sqrt(s)


@njit(cache=True)
def back_solve(R, q, rhs, out):
    """``out[:q] = R[:q, :q]⁻¹ rhs[:q]`` for upper-triangular ``R``."""
    for i in range(q - 1, -1, -1):
        s = rhs[i]
        for j in range(i + 1, q):
            s -= R[i, j] * out[j]
        out[i] = s / R[i, i]


@njit(cache=True)
def forward_solve_transposed(R, q, rhs, out):
    """``out[:q] = R[:q, :q]⁻ᵀ rhs[:q]`` for upper-triangular ``R``."""
    for i in range(q):
        s = rhs[i]
        for j in range(i):
            s -= R[j, i] * out[j]
        out[i] = s / R[i, i]


@njit(cache=True)
def inverse_norms(G, hard, relaxed, out):
    """``out[k] = 1 / ‖a_k‖`` for the rows of ``G`` (1 for a zero row), computed once per solve."""
    m, n = G.shape
    for k in range(m):
        s = 1.0 if relaxed and k >= hard else 0.0
        for j in range(n):
            s += G[k, j] * G[k, j]
        out[k] = 1.0 / np.sqrt(s) if s > 0.0 else 1.0


@njit(cache=True)
def most_violated(G, h, lb, ub, hard, relaxed, x, inv_norm, skip, tol):
    """Index of the row with the largest distance ``(a_k·x − b_k)/‖a_k‖ > tol`` outside ``skip``,
    or −1. The hot loop of the solver, hence written out row kind by row kind."""
    m, n = G.shape
    best = -1
    worst = tol
    t = x[n] if relaxed else 0.0
    for k in range(m):
        if not skip[k]:
            s = -h[k]
            for j in range(n):
                s += G[k, j] * x[j]
            if relaxed and k >= hard:
                s -= t
            s *= inv_norm[k]
            if s > worst:
                worst = s
                best = k
    for j in range(n):
        if not skip[m + j] and x[j] - ub[j] > worst:
            worst = x[j] - ub[j]
            best = m + j
        if not skip[m + n + j] and lb[j] - x[j] > worst:
            worst = lb[j] - x[j]
            best = m + n + j
    if relaxed and not skip[m + 2 * n] and -t > worst:
        best = m + 2 * n
    return best
