"""The proposed actor: an MLP whose outputs (u_nom, beta_i, Delta R_i) feed the CVaR-BF-QP.

Two ways to put PPO's Gaussian around it (docs/design.md, "Training through the layer"):

* ``mode="through_layer"`` (default): the MLP heads give ``u_nom``, ``beta`` and ``delta_r``; the
  safety layer turns them into ``u_bar = QP(u_nom, beta, delta_r)``; the Gaussian is over the
  control, centred on ``u_bar``. The executed control is the sample projected by the same
  constraints (:meth:`CVaRBarrierActor.controls`). PPO's log-probabilities are functions of
  ``u_bar``, so its loss differentiates through the QP (implicit gradients) into all heads.
* ``mode="latent"`` (the paper's code): the Gaussian is over the unsquashed heads
  ``(u_nom, beta, delta_r)``; the QP maps a sample to the executed control, outside autograd.

Head squashing: ``u_nom = limits * tanh(.)``; ``beta = beta_min + (beta_max - K beta_min) *
softmax([l_1..l_K, 0])[:K]`` (so ``beta_i >= beta_min`` and ``sum beta_i < beta_max``);
``delta_r = delta_r_scale (R_r + R_o) sigmoid(.)``.

The actor is an rsl-rl ``MLPModel`` (constructed by rsl-rl's PPO from a config dict), so the
runner, storage, logging and checkpoints are rsl-rl's own; like the other models it appends
relative-position features to its input (:mod:`policies.actors.features`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from rsl_rl.models import MLPModel
from rsl_rl.modules import MLP
from tensordict import TensorDict
from torch import Tensor

from policies.actors.features import RelativeFeatures
from policies.observation import RobotObservation, split_observation
from safety import CVaRBarrierFilter, constant_velocity_gmm
from safety.filter import FilterConfig, FilterInfo
from safety.gmm import PAPER_GMM_LATERAL_RATIO, PAPER_GMM_STDS, PAPER_GMM_WEIGHTS
from safety.qp import solve_qp

MODES = ("through_layer", "latent")


@dataclass
class LayerOutput:
    """One pass of the heads through the safety layer (N robots, K obstacle slots)."""

    u_nom: Tensor  # (N, 2)
    beta: Tensor  # (N, K)
    delta_r: Tensor  # (N, K) m
    u_safe: Tensor  # (N, 2)
    info: FilterInfo


class CVaRBarrierActor(RelativeFeatures, MLPModel):
    """rsl-rl actor with the CVaR-BF-QP inside; ``output_dim`` is 2 (through_layer) or 2 + 2K (latent)."""

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        layout: dict,
        mode: str = "through_layer",
        filter_cfg: dict | None = None,
        gmm_weights: tuple[float, ...] = PAPER_GMM_WEIGHTS,
        gmm_stds: tuple[float, ...] = PAPER_GMM_STDS,
        gmm_lateral_ratio: float = PAPER_GMM_LATERAL_RATIO,
        beta_min: float = 1e-3,
        delta_r_scale: float = 1.5,
        geometry_group: str = "policy",
        relative_features: bool = True,
        heading_features: bool = False,
        **mlp_kwargs,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if layout.get("frame") != "world":
            raise ValueError("CVaRBarrierActor needs world-frame observations (observation_frame='world')")
        k = layout["num_obstacles"]
        self.layout, self.relative_features, self.heading_features = dict(layout), relative_features, heading_features
        expected = 2 if mode == "through_layer" else 2 + 2 * k
        if output_dim != expected:
            raise ValueError(f"mode={mode!r} with K={k} obstacles needs output_dim={expected} (the env's "
                             f"num_actions), got {output_dim}")
        super().__init__(obs, obs_groups, obs_set, output_dim, **mlp_kwargs)
        self.mode, self.num_obstacles = mode, k
        self.filter = CVaRBarrierFilter(FilterConfig(robot_model=layout["robot_model"], **(filter_cfg or {})))
        cfg = self.filter.config
        if not 0 < beta_min * k < cfg.beta_max:
            raise ValueError(f"beta_min must be in (0, beta_max / K) = (0, {cfg.beta_max / k}), got {beta_min}")
        if delta_r_scale < 0:
            raise ValueError(f"delta_r_scale must be >= 0, got {delta_r_scale}")
        self.gmm_params = (tuple(gmm_weights), tuple(gmm_stds), gmm_lateral_ratio)
        self.beta_min, self.delta_r_scale, self.geometry_group = beta_min, delta_r_scale, geometry_group
        limits = [cfg.v_max, cfg.v_max if layout["robot_model"] == "single_integrator" else cfg.omega_max]
        self.register_buffer("control_limits", torch.tensor(limits))
        if mode == "through_layer":  # the MLP emits the heads; the distribution sits on the QP's output
            hidden = mlp_kwargs.get("hidden_dims", (256, 256, 256))
            self.mlp = MLP(self._get_latent_dim(), 2 + 2 * k, hidden, mlp_kwargs.get("activation", "elu"))
        self._last: tuple[RobotObservation, LayerOutput | None] | None = None

    # -- the layer ---------------------------------------------------------------------------

    def heads_to_layer(self, heads: Tensor, parts: RobotObservation) -> LayerOutput:
        """Squash raw heads (N, 2 + 2K) into (u_nom, beta, delta_r) and solve the CVaR-BF-QP."""
        k, cfg = self.num_obstacles, self.filter.config
        u_nom = self.control_limits * torch.tanh(heads[:, :2])
        logits = torch.cat([heads[:, 2 : 2 + k], torch.zeros_like(heads[:, :1])], dim=1)
        beta = self.beta_min + (cfg.beta_max - k * self.beta_min) * torch.softmax(logits, dim=1)[:, :k]
        delta_r_max = self.delta_r_scale * (parts.radius.unsqueeze(1) + parts.obstacle_radius)
        delta_r = delta_r_max * torch.sigmoid(heads[:, 2 + k :])
        weights, stds, ratio = self.gmm_params
        gmm = constant_velocity_gmm(parts.obstacle_vel, weights, stds, ratio)
        # delta_r_max is per obstacle here, so the filter's own global bound is not used
        u_safe, info = self.filter(parts.state, parts.obstacle_pos, parts.obstacle_radius, parts.obstacle_mask, gmm,
                                   u_nom, beta, delta_r)
        return LayerOutput(u_nom, beta, delta_r, u_safe, info)

    def _parts(self, obs: TensorDict) -> RobotObservation:
        return split_observation(obs[self.geometry_group], self.layout)

    # -- rsl-rl model interface ---------------------------------------------------------------

    def forward(self, obs: TensorDict, masks: Tensor | None = None, hidden_state=None,
                stochastic_output: bool = False) -> Tensor:
        parts = self._parts(obs)
        raw = self.mlp(self.get_latent(obs, masks, hidden_state))
        if self.mode == "latent":
            self._last = (parts, None)
            if stochastic_output:
                self.distribution.update(raw)
                return self.distribution.sample()
            return raw
        layer = self.heads_to_layer(raw, parts)
        self._last = (parts, layer)
        if stochastic_output:
            self.distribution.update(layer.u_safe)
            return self.distribution.sample()
        return layer.u_safe

    # -- from actions to executed controls -----------------------------------------------------

    def controls(self, actions: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Executed controls (N, 2) for the actions of the latest forward pass, and safety stats.

        through_layer: the sampled control projected by the QP of that pass; latent: the sampled
        heads mapped through the QP. Stats: per-robot ``infeasible``, ``beta`` (sum over active
        obstacles), ``delta_r`` (mean over active obstacles).
        """
        if self._last is None:
            raise RuntimeError("controls() needs a forward pass on the same observations first")
        parts, layer = self._last
        if self.mode == "latent":
            layer = self.heads_to_layer(actions, parts)
            self._last = (parts, layer)
            executed, infeasible = layer.u_safe, layer.info.qp.infeasible
        else:
            info = layer.info
            executed, qp = solve_qp(actions, info.G, info.h, info.lb, info.ub, solver=self.filter.config.solver,
                                    return_info=True, hard_rows=info.hard_rows)
            infeasible = qp.infeasible | info.qp.infeasible
        active = parts.obstacle_mask.to(layer.beta.dtype)
        count = active.sum(1).clamp_min(1.0)
        stats = {"infeasible": infeasible.to(executed.dtype), "beta": (layer.beta * active).sum(1),
                 "delta_r": (layer.delta_r * active).sum(1) / count, "observed": active.amax(1)}
        return executed, stats

    def deterministic_controls(self, obs: TensorDict) -> Tensor:
        """The controls the policy executes without exploration noise (evaluation, export)."""
        mean = self.forward(obs)
        return mean if self.mode == "through_layer" else self.controls(mean)[0]
