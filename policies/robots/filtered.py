"""The optimisation baselines: a goal-seeking nominal control through a fixed-parameter safety QP.

* ``cvar_bf_qp`` -- the CVaR-BF-QP with a fixed risk level (``beta`` split uniformly over the
  observed obstacles) and safety margin ``delta_r``;
* ``cbf_qp`` -- the deterministic CBF-QP (sigma = 0, the obstacles' mean velocities).

Like every robot policy they read only the observation (layout as data).
"""

from __future__ import annotations

import torch
from torch import Tensor

from policies.actors.observation_parts import split_observation
from policies.robots.goal_seeking import GoalSeeking
from policies.safety_pass import SafetyPass
from safety import CVaRBarrierFilter, constant_velocity_gmm
from safety.filter import FilterConfig


class FilteredGoalSeeking:
    """``GoalSeeking`` nominal control projected by a CVaR-BF-QP (``risk="cvar"``) or CBF-QP."""

    def __init__(self, layout: dict, risk: str = "cvar", beta: float = 0.1, delta_r: float = 0.0,
                 v_max: float = 1.5, omega_max: float = 1.5, robot_radius: float = 0.3, alpha: float = 1.0,
                 gmm_weights=(0.6, 0.2, 0.2), gmm_stds=(0.1, 0.2, 0.2), gmm_lateral_ratio: float = 0.3) -> None:
        if not 0 < beta < 1:
            raise ValueError(f"beta must be in (0, 1), got {beta}")
        if delta_r < 0:
            raise ValueError(f"delta_r must be >= 0 metres, got {delta_r}")
        self.layout, self.beta, self.delta_r = layout, beta, delta_r
        self.nominal = GoalSeeking(layout, v_max=v_max, omega_max=omega_max)
        self.filter = CVaRBarrierFilter(FilterConfig(robot_model=layout["robot_model"], robot_radius=robot_radius,
                                                     alpha=alpha, v_max=v_max, omega_max=omega_max, beta_max=beta,
                                                     risk=risk))
        self.gmm = (tuple(gmm_weights), tuple(gmm_stds), gmm_lateral_ratio)
        self.safety_layer: SafetyPass | None = None

    @torch.inference_mode()
    def __call__(self, observations: Tensor) -> Tensor:
        parts = split_observation(observations, self.layout)
        u_nom = self.nominal(observations)
        k = parts.obstacle_mask.shape[1]
        observed = parts.obstacle_mask.sum(1, keepdim=True).clamp_min(1)
        beta = (self.beta / observed).expand(-1, k).to(u_nom.dtype)  # uniform over the observed obstacles
        delta_r = torch.full_like(beta, self.delta_r)
        gmm = constant_velocity_gmm(parts.obstacle_vel, *self.gmm)
        u_safe, info = self.filter(parts.state, parts.obstacle_pos, parts.obstacle_radius, parts.obstacle_mask, gmm,
                                   u_nom, beta, delta_r)
        if self.filter.config.risk == "deterministic":  # a CBF-QP has no risk level to report
            beta = torch.full_like(beta, float("nan"))
        self.safety_layer = SafetyPass(u_nom, beta, delta_r, u_safe, info.qp.infeasible,
                                       parts.obstacle_mask.any(1))
        return u_safe
