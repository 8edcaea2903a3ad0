"""The CVaR-BF-QP safety filter: barrier rows + input set, projected by ``solve_qp``.

    u_safe = argmin_u ½||u - u_nom||²  s.t.  CVaR_beta_i(H_im) >= 0  for every active obstacle i
                                               and GMM mode m,  u in U,

paper eq. 18 with uniform risk allocation; given static points (the observed nearest points on
the world's segments), their deterministic rows ``L_g h_q u + alpha h_q >= 0``
(``marl_crowd.safety.barrier.static_barrier_rows``) join the input set as hard rows, relaxed only
where they conflict with it (``project``). Differentiable in ``u_nom``, ``beta``, ``delta_r`` and
per-obstacle class-K gains ``alpha`` (implicit gradients of ``solve_qp``); works without autograd
(``torch.inference_mode()``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, TypedDict

import torch
from torch import Tensor

from .barrier import (
    DEFAULT_ALPHA,
    DEFAULT_BETA_MAX,
    MODE_ROWS,
    RobotModel,
    box_input_bounds,
    cbf_barrier_rows,
    control_point,
    cvar_barrier_rows,
    polygon_input_rows,
    static_barrier_rows,
)
from .gmm import GaussianMixture
from .qp import QPInfo, solve_qp


class _RowOptions(TypedDict):
    """The keyword arguments that ``cvar_barrier_rows`` and ``cbf_barrier_rows`` share."""

    robot_radius: float
    alpha: float | Tensor
    mask: Tensor | None
    delta_r_max: float | None


@dataclass(frozen=True)
class FilterConfig:
    """Settings of ``CVaRBarrierFilter``.

    Attributes:
        robot_model: ``"single_integrator"`` (``u = [v_x, v_y]``) or ``"unicycle"`` (``u = [v, omega]``,
            barrier on the look-ahead point).
        robot_radius: ``R_r`` m.
        alpha: class-K gain of ``dh/dt >= -alpha h``, 1/s; 2 (the paper's code: its learned layer and
            its CBF-QP baseline; the paper's text gives no value). With ``h = d^2 - R^2`` the allowed
            closing speed near the boundary is about ``alpha (d - R)``, and ``alpha dt = 0.2`` at
            the simulator's 0.1 s step keeps the sampled-data error of the continuous-time
            condition small (paper Assumption 1).
        v_max: m/s. omega_max: rad/s (unicycle). lookahead: ``l`` m (unicycle).
        beta_max: bound on ``sum_i beta_i`` over the active obstacles.
        delta_r_max: bound on ``delta_r`` m; None means ``1.5 (R_r + R_o)`` per obstacle.
        input_set: the single integrator's ``||u|| <= v_max`` as an inscribed ``"polygon"`` (hard
            rows, exact speed bound) or the ``"box"`` ``|u_x|, |u_y| <= v_max``. The unicycle always
            uses the box ``|v| <= v_max, |omega| <= omega_max``.
        polygon_sides: sides of the polygon.
        solver: ``solve_qp`` backend: ``"auto"`` (``"torch"`` off the CPU, else ``"active_set"``),
            ``"active_set"``, ``"piqp"`` or ``"torch"``.
        risk: ``"cvar"`` (the CVaR-BF-QP) or ``"deterministic"`` (the CBF-QP, ``sigma = 0``).
        deterministic_rows: with ``risk="deterministic"``, ``"mean"`` gives one row per obstacle with
            the GMM's mixture-mean velocity (the standard CBF-QP), ``"modes"`` one row per obstacle
            and mode with that mode's mean.
        mode_rows: with ``risk="cvar"``, ``"per_mode"`` (one row per obstacle and GMM mode, the
            paper's text) or ``"smooth_max"`` (one row per obstacle, the smooth minimum of the
            modes' offsets, the paper's code; ``marl_crowd.safety.barrier.cvar_barrier_rows``).
        deadlock_turn: rad in [0, pi/2); 0 (the paper's layer) is off. A robot whose layer holds it
            nearly still against a nominal that wants to move (the control point's safe speed under
            ``DEADLOCK_FRACTION`` of its nominal speed, which is over ``DEADLOCK_MIN_SPEED``) is given
            its nominal control-point velocity turned clockwise by this angle and projected again:
            the right-hand rule that breaks the symmetric deadlocks of CBF layers (two robots
            head-on, each waiting for the other; Grover et al., "Deadlock analysis and resolution
            for multi-robot systems", 2020, resolve them by such a perturbation). Memoryless.
        static_margin: m (>= 0) added to ``R_r`` in the static points' barriers
            (``static_barrier_rows``: ``h_q = ||p - q||^2 - (R_r + static_margin)^2``); 1 cm by
            default: a robot held off a wall by its barrier approaches the barrier's boundary
            asymptotically (the sampled ``dh/dt >= -alpha h``), and at a margin of 0 float32 rounding
            lets its disc reach the wall, which is a collision.

    A field's ``metadata["option"]`` says who may set it on a controller built with this layer:
    ``"qp"`` (the gain, the input set, the solver) any controller's user; ``"rows"`` (how the
    barrier rows are built from beta and Delta R) the user of a controller that leaves them to the
    layer; an unmarked field is the world's robot's or the controller's own (its risk and beta).
    The controllers' option lists are derived from it (``marl_crowd.policies.robots.filtered``).
    """

    robot_model: RobotModel = "single_integrator"
    robot_radius: float = 0.3
    alpha: float = field(default=DEFAULT_ALPHA, metadata={"option": "qp"})
    v_max: float = 1.5
    omega_max: float = math.pi / 2
    lookahead: float = 0.2
    beta_max: float = DEFAULT_BETA_MAX
    delta_r_max: float | None = field(default=None, metadata={"option": "rows"})
    input_set: Literal["polygon", "box"] = field(default="polygon", metadata={"option": "qp"})
    polygon_sides: int = field(default=32, metadata={"option": "qp"})
    solver: Literal["auto", "active_set", "piqp", "torch"] = field(default="auto", metadata={"option": "qp"})
    risk: Literal["cvar", "deterministic"] = "cvar"
    deterministic_rows: Literal["mean", "modes"] = field(default="mean", metadata={"option": "rows"})
    mode_rows: Literal["per_mode", "smooth_max"] = field(default="per_mode", metadata={"option": "rows"})
    static_margin: float = field(default=0.01, metadata={"option": "qp"})
    # "rows": a controller with its own search over the layer (Adaptive-CVaR-BF) does not take it
    deadlock_turn: float = field(default=0.0, metadata={"option": "rows"})

    def __post_init__(self) -> None:
        choices = {
            "robot_model": ("single_integrator", "unicycle"),
            "input_set": ("polygon", "box"),
            "solver": ("auto", "active_set", "piqp", "torch"),
            "risk": ("cvar", "deterministic"),
            "deterministic_rows": ("mean", "modes"),
            "mode_rows": MODE_ROWS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"FilterConfig.{name} must be one of {allowed}; got {getattr(self, name)!r}")
        for name in ("alpha", "v_max", "omega_max"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FilterConfig.{name} must be > 0; got {getattr(self, name)}")
        if not (self.robot_radius >= 0 and self.lookahead >= 0):
            raise ValueError("FilterConfig.robot_radius and lookahead must be >= 0")
        if not 0 < self.beta_max < 1:
            raise ValueError(f"FilterConfig.beta_max must lie in (0, 1); got {self.beta_max}")
        if self.delta_r_max is not None and not self.delta_r_max >= 0:
            raise ValueError(f"FilterConfig.delta_r_max must be >= 0 or None; got {self.delta_r_max}")
        if not self.static_margin >= 0:
            raise ValueError(f"FilterConfig.static_margin must be >= 0 metres; got {self.static_margin!r}")
        if not (isinstance(self.deadlock_turn, (int, float)) and 0 <= self.deadlock_turn < math.pi / 2):
            raise ValueError(f"FilterConfig.deadlock_turn must be in [0, pi/2) rad; got {self.deadlock_turn!r}")
        if self.polygon_sides < 3:
            raise ValueError(f"FilterConfig.polygon_sides must be >= 3; got {self.polygon_sides}")


@dataclass(frozen=True)
class FilterInfo:
    """What ``CVaRBarrierFilter`` solved.

    Attributes:
        qp: the ``solve_qp`` diagnostics (``infeasible (B,)`` etc.).
        G, h: ``(B, m, 2)``, ``(B, m)`` all rows: the input polygon's, then one row per static
            point when there are any (the first ``hard_rows`` together), then the barrier rows
            (obstacle-major, ``M`` per obstacle; padding for masked ones).
        lb, ub: ``(B, 2)`` box bounds, or None with the polygon.
        hard_rows: number of hard rows at the top of ``G`` (input set and static points).
        always_hard_rows: the input polygon's rows among them, hard even where the static points'
            rows conflict with the input set (``solve_qp``'s ``always_hard_rows``).
    """

    qp: QPInfo
    G: Tensor
    h: Tensor
    lb: Tensor | None
    ub: Tensor | None
    hard_rows: int
    always_hard_rows: int = 0


class CVaRBarrierFilter:
    """Batched CVaR-BF-QP (or CBF-QP) safety filter; stateless, configured by ``FilterConfig``."""

    def __init__(self, config: FilterConfig | None = None) -> None:
        self.config = config or FilterConfig()

    def __call__(
        self,
        robot_state: Tensor,
        obstacle_pos: Tensor,
        obstacle_radius: Tensor,
        obstacle_mask: Tensor,
        gmm: GaussianMixture,
        u_nom: Tensor,
        beta: Tensor | None = None,
        delta_r: Tensor | None = None,
        alpha: Tensor | None = None,
        static_points: Tensor | None = None,
        static_mask: Tensor | None = None,
    ) -> tuple[Tensor, FilterInfo]:
        """Project ``u_nom`` onto the safe, admissible controls.

        Args:
            robot_state: ``(B, 3)`` ``[x, y, theta]`` m, m, rad.
            obstacle_pos: ``(B, K, 2)`` m. obstacle_radius: ``(B, K)`` m.
            obstacle_mask: ``(B, K)`` bool, True for obstacles to respect.
            gmm: obstacle-velocity mixture, batch shape ``(B, K)``, m/s.
            u_nom: ``(B, 2)`` nominal control (``[v_x, v_y]`` m/s or ``[v, omega]`` m/s, rad/s).
            beta: ``(B, K)`` risk levels in (0, 1), ``sum <= beta_max``; required for ``risk="cvar"``,
                ignored for ``"deterministic"``.
            delta_r: ``(B, K)`` m safety-margin offsets in ``[0, delta_r_max]``; zeros when None.
            alpha: ``(B, K)`` 1/s class-K gain per obstacle (> 0), in place of ``config.alpha``
                (e.g. learned, as in BarrierNet); ``config.alpha`` for every obstacle when None.
            static_points: ``(B, K_s, 2)`` m points to keep ``R_r + static_margin`` from (the
                observed nearest points on segments), with ``static_mask (B, K_s)`` bool; their
                rows take ``config.alpha``. None: no static rows.
        Returns:
            ``u_safe (B, 2)`` in the dtype of ``u_nom``, and a ``FilterInfo``.
        """
        cfg = self.config
        point, g = control_point(robot_state, cfg.robot_model, cfg.lookahead)
        common = _RowOptions(
            robot_radius=cfg.robot_radius,
            alpha=cfg.alpha if alpha is None else alpha,
            mask=obstacle_mask,
            delta_r_max=cfg.delta_r_max,
        )
        if cfg.risk == "cvar":
            if beta is None:
                raise ValueError("risk='cvar' needs beta (B, K)")
            G, h = cvar_barrier_rows(
                point,
                g,
                obstacle_pos,
                obstacle_radius,
                gmm,
                beta,
                delta_r,
                beta_max=cfg.beta_max,
                mode_rows=cfg.mode_rows,
                **common,
            )
        else:
            velocity = gmm.mean() if cfg.deterministic_rows == "mean" else gmm.means
            G, h = cbf_barrier_rows(point, g, obstacle_pos, obstacle_radius, velocity, delta_r, **common)
        static = None
        if static_points is not None:
            static = static_rows(cfg, point, g, static_points, static_mask)
        u_safe, info = project(cfg, u_nom, G, h, static)
        if cfg.deadlock_turn:
            turned = deadlock_nominal(u_nom, u_safe, g, cfg.deadlock_turn)
            if turned is not None:  # the rows not held still have their nominal, hence their answer
                u_safe, info = project(cfg, turned, G, h, static)
        return u_safe, info


#: A robot is held still when its safe control-point speed is under this fraction of its nominal's,
#: and that nominal speed over ``DEADLOCK_MIN_SPEED`` m/s (``FilterConfig.deadlock_turn``).
DEADLOCK_FRACTION = 0.1
DEADLOCK_MIN_SPEED = 0.1


def deadlock_nominal(u_nom: Tensor, u_safe: Tensor, g: Tensor, turn: float) -> Tensor | None:
    """``u_nom (B, 2)`` with the rows the layer holds still (``u_safe (B, 2)``, see
    :data:`DEADLOCK_FRACTION`) replaced by the control whose control-point velocity ``g (B, 2, 2) u``
    is the nominal one turned clockwise by ``turn`` rad; None when no row is held still."""
    nominal = (g @ u_nom.unsqueeze(-1)).squeeze(-1)
    safe = (g @ u_safe.unsqueeze(-1)).squeeze(-1)
    speed = nominal.norm(dim=-1)
    held = (speed > DEADLOCK_MIN_SPEED) & (safe.norm(dim=-1) < DEADLOCK_FRACTION * speed)
    if not bool(held.any()):
        return None
    cos, sin = math.cos(turn), math.sin(turn)
    turned = torch.stack((cos * nominal[:, 0] + sin * nominal[:, 1], -sin * nominal[:, 0] + cos * nominal[:, 1]), -1)
    # g is invertible: the identity, or the unicycle's [[c, -l s], [s, l c]] (det l > 0)
    control = torch.linalg.solve(g, turned.unsqueeze(-1)).squeeze(-1)
    return torch.where(held.unsqueeze(-1), control, u_nom)


def static_clearance(config: FilterConfig) -> float:
    """m the static rows keep the control point from a wall point beyond ``R_r``: ``static_margin``,
    plus the look-ahead ``l`` for the unicycle -- its control point is ``l`` ahead of the centre, so
    ``||p_l - q|| >= R_r + l + margin`` keeps the centre ``R_r + margin`` from ``q`` whichever way it
    turns (triangle inequality); without ``l`` the disc reached the wall when turning away from it."""
    return config.static_margin + (config.lookahead if config.robot_model == "unicycle" else 0.0)


def static_rows(
    config: FilterConfig, point: Tensor, g: Tensor, points: Tensor, mask: Tensor | None
) -> tuple[Tensor, Tensor]:
    """The static points' rows ``G_s (B, K_s, 2)``, ``h_s (B, K_s)`` (``static_barrier_rows`` with
    ``config``'s radius and gain, margin :func:`static_clearance`) for the control point
    ``point (B, 2)`` m, ``g (B, 2, 2)``."""
    if mask is None:
        raise ValueError("static_points need static_mask (B, K_s) bool")
    return static_barrier_rows(
        point, g, points, mask, robot_radius=config.robot_radius, margin=static_clearance(config), alpha=config.alpha
    )


def project(
    config: FilterConfig, u_nom: Tensor, G: Tensor, h: Tensor, static: tuple[Tensor, Tensor] | None = None
) -> tuple[Tensor, FilterInfo]:
    """``u_nom (B, 2)`` projected onto the barrier rows ``G (B, m, 2) u <= h (B, m)``, the static
    points' rows ``static = (G_s (B, K_s, 2), h_s (B, K_s))`` and the input set of ``config`` (the
    single integrator's polygon as rows on top, or the box bounds).

    A hierarchy of three levels: the input set is always hard; the static rows are hard as long as
    they are feasible with it (a wall does not move aside for a pedestrian: relaxing the walls with
    the pedestrians' rows, as one shared slack does, let the CVaR layers drive into them); the
    barrier rows are relaxed first. Returns ``u_safe (B, 2)`` and the :class:`FilterInfo`."""
    batch = u_nom.shape[0]
    lb = ub = None
    top_G, top_h = [], []
    if config.robot_model == "single_integrator" and config.input_set == "polygon":
        G_in, h_in = polygon_input_rows(config.v_max, config.polygon_sides, batch, u_nom.dtype, u_nom.device)
        top_G.append(G_in)
        top_h.append(h_in)
    else:
        lb, ub = box_input_bounds(config.robot_model, config.v_max, config.omega_max, batch, u_nom.dtype, u_nom.device)
    always_hard_rows = sum(rows.shape[1] for rows in top_G)
    if static is not None:
        top_G.append(static[0])
        top_h.append(static[1])
    hard_rows = sum(rows.shape[1] for rows in top_G)
    if top_G:
        G, h = torch.cat((*top_G, G), dim=1), torch.cat((*top_h, h), dim=1)
    u_safe, qp = solve_qp(
        u_nom,
        G,
        h,
        lb,
        ub,
        solver=config.solver,
        return_info=True,
        hard_rows=hard_rows,
        always_hard_rows=always_hard_rows,
    )
    info = FilterInfo(qp=qp, G=G, h=h, lb=lb, ub=ub, hard_rows=hard_rows, always_hard_rows=always_hard_rows)
    return u_safe, info
