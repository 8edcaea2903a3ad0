"""BarrierNet (Xiao et al. 2023, IEEE T-RO): the nominal control and the CBF's class-K gains are
network heads, the layer a differentiable deterministic CBF-QP.

The heads are ``u_nom`` and one gain logit ``l_i`` per obstacle slot; the gains are

    alpha_i = gain_min + (gain_max - gain_min) sigmoid(l_i)   in (gain_min, gain_max) 1/s

(their code: ``4 sigmoid(.)``, in (0, 4); here floored at ``gain_min`` = 0.1 /s so a gain never
underflows to 0, and ``sigmoid(0)`` gives about the fixed layer's alpha = 2). The QP is the
CBF-QP of :mod:`marl_crowd.safety` (``risk="deterministic"``: ``sigma = 0``, one row per obstacle with the
GMM's mixture-mean velocity, margin ``Delta R = 0``) with ``alpha_i`` in place of the fixed gain:

    u_bar = argmin ½||u - u_nom||²  s.t.  L_g h_i u - grad_i^T v_i + alpha_i h_i >= 0,  u in U.

It is the proposed actor without CVaR and without Delta R, so it shares that actor's machinery
(:class:`~marl_crowd.policies.actors.safety_layer.SafetyLayerActor`): PPO's Gaussian over ``u_bar``
(``through_layer``), its loss differentiated through the QP (implicit gradients) into both heads.

What it reports (:class:`~marl_crowd.policies.safety_pass.SafetyPass`, the evaluation's columns): ``beta`` is
NaN (a CBF-QP has no risk level, as for the ``cbf_qp`` baseline; the mean-beta column reads nan),
``delta_r`` is 0 m (its margin), the infeasibility rate is the CBF-QP's. The learned gains are in
:attr:`LayerOutput.alpha` and in the training logs (``/safety/alpha``, mean over observed slots).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor

from marl_crowd.policies.actors.safety_layer import LayerOutput, SafetyLayerActor
from marl_crowd.policies.observation import RobotObservation

#: Range (1/s) of the learned class-K gains: BarrierNet's code's 4 sigmoid(.), floored at 0.1.
GAIN_MIN, GAIN_MAX = 0.1, 4.0


class BarrierNetActor(SafetyLayerActor):
    """rsl-rl actor: MLP heads (u_nom, alpha_1..alpha_K) -> CBF-QP; ``output_dim`` 2 (through_layer)
    or 2 + K (latent)."""

    risk = "deterministic"

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        layout: dict,
        gain_min: float = GAIN_MIN,
        gain_max: float = GAIN_MAX,
        **kwargs,
    ) -> None:
        if not 0 < gain_min < gain_max:
            raise ValueError(
                f"the class-K gain range needs 0 < gain_min < gain_max (1/s), got "
                f"gain_min={gain_min!r}, gain_max={gain_max!r}"
            )
        super().__init__(obs, obs_groups, obs_set, output_dim, layout, **kwargs)
        self.gain_min, self.gain_max = gain_min, gain_max

    def head_dim(self, num_obstacles: int) -> int:
        """u_nom (2), then one gain logit per slot: 2 + K."""
        return 2 + num_obstacles

    def gains(self, heads: Tensor) -> Tensor:
        """Class-K gains (N, K) 1/s in (gain_min, gain_max) from raw heads (N, 2 + K)."""
        return self.gain_min + (self.gain_max - self.gain_min) * torch.sigmoid(heads[:, 2:])

    def heads_to_layer(self, heads: Tensor, parts: RobotObservation) -> LayerOutput:
        """Squash raw heads (N, 2 + K) into (u_nom, alpha) and solve the CBF-QP."""
        u_nom, no_risk_level, delta_r, alpha = self.layer_parameters(heads, parts)
        u_safe, info = self.solve_layer(parts, u_nom, alpha=alpha)
        return LayerOutput(u_nom, no_risk_level, delta_r, u_safe, info, alpha=alpha)

    def layer_parameters(self, heads: Tensor, parts: RobotObservation) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The QP's inputs from raw heads (N, 2 + K): ``u_nom (N, 2)``, ``beta (N, K)`` NaN (no risk
        level), ``delta_r (N, K)`` 0 m and the gains ``alpha (N, K)`` 1/s; what an ONNX export emits."""
        alpha = self.gains(heads)
        return self.nominal_control(heads), torch.full_like(alpha, float("nan")), torch.zeros_like(alpha), alpha
