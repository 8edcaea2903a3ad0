"""The proposed actor: an MLP whose outputs (u_nom, beta_i, Delta R_i) feed the CVaR-BF-QP.

Two ways to put PPO's Gaussian around it (:mod:`marl_crowd.policies.actors.safety_layer`, docs/design.md,
"Training through the layer"):

* ``mode="through_layer"`` (default): the MLP heads give ``u_nom``, ``beta`` and ``delta_r``; the
  safety layer turns them into ``u_bar = QP(u_nom, beta, delta_r)``; the Gaussian is over the
  control, centred on ``u_bar``. The executed control is the sample projected by the same
  constraints (:meth:`CVaRBarrierActor.controls`). PPO's log-probabilities are functions of
  ``u_bar``, so its loss differentiates through the QP (implicit gradients) into all heads.
* ``mode="latent"`` (the paper's code): the Gaussian is over the unsquashed heads
  ``(u_nom, beta, delta_r)``; the QP maps a sample to the executed control, outside autograd.

Head squashing: ``u_nom = limits * tanh(.)``; ``beta = beta_min + (beta_max - K beta_min) *
softmax([l_1..l_K, 0])[:K]`` (so ``beta_i >= beta_min`` and ``sum beta_i < beta_max``);
``delta_r = delta_r_scale (R_r + R_o) sigmoid(.)``. ``learned_parameters`` (:data:`LEARNED_PARAMETERS`)
keeps both heads (``"both"``, the method), or fixes one or both at the CVaR-BF-QP baseline's values
(beta = :data:`FIXED_BETA` split over the observed slots, Delta R = 0): the paper's implied ablations
"learned beta only", "learned Delta R only" and "u_nom only". With ``ignore_empty_slots`` (the attention
actor, :mod:`marl_crowd.policies.actors.attention`) empty slots are left out of the softmax and get
``beta = delta_r = 0``, so what an empty slot holds changes nothing.

The actor is an rsl-rl ``MLPModel`` (constructed by rsl-rl's PPO from a config dict), so the
runner, storage, logging and checkpoints are rsl-rl's own; like the other models it appends
relative-position features to its input (:mod:`marl_crowd.policies.actors.features`).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor

from marl_crowd.policies.actors.safety_layer import MODES, LayerOutput, SafetyLayerActor
from marl_crowd.policies.observation import RobotObservation
from marl_crowd.safety import CVaRBarrierFilter

# the names this module had before the shared machinery moved to safety_layer
__all__ = ["FIXED_BETA", "LEARNED_PARAMETERS", "MODES", "CVaRBarrierActor", "CVaRBarrierFilter", "LayerOutput"]

#: Which of the layer's risk parameters the policy sets; the others are fixed.
LEARNED_PARAMETERS = ("both", "beta", "delta_r", "none")
#: The fixed total risk level where beta is not learned: the CVaR-BF-QP baseline's (Table I).
FIXED_BETA = 0.1


class CVaRBarrierActor(SafetyLayerActor):
    """rsl-rl actor with the CVaR-BF-QP inside; ``output_dim`` is 2 (through_layer) or 2 + 2K (latent)."""

    risk = "cvar"
    ignore_empty_slots = False

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        layout: dict,
        beta_min: float = 1e-3,
        delta_r_scale: float = 1.5,
        learned_parameters: str = "both",
        **kwargs,
    ) -> None:
        super().__init__(obs, obs_groups, obs_set, output_dim, layout, **kwargs)
        if learned_parameters not in LEARNED_PARAMETERS:
            raise ValueError(f"learned_parameters must be one of {LEARNED_PARAMETERS}, got {learned_parameters!r}")
        self.learned_parameters = learned_parameters
        k, beta_max = self.num_obstacles, self.filter.config.beta_max
        if not 0 < beta_min * k < beta_max:
            raise ValueError(f"beta_min must be in (0, beta_max / K) = (0, {beta_max / k}), got {beta_min}")
        if delta_r_scale < 0:
            raise ValueError(f"delta_r_scale must be >= 0, got {delta_r_scale}")
        self.beta_min, self.delta_r_scale = beta_min, delta_r_scale

    def head_dim(self, num_obstacles: int) -> int:
        """u_nom (2), then one beta logit and one Delta R logit per slot: 2 + 2K."""
        return 2 + 2 * num_obstacles

    def heads_to_layer(self, heads: Tensor, parts: RobotObservation) -> LayerOutput:
        """Squash raw heads (N, 2 + 2K) into (u_nom, beta, delta_r) and solve the CVaR-BF-QP."""
        u_nom, beta, delta_r, _ = self.layer_parameters(heads, parts)
        # delta_r_max is per obstacle here, so the filter's own global bound is not used
        u_safe, info = self.solve_layer(parts, u_nom, beta, delta_r)
        return LayerOutput(u_nom, beta, delta_r, u_safe, info)

    def layer_parameters(self, heads: Tensor, parts: RobotObservation) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The QP's inputs from raw heads (N, 2 + 2K): ``u_nom (N, 2)``, ``beta (N, K)``, ``delta_r
        (N, K)`` m and ``alpha (N, K)`` 1/s (the filter's fixed gain); what an ONNX export emits."""
        k, beta_max = self.num_obstacles, self.filter.config.beta_max
        u_nom = self.nominal_control(heads)
        logits, delta_logits = heads[:, 2 : 2 + k], heads[:, 2 + k :]
        if self.ignore_empty_slots:
            logits = logits.masked_fill(~parts.obstacle_mask, float("-inf"))
        logits = torch.cat([logits, torch.zeros_like(heads[:, :1])], dim=1)
        beta = self.beta_min + (beta_max - k * self.beta_min) * torch.softmax(logits, dim=1)[:, :k]
        delta_r_max = self.delta_r_scale * (parts.radius.unsqueeze(1) + parts.obstacle_radius)
        delta_r = delta_r_max * torch.sigmoid(delta_logits)
        if self.learned_parameters in ("delta_r", "none"):  # beta fixed, split over the observed slots
            observed = parts.obstacle_mask.sum(1, keepdim=True).clamp_min(1)
            beta = (FIXED_BETA / observed).to(beta.dtype).expand_as(beta)
        if self.learned_parameters in ("beta", "none"):
            delta_r = torch.zeros_like(delta_r)
        if self.ignore_empty_slots:
            beta, delta_r = beta.masked_fill(~parts.obstacle_mask, 0.0), delta_r.masked_fill(~parts.obstacle_mask, 0.0)
        return u_nom, beta, delta_r, torch.full_like(beta, self.filter.config.alpha)
