"""What every actor with a safety QP inside shares: the layer, PPO's Gaussian around it, executed controls.

An actor here is an rsl-rl ``MLPModel`` whose network emits raw *heads* -- the nominal control
plus the QP's per-obstacle parameters, ``(N, head_dim(K))`` -- which a subclass squashes and
passes through the safety filter of :mod:`marl_crowd.safety` (:meth:`SafetyLayerActor.heads_to_layer`).
Two ways to put PPO's Gaussian around it (docs/design.md, "Training through the layer"):

* ``mode="through_layer"``: the Gaussian is over the control, centred on the QP's output
  ``u_bar``; the executed control is the sample projected by the same constraints
  (:meth:`SafetyLayerActor.controls`). PPO's log-probabilities are functions of ``u_bar``, so its
  loss differentiates through the QP (implicit gradients) into every head.
* ``mode="latent"``: the Gaussian is over the raw heads; the QP maps a sample to the executed
  control, outside autograd.

Subclasses: :class:`~marl_crowd.policies.actors.cvar_barrier.CVaRBarrierActor` (the proposed actor, CVaR-BF-QP),
:class:`~marl_crowd.policies.actors.barriernet.BarrierNetActor` (deterministic CBF-QP with learned gains).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from rsl_rl.models import MLPModel
from rsl_rl.modules import MLP
from tensordict import TensorDict
from torch import Tensor

from marl_crowd.policies.actors.features import RelativeFeatures
from marl_crowd.policies.observation import ObservationLayout, RobotObservation, split_observation
from marl_crowd.policies.obstacle_motion import ROBOT_GMM_STDS, filter_observation, obstacle_gmm
from marl_crowd.policies.robot_models import VELOCITY_MODELS, RobotLimits, robot_model_class
from marl_crowd.safety import CVaRBarrierFilter
from marl_crowd.safety.filter import FilterConfig, FilterInfo
from marl_crowd.safety.gmm import PAPER_GMM_LATERAL_RATIO, PAPER_GMM_STDS, PAPER_GMM_WEIGHTS
from marl_crowd.safety.qp import solve_qp

MODES = ("through_layer", "latent")


@dataclass
class LayerOutput:
    """One pass of the heads through the safety layer (N robots, K obstacle slots)."""

    u_nom: Tensor  # (N, 2)
    beta: Tensor  # (N, K); NaN where the layer has no risk level (a deterministic CBF-QP)
    delta_r: Tensor  # (N, K) m
    u_safe: Tensor  # (N, 2)
    info: FilterInfo
    alpha: Tensor | None = None  # (N, K) 1/s learned class-K gains; None: the filter's fixed alpha


class SafetyLayerActor(RelativeFeatures, MLPModel):
    """rsl-rl actor with a safety QP inside; ``output_dim`` is 2 (through_layer) or ``head_dim(K)`` (latent).

    Subclasses set ``risk`` (the filter's :class:`~marl_crowd.safety.filter.FilterConfig` risk, which the actor
    fixes) and implement :meth:`head_dim` and :meth:`heads_to_layer`.
    """

    risk = "cvar"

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
        robot_gmm: tuple | list | None = None,
        geometry_group: str = "policy",
        relative_features: bool = True,
        heading_features: bool = False,
        **mlp_kwargs,
    ) -> None:
        name = type(self).__name__
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if layout.get("frame") != "world":
            raise ValueError(f"{name} needs world-frame observations (observation_frame='world')")
        filter_cfg = dict(filter_cfg or {})
        if filter_cfg.setdefault("risk", self.risk) != self.risk:
            raise ValueError(f"{name} uses filter_cfg risk={self.risk!r}, got {filter_cfg['risk']!r}")
        k = layout["num_obstacles"]
        self.layout, self.relative_features, self.heading_features = dict(layout), relative_features, heading_features
        expected = 2 if mode == "through_layer" else self.head_dim(k)
        if output_dim != expected:
            raise ValueError(
                f"{name} with mode={mode!r} and K={k} obstacles needs output_dim={expected} (the env's "
                f"num_actions), got {output_dim}"
            )
        super().__init__(obs, obs_groups, obs_set, output_dim, **mlp_kwargs)
        self.mode, self.num_obstacles = mode, k
        model_class = robot_model_class(layout["robot_model"])
        if model_class.velocity_model != model_class.name:
            raise ValueError(
                f"{name} solves its safety layer in the robot's own control, a velocity: it drives the robot "
                f"models {VELOCITY_MODELS}, not {model_class.name!r} (drive that one with a registered "
                "controller such as cbf_qp or cvar_bf_qp)"
            )
        self.filter = CVaRBarrierFilter(FilterConfig(robot_model=layout["robot_model"], **filter_cfg))
        cfg = self.filter.config
        ObservationLayout.from_dict(layout).check_segment_origin(cfg.robot_model, cfg.lookahead)
        self.gmm_params = (tuple(gmm_weights), tuple(gmm_stds), gmm_lateral_ratio)
        # (weights, stds, lateral_ratio) of the layout's robot slots; None: the default robot GMM
        self.robot_gmm_params = (
            tuple(robot_gmm) if robot_gmm else (PAPER_GMM_WEIGHTS, ROBOT_GMM_STDS, PAPER_GMM_LATERAL_RATIO)
        )
        self.geometry_group = geometry_group
        model = model_class(RobotLimits(model_class.name, cfg.robot_radius, cfg.v_max, cfg.omega_max, cfg.lookahead))
        limits = list(model.action_bounds()[1])
        self.register_buffer("control_limits", torch.tensor(limits))
        if mode == "through_layer":  # the MLP emits the heads; the distribution sits on the QP's output
            hidden = mlp_kwargs.get("hidden_dims", (256, 256, 256))
            self.mlp = MLP(self._get_latent_dim(), self.head_dim(k), hidden, mlp_kwargs.get("activation", "elu"))
        self._last: tuple[RobotObservation, LayerOutput | None] | None = None

    # -- the layer (subclasses) ----------------------------------------------------------------

    def head_dim(self, num_obstacles: int) -> int:
        """Raw heads per robot for K = ``num_obstacles`` slots (2 for u_nom plus the QP's parameters)."""
        raise NotImplementedError

    def heads_to_layer(self, heads: Tensor, parts: RobotObservation) -> LayerOutput:
        """Squash raw heads ``(N, head_dim(K))`` into the QP's inputs and solve it."""
        raise NotImplementedError

    # -- helpers for heads_to_layer --------------------------------------------------------------

    def nominal_control(self, heads: Tensor) -> Tensor:
        """``u_nom = limits * tanh(heads[:, :2])`` (N, 2): m/s, or m/s and rad/s for the unicycle."""
        return self.control_limits * torch.tanh(heads[:, :2])

    def solve_layer(
        self,
        parts: RobotObservation,
        u_nom: Tensor,
        beta: Tensor | None = None,
        delta_r: Tensor | None = None,
        alpha: Tensor | None = None,
    ) -> tuple[Tensor, FilterInfo]:
        """The filter on the observed obstacles with the GMM of their constant-velocity prediction,
        and on the observed segment points (deterministic rows, the filter's fixed gain) if any."""
        gmm = obstacle_gmm(parts, self.gmm_params, self.robot_gmm_params)
        return filter_observation(self.filter, parts, gmm, u_nom, beta, delta_r, alpha)

    def _parts(self, obs: TensorDict) -> RobotObservation:
        return split_observation(obs[self.geometry_group], self.layout)

    # -- rsl-rl model interface ---------------------------------------------------------------

    def forward(
        self, obs: TensorDict, masks: Tensor | None = None, hidden_state=None, stochastic_output: bool = False
    ) -> Tensor:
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
        obstacles; NaN without a risk level), ``delta_r`` (mean over active obstacles), ``observed``,
        and with learned gains ``alpha`` (mean over active obstacles, 1/s).
        """
        if self._last is None:
            raise RuntimeError("controls() needs a forward pass on the same observations first")
        parts, layer = self._last
        if self.mode == "latent":
            layer = self.heads_to_layer(actions, parts)
            self._last = (parts, layer)
            executed, infeasible = layer.u_safe, layer.info.qp.infeasible
        else:
            assert layer is not None  # through_layer: forward() stores the layer's output, never None
            info = layer.info
            executed, qp = solve_qp(
                actions,
                info.G,
                info.h,
                info.lb,
                info.ub,
                solver=self.filter.config.solver,
                return_info=True,
                hard_rows=info.hard_rows,
                always_hard_rows=info.always_hard_rows,
            )
            infeasible = qp.infeasible | info.qp.infeasible
        active = parts.obstacle_mask.to(layer.beta.dtype)
        count = active.sum(1).clamp_min(1.0)
        stats = {
            "infeasible": infeasible.to(executed.dtype),
            "beta": (layer.beta * active).sum(1),
            "delta_r": (layer.delta_r * active).sum(1) / count,
            "observed": active.amax(1),
        }
        if layer.alpha is not None:
            stats["alpha"] = (layer.alpha * active).sum(1) / count
        return executed, stats

    def deterministic_controls(self, obs: TensorDict) -> Tensor:
        """The controls the policy executes without exploration noise (evaluation, export)."""
        mean = self.forward(obs)
        return mean if self.mode == "through_layer" else self.controls(mean)[0]
