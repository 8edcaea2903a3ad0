"""float32 arithmetic shared by the rules' numba twins, rounded as the torch versions round it.

A torch op with a Python scalar rounds the scalar to the tensor's dtype, so the twins take their
constants as float32 (:func:`float32s`) and compute in float32, in the torch version's order of
operations. torch's 2-norms and ``cdist`` (up to :data:`CDIST_DIRECT_MAX` points a side) compute
``sqrt(fma(y, y, x * x))``: so does :func:`norm`.
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from numba.core import types
from numba.core.extending import intrinsic
from torch import Tensor

from marl_crowd.policies.geometry import safe_speed

F32 = np.float32
EPS_SPEED, MOVING, INF = F32(1e-12), F32(1e-6), F32(np.inf)
#: shrink_huge's threshold in float32 (2^63 m/s)
SAFE_SPEED = F32(safe_speed(torch.float32))

#: torch's ``cdist`` switches to a matrix product (other rounding) above this many points per side.
CDIST_DIRECT_MAX = 25


def float32s(*values: float) -> np.ndarray:
    """A rule's constants as its twin takes them: float32, rounded as torch rounds a Python scalar."""
    return np.array(values, dtype=np.float32)


@intrinsic
def _fma(typingctx, a, b, c):
    """float32 a * b + c rounded once (what torch's vectorised 2-norm reduction computes)."""
    sig = types.float32(types.float32, types.float32, types.float32)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


@numba.njit(cache=True)
def norm(x, y):
    """The 2-norm of (x, y) as torch's ``norm(dim=-1)`` gives it."""
    return np.sqrt(_fma(y, y, x * x))


@numba.njit(cache=True)
def shrunk(x, y):
    """dynamics.shrink_huge: (x, y) divided down to ``SAFE_SPEED`` where its norm would overflow."""
    largest = max(abs(x), abs(y))
    if largest > SAFE_SPEED:
        excess = largest / SAFE_SPEED
        return x / excess, y / excess
    return x, y


@numba.njit(cache=True)
def saturated(x, y, limit):
    """dynamics.saturate_speed: (x, y) scaled down to at most ``limit`` m/s."""
    scale = min(limit / max(norm(x, y), EPS_SPEED), F32(1.0))
    return x * scale, y * scale


@numba.njit(cache=True)
def distance(positions, distances, w, i, j):
    """Centre distance agent i -> agent j of world w as torch's ``cdist`` gives it: ``distances``
    (B, R, N) when given (crowds above CDIST_DIRECT_MAX), else computed."""
    if distances.shape[2] > 0:
        return distances[w, i, j]
    return norm(positions[w, i, 0] - positions[w, j, 0], positions[w, i, 1] - positions[w, j, 1])


def robot_distances(positions: Tensor, num_robots: int) -> np.ndarray:
    """(B, R, N) metres robot -> agent from torch's ``cdist`` where it rounds otherwise than :func:`norm`
    (more than CDIST_DIRECT_MAX agents), else (B, R, 0): :func:`distance` computes them. ``positions``
    (B, N, 2) m, robots first."""
    if positions.shape[1] > CDIST_DIRECT_MAX:
        return torch.cdist(positions[:, :num_robots], positions).numpy()
    return np.zeros((positions.shape[0], num_robots, 0), dtype=np.float32)
