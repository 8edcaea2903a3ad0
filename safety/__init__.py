"""The differentiable CVaR barrier-function QP safety layer: pure batched torch math.

GMM obstacle-velocity prediction (``gmm``), lower-tail CVaR (``cvar``), barrier rows ``G u <= h``
and input sets (``barrier``), the projection QP (``qp``) and the filter that ties them (``filter``).
"""

from .barrier import (
    barrier_gradient,
    barrier_value,
    box_input_bounds,
    cbf_barrier_rows,
    check_risk_parameters,
    control_point,
    cvar_barrier_rows,
    lie_derivative,
    polygon_input_rows,
    static_barrier_rows,
)
from .cvar import cvar_coefficient, gaussian_cvar, mixture_cvar, sampled_cvar
from .filter import CVaRBarrierFilter, FilterConfig, FilterInfo
from .gmm import GaussianMixture, constant_velocity_gmm
from .qp import QPInfo, solve_qp

__all__ = [
    "CVaRBarrierFilter",
    "FilterConfig",
    "FilterInfo",
    "GaussianMixture",
    "QPInfo",
    "barrier_gradient",
    "barrier_value",
    "box_input_bounds",
    "cbf_barrier_rows",
    "check_risk_parameters",
    "constant_velocity_gmm",
    "control_point",
    "cvar_barrier_rows",
    "cvar_coefficient",
    "gaussian_cvar",
    "lie_derivative",
    "mixture_cvar",
    "polygon_input_rows",
    "sampled_cvar",
    "solve_qp",
    "static_barrier_rows",
]
