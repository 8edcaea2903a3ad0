"""``solve_qp``: the batched, differentiable projection QP of the CVaR-BF-QP safety layer."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from . import active_set, implicit, piqp_backend
from ._problem import Problem, Solution, validate

RELAX_WEIGHT = 1e6
_BACKENDS = {"active_set": active_set.solve, "piqp": piqp_backend.solve}


@dataclass(frozen=True)
class QPInfo:
    """Per-element diagnostics of a ``solve_qp`` call (CPU tensors, not differentiable).

    infeasible (B,) bool: the QP was infeasible and the relaxation was solved.
    slack (B,): the shared slack ``t*`` added to every barrier row (0 where feasible).
    active (B, m) bool: rows of ``G`` that are tight with a clearly positive multiplier.
    multipliers (B, m): multipliers of the rows of ``G`` (of the relaxed problem where infeasible;
        those scale with ``relax_weight``).
    violation (B,): max violation of the original constraints ``G u ≤ h``, ``lb ≤ u ≤ ub`` by the
        returned ``u`` (≈ ``slack`` on infeasible elements, ≈ 0 elsewhere).
    iterations (B,) int64: active-set changes (``active_set``) or interior-point iterations (``piqp``).
    """

    infeasible: Tensor
    slack: Tensor
    active: Tensor
    multipliers: Tensor
    violation: Tensor
    iterations: Tensor


class _QPFunction(torch.autograd.Function):
    """Wraps an already computed solution so that autograd can differentiate it implicitly.

    The solve happens outside (so inference-mode rollouts share the code path without autograd);
    ``forward`` only records what ``backward`` needs.
    """

    @staticmethod
    def forward(ctx, u_nom, G, h, problem: Problem, solution: Solution, weight: float):  # noqa: ARG004
        ctx.problem, ctx.solution, ctx.weight = problem, solution, weight
        return _output(solution, u_nom)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_u):
        grad = grad_u.detach().to(device="cpu", dtype=torch.float64).numpy()
        g_u0, g_G, g_h = implicit.backward(ctx.problem, ctx.solution, grad, ctx.weight)
        like = {"device": grad_u.device, "dtype": grad_u.dtype}
        return (
            torch.from_numpy(g_u0).to(**like) if ctx.needs_input_grad[0] else None,
            torch.from_numpy(g_G).to(**like) if ctx.needs_input_grad[1] else None,
            torch.from_numpy(g_h).to(**like) if ctx.needs_input_grad[2] else None,
            None,
            None,
            None,
        )


def _output(solution: Solution, like: Tensor) -> Tensor:
    """The controls ``u (B, n)`` as a fresh tensor in the dtype and on the device of ``like``."""
    n = like.shape[1]
    return torch.from_numpy(solution.x[:, :n].copy()).to(device=like.device, dtype=like.dtype)


def _info(p: Problem, s: Solution, weight: float) -> QPInfo:
    n, m = p.u0.shape[1], p.G.shape[1]
    u = s.x[:, :n]
    viol = np.zeros(u.shape[0])
    if m:
        viol = np.maximum(viol, (np.einsum("bmn,bn->bm", p.G, u) - p.h).max(axis=1))
    viol = np.maximum(viol, np.max(np.maximum(p.lb - u, u - p.ub), axis=1))
    mult = s.lam[:, :m]
    return QPInfo(
        infeasible=torch.from_numpy(s.relaxed.astype(bool)),
        slack=torch.from_numpy(s.x[:, n].copy()),
        active=torch.from_numpy(implicit.active_mask(p, s, weight)),
        multipliers=torch.from_numpy(mult.copy()),
        violation=torch.from_numpy(viol),
        iterations=torch.from_numpy(s.iterations),
    )


def solve_qp(
    u_nom: Tensor,
    G: Tensor,
    h: Tensor,
    lb: Tensor | None = None,
    ub: Tensor | None = None,
    solver: str = "active_set",
    return_info: bool = False,
    hard_rows: int = 0,
    relax_weight: float = RELAX_WEIGHT,
) -> Tensor | tuple[Tensor, QPInfo]:
    """Project nominal controls onto polyhedra: per batch element

        min_u ½‖u − u_nom‖²   s.t.   G u ≤ h,   lb ≤ u ≤ ub.

    Args:
        u_nom: ``(B, n)`` nominal controls.
        G: ``(B, m, n)`` constraint rows; rows with ``G = 0, h > 0`` are padding and never bind.
        h: ``(B, m)`` right-hand sides.
        lb, ub: ``(B, n)`` or ``(n,)`` box bounds, ``±inf`` entries (or ``None``) for unbounded.
        solver: ``"active_set"`` (exact, compiled, default) or ``"piqp"`` (interior point, reference).
        return_info: also return a ``QPInfo``.
        hard_rows: the first ``hard_rows`` rows of ``G`` are hard (e.g. an input polygon, feasible
            with the box); the others are barrier rows that may be relaxed.
        relax_weight: weight of the slack in the one-shot relaxed problem (see below).

    Returns:
        ``u (B, n)`` in the dtype and on the device of ``u_nom`` (solved in float64 on the CPU),
        and the ``QPInfo`` when ``return_info``.

    Infeasible elements (flagged in ``info.infeasible``) get the solution of the *shared-slack
    relaxation*: first the smallest ``t* ≥ 0`` such that ``G_soft u ≤ h_soft + t*`` is feasible
    together with the hard rows and the box (every barrier condition is weakened by the same amount),
    then among those controls the one closest to ``u_nom``. ``piqp`` solves the two phases exactly
    (an LP, then the QP with ``h_soft + t*``); ``active_set`` solves the one-shot problem
    ``min ½‖u − u_nom‖² + ½(t + relax_weight)²`` over ``G_soft u − t ≤ h_soft``, hard rows, box,
    ``t ≥ 0``, which equals the two-phase solution once ``relax_weight`` exceeds a problem-dependent
    threshold (exact penalty; the default 1e6 is far above it for controls and rows of order 1).
    Should the hard rows conflict with the box, they are relaxed as well (the box stays hard).

    Gradients (``torch.autograd``) flow to ``u_nom``, ``G`` and ``h`` (``lb``, ``ub`` are
    constants) by implicit differentiation of the KKT conditions on the active set, per batch
    element: see ``safety.qp.implicit`` for the formulas and the degenerate cases — weakly active
    rows count as inactive, active box bounds fix their coordinate, and of more than ``n``
    (linearly dependent) active rows a linearly independent subset of those with the largest
    positive multipliers is used. Infeasible elements are differentiated as the one-shot relaxed
    problem (finite; where its active set is a vertex in ``(u, t)``, ``∂u/∂u_nom = 0``). Works under
    ``torch.no_grad()`` and ``torch.inference_mode()``; forward and backward are free of NaN/inf.

    Raises:
        ValueError / TypeError: invalid arguments (shapes, dtypes, NaN/inf, lb > ub, solver name,
            hard_rows). RuntimeError: a genuine solver failure (iteration limit, numerics).
    """
    problem = validate(u_nom, G, h, lb, ub, solver, hard_rows)
    weight = float(relax_weight)
    if not np.isfinite(weight) or weight <= 0.0:
        raise ValueError(f"relax_weight must be a positive finite float, got {relax_weight!r}")
    solution = _BACKENDS[solver](problem, weight)
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in (u_nom, G, h))
    if needs_grad:
        u = _QPFunction.apply(u_nom, G, h, problem, solution, weight)
    else:
        u = _output(solution, u_nom)
    return (u, _info(problem, solution, weight)) if return_info else u
