"""Batched differentiable projection QP: ``min ½‖u − u_nom‖² s.t. G u ≤ h, lb ≤ u ≤ ub``."""

from ._problem import SOLVERS
from .layer import RELAX_WEIGHT, QPInfo, set_input_checks, solve_qp

__all__ = ["RELAX_WEIGHT", "SOLVERS", "QPInfo", "set_input_checks", "solve_qp"]
