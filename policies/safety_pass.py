"""What a robot's safety layer did at its last call, for logs, evaluation and the viewer."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor


@dataclass
class SafetyPass:
    """What a safety layer did at the last call (N robots, K slots), for logs and the viewer:
    ``u_nom``, ``u_safe`` (N, 2); ``beta``, ``delta_r`` (N, K) per obstacle slot; ``infeasible``
    (N,) bool; ``observed`` (N, K) bool, the slots that held an obstacle (what the evaluation
    averages over)."""

    u_nom: Tensor
    beta: Tensor
    delta_r: Tensor
    u_safe: Tensor
    infeasible: Tensor
    observed: Tensor
