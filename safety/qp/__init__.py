"""Batched differentiable projection QP: ``min ½‖u − u_nom‖² s.t. G u ≤ h, lb ≤ u ≤ ub``."""

from ._problem import SOLVERS
from .layer import RELAX_WEIGHT, QPInfo, solve_qp

__all__ = ["RELAX_WEIGHT", "SOLVERS", "QPInfo", "solve_qp"]
