"""A post-hoc safety filter around any controller, and the optimisation baselines built with it.

:class:`SafetyFiltered` projects another controller's control through a fixed-parameter safety QP
-- the CVaR-BF-QP (``risk="cvar"``, risk level ``beta`` split uniformly over the observed
obstacles) or the deterministic CBF-QP (``"deterministic"``, sigma = 0, the obstacles' mean
velocities) -- with safety margin ``delta_r``. Around a policy it is the "+ SF" rows of the
paper's Table I (``"<name or policy.pt>+sf"``); around goal seeking it is the baselines

* ``cvar_bf_qp`` -- the CVaR-BF-QP over the goal-seeking nominal control;
* ``cbf_qp`` -- the CBF-QP over the goal-seeking nominal control;

both with ``nominal="p_control"`` for the paper code's P-control nominal instead
(:class:`~marl_crowd.policies.robots.p_control.PControl`).

Like every robot controller they read only the observation; where it holds nearest points on the
world's segments (``num_segment_points`` > 0), the filter keeps the robot clear of them too (one
deterministic row each, ``marl_crowd.safety.barrier.static_barrier_rows``, margin
``static_margin``). The safety layer's settings are
:class:`marl_crowd.safety.filter.FilterConfig`'s (its defaults are the only defaults): any of its fields
other than those the robot fixes (model, radius, speed limits, look-ahead) may be passed as an
option, e.g. ``alpha=2.0`` or ``solver="piqp"``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from marl_crowd.policies.observation import split_observation
from marl_crowd.policies.obstacle_motion import ROBOT_ROWS, filter_observation, obstacle_gmm, slot_alpha
from marl_crowd.policies.robot_models import VELOCITY_MODELS
from marl_crowd.policies.robots.base import Controller, ControllerContext, RobotController, bind_worlds
from marl_crowd.policies.robots.goal_seeking import GoalSeeking
from marl_crowd.policies.robots.p_control import PControl
from marl_crowd.policies.safety_pass import SafetyPass
from marl_crowd.safety import CVaRBarrierFilter
from marl_crowd.safety.filter import FilterConfig

#: FilterConfig fields the world's robot (and the controller: risk, beta_max) decides, those without
#: an ``option`` in their metadata; the others are options of the controller.
ROBOT_FIELDS = tuple(f.name for f in dataclasses.fields(FilterConfig) if "option" not in f.metadata)
FILTER_OPTIONS = tuple(f.name for f in dataclasses.fields(FilterConfig) if f.name not in ROBOT_FIELDS)
RISKS = ("cvar", "deterministic")


def robot_filter_config(
    context: ControllerContext,
    owner: str,
    own_options: tuple[str, ...],
    delta_r: float,
    filter_options: Mapping[str, Any],
    allowed: tuple[str, ...] = FILTER_OPTIONS,
    **fixed: Any,
) -> FilterConfig:
    """The :class:`FilterConfig` of a controller's safety layer: the robot's limits from
    ``context``, the controller's ``fixed`` fields (risk, beta_max) and the user's
    ``filter_options`` (only the FilterConfig fields ``allowed``; errors name ``owner`` and every
    allowed option, its ``own_options`` first). Checks the margin ``delta_r`` >= 0 m too."""
    # filter_options and fixed are Any: their fields and values are the user's, checked here (names)
    # and by FilterConfig.__post_init__ (values), not by the type checker
    if not delta_r >= 0:
        raise ValueError(f"delta_r must be >= 0 metres, got {delta_r!r}")
    unknown = sorted(set(filter_options) - set(allowed))
    if unknown:
        raise ValueError(f"unknown {owner} option(s) {unknown}; allowed: {', '.join(own_options + allowed)}")
    robot = context.robot
    if robot.model not in VELOCITY_MODELS:
        raise ValueError(
            f"{owner}: the safety filter computes the control of the robot models {VELOCITY_MODELS}; a "
            f"{robot.model} robot is filtered through a registered controller (cbf_qp, cvar_bf_qp, "
            "'<registered name>+sf'), which the registry tracks"
        )
    config = FilterConfig(
        robot_model=robot.model,
        robot_radius=robot.radius,
        v_max=robot.v_max,
        omega_max=robot.omega_max,
        lookahead=robot.lookahead,
        **fixed,
        **filter_options,
    )
    context.layout.check_segment_origin(config.robot_model, config.lookahead)
    return config


class SafetyFiltered(Controller):
    """``inner``'s control (the nominal) projected by a CVaR-BF-QP (``risk="cvar"``) or CBF-QP
    (``"deterministic"``); ``beta`` in (0, 1) is the total risk level, ``delta_r`` >= 0 m the margin;
    ``robot_rows`` how the other robots' rows are made (:data:`~marl_crowd.policies.obstacle_motion.ROBOT_ROWS`:
    around their observed velocity, or each robot its half of the pair's barrier). Its
    ``safety_pass`` describes the filter's work (``u_nom`` is ``inner``'s control)."""

    def __init__(
        self,
        inner: RobotController,
        context: ControllerContext,
        risk: str = "cvar",
        beta: float = 0.1,
        delta_r: float = 0.0,
        robot_rows: str = "predicted",
        **filter_options: object,
    ) -> None:
        if risk not in RISKS:
            raise ValueError(f"risk must be one of {RISKS}, got {risk!r}")
        if not 0 < beta < 1:
            raise ValueError(f"beta must be in (0, 1), got {beta!r}")
        if robot_rows not in ROBOT_ROWS:
            raise ValueError(f"robot_rows must be one of {ROBOT_ROWS}, got {robot_rows!r}")
        config = robot_filter_config(
            context,
            "safety-filter",
            ("risk", "beta", "delta_r", "robot_rows"),
            delta_r,
            filter_options,
            beta_max=beta,
            risk=risk,
        )
        self.robot_rows = robot_rows
        self.inner, self.layout, self.beta, self.delta_r, self.gmm = inner, context.layout, beta, delta_r, context.gmm
        self.robot_gmm = context.robot_gmm
        self.filter = CVaRBarrierFilter(config)
        self.safety_pass: SafetyPass | None = None

    @torch.inference_mode()
    def __call__(self, observations: Tensor) -> Tensor:
        """observations (N, D) -> controls (N, 2)."""
        parts = split_observation(observations, self.layout)
        u_nom = self.inner(observations).to(observations.dtype)
        observed = parts.obstacle_mask.sum(1, keepdim=True).clamp_min(1)
        # uniform over the observed obstacles; empty slots carry none (what the logs sum)
        beta = torch.where(parts.obstacle_mask, self.beta / observed, 0.0).to(u_nom.dtype)
        delta_r = torch.full_like(beta, self.delta_r)
        # pedestrians' GMM in the pedestrian slots, the robots' in the robot slots
        gmm = obstacle_gmm(parts, dataclasses.astuple(self.gmm), dataclasses.astuple(self.robot_gmm), self.robot_rows)
        alpha = slot_alpha(parts, self.filter.config.alpha, self.robot_rows)
        u_safe, info = filter_observation(self.filter, parts, gmm, u_nom, beta, delta_r, alpha)
        if self.filter.config.risk == "deterministic":  # a CBF-QP has no risk level to report
            beta = torch.full_like(beta, float("nan"))
        self.safety_pass = SafetyPass(u_nom, beta, delta_r, u_safe, info.qp.infeasible, parts.obstacle_mask.bool())
        return u_safe

    def reset(self, mask: Tensor) -> None:
        """The inner controller forgets what it must (the filter has no memory)."""
        self.inner.reset(mask)

    def bind(self, worlds: Sequence[Any]) -> None:
        """Pass the worlds on to a privileged inner controller (e.g. ``oracle+sf``)."""
        bind_worlds(self.inner, worlds)


class FilteredGoalSeeking(SafetyFiltered):
    """:class:`SafetyFiltered` over :class:`GoalSeeking` (turning gain ``heading_gain`` 1/s)."""

    def __init__(
        self,
        context: ControllerContext,
        risk: str = "cvar",
        beta: float = 0.1,
        delta_r: float = 0.0,
        heading_gain: float = 2.0,
        robot_rows: str = "predicted",
        **filter_options: object,
    ) -> None:
        super().__init__(
            GoalSeeking(context, heading_gain=heading_gain),
            context,
            risk=risk,
            beta=beta,
            delta_r=delta_r,
            robot_rows=robot_rows,
            **filter_options,
        )


NOMINALS = ("goal_seeking", "p_control")


def _baseline(context: ControllerContext, risk: str, nominal: str, options: dict) -> SafetyFiltered:
    # The nominal's own options (heading_gain; gain, dead_zone) go to it, the rest to the filter.
    if "risk" in options:
        raise ValueError("risk is not an option of cvar_bf_qp or cbf_qp: each has its own ('cvar', 'deterministic')")
    if nominal == "goal_seeking":
        return FilteredGoalSeeking(context, risk=risk, **options)
    if nominal == "p_control":
        own = {key: options.pop(key) for key in ("gain", "dead_zone") if key in options}
        return SafetyFiltered(PControl(context, **own), context, risk=risk, **options)
    raise ValueError(f"nominal must be one of {NOMINALS}, got {nominal!r}")


def cbf_qp(context: ControllerContext, nominal: str = "goal_seeking", **options: object) -> SafetyFiltered:
    """The deterministic CBF-QP over the goal-seeking (or the code's P-control) nominal."""
    if "beta" in options:
        raise ValueError("cbf_qp has no risk level: beta is an option of cvar_bf_qp")
    return _baseline(context, "deterministic", nominal, options)


def cvar_bf_qp(context: ControllerContext, nominal: str = "goal_seeking", **options: object) -> SafetyFiltered:
    """The CVaR-BF-QP with a fixed risk level over the goal-seeking (or P-control) nominal."""
    return _baseline(context, "cvar", nominal, options)
