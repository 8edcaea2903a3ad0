"""Run an exported policy with numpy and onnxruntime only: the safety layer's QP without torch.

``marl_crowd.policies.actors.onnx_export.export_onnx`` writes a policy's network -- observation
normaliser and relative features included -- as ONNX: for a plain actor (PPO, CrowdNav++) its
output is the control; for an actor with a safety layer (the CVaR-BF actor, BarrierNet) it is the
QP's parameters ``u_nom (N, 2)``, ``beta (N, K)``, ``delta_r (N, K)`` m and ``alpha (N, K)`` 1/s.
:class:`DeployedPolicy` runs that graph and, for a layered actor, builds the barrier rows and the
input set from the observation (with the segment points' rows, where it has them) and solves the
QP here, as ``marl_crowd.safety.CVaRBarrierFilter`` does in torch (docs/deploy.md). What the layer
needs besides the graph (its ``FilterConfig``, the GMM, the observation layout) travels in the ONNX
file's metadata as JSON.

This module imports only numpy (and onnxruntime in :class:`DeployedPolicy`), so that a robot
without torch can run it: ``import marl_crowd`` imports torch, so such a robot copies this one
file and imports it by itself (``from deploy import DeployedPolicy``). The functions mirror their
torch twins (named in each docstring) and are tested against them (tests/test_deploy.py).
Everything is float64.
"""

from __future__ import annotations

import itertools
import json
import math

import numpy as np

#: ONNX metadata key of the runtime's settings (JSON).
METADATA_KEY = "marl_crowd.deploy"

# Observation indices: marl_crowd.policies.observation.robot (robot part, then K slots of 6, then
# K_s segment points of 3, then the scan's ranges, then the robot slots' intents, 2 each).
_POSITION, _GOAL_END, _HEADING, _STATE_DIM, _SLOT_DIM, _POINT_DIM = slice(0, 2), 4, 6, 8, 6, 3


def split_observation(
    observations: np.ndarray,
    num_obstacles: int,
    num_segment_points: int = 0,
    scan_beams: int = 0,
    intent_slots: int = 0,
) -> dict[str, np.ndarray]:
    """(N, 8 + 6K + 3K_s + N_b + 2 intent_slots) world-frame observations -> ``state (N, 3)`` [x, y, theta],
    ``obstacle_pos (N, K, 2)`` m, ``obstacle_vel (N, K, 2)`` m/s, ``obstacle_radius (N, K)`` m,
    ``obstacle_mask (N, K)`` bool and, with K_s > 0, ``segment_points (N, K_s, 2)`` m and
    ``segment_mask (N, K_s)`` bool (twin of ``split_observation``; the scan and the intents are not read)."""
    obs = np.asarray(observations, dtype=np.float64)
    points_start = _STATE_DIM + _SLOT_DIM * num_obstacles
    size = points_start + _POINT_DIM * num_segment_points + scan_beams + 2 * intent_slots
    if obs.ndim != 2 or obs.shape[1] != size:
        raise ValueError(f"observations must have shape (N, {size}), got {obs.shape}")
    slots = obs[:, _STATE_DIM:points_start].reshape(obs.shape[0], num_obstacles, _SLOT_DIM)
    parts = {
        "state": np.concatenate([obs[:, _POSITION], obs[:, _HEADING, None]], axis=1),
        "obstacle_pos": slots[..., 0:2],
        "obstacle_vel": slots[..., 2:4],
        "obstacle_radius": slots[..., 4],
        "obstacle_mask": slots[..., 5] > 0.5,
    }
    if num_segment_points:
        points = obs[:, points_start : points_start + _POINT_DIM * num_segment_points]
        points = points.reshape(obs.shape[0], num_segment_points, _POINT_DIM)
        parts["segment_points"], parts["segment_mask"] = points[..., 0:2], points[..., 2] > 0.5
    return parts


def constant_velocity_gmm(velocity: np.ndarray, weights, stds, lateral_ratio: float) -> tuple[np.ndarray, ...]:
    """``(weights (N, K, 3), means (N, K, 3, 2) m/s, stds (N, K, 3) m/s)``: the forward mode and the
    two modes rotated by +-atan(lateral_ratio) around ``velocity (N, K, 2)`` (twin of
    ``marl_crowd.safety.gmm.constant_velocity_gmm``)."""
    angle = math.atan(lateral_ratio)
    cos, sin = math.cos(angle), math.sin(angle)
    vx, vy = velocity[..., 0], velocity[..., 1]
    left = np.stack((cos * vx - sin * vy, sin * vx + cos * vy), axis=-1)
    right = np.stack((cos * vx + sin * vy, -sin * vx + cos * vy), axis=-1)
    shape = velocity.shape[:2] + (3,)
    return (
        np.broadcast_to(np.asarray(weights, float), shape),
        np.stack((velocity, left, right), axis=-2),
        np.broadcast_to(np.asarray(stds, float), shape),
    )


def obstacle_gmm(parts: dict[str, np.ndarray], settings: dict) -> tuple[np.ndarray, ...]:
    """The GMM of every slot: the robot GMM in the layout's last ``num_robot_obstacles`` slots, the
    pedestrian GMM elsewhere (twin of ``marl_crowd.policies.obstacle_motion.obstacle_gmm``)."""
    velocity = parts["obstacle_vel"]
    start = velocity.shape[1] - settings["layout"].get("num_robot_obstacles", 0)
    people = constant_velocity_gmm(velocity[:, :start], *settings["gmm"])
    robots = constant_velocity_gmm(velocity[:, start:], *settings["robot_gmm"])
    return tuple(np.concatenate([a, b], axis=1) for a, b in zip(people, robots, strict=True))


def normal_quantile(p: np.ndarray) -> np.ndarray:
    """``Phi^{-1}(p)`` for p in (0, 1) (twin of ``torch.special.ndtri``): Abramowitz & Stegun
    26.2.23 (error < 4.5e-4) refined by Newton steps on ``Phi``, to float64 precision."""
    p = np.asarray(p, dtype=np.float64)
    tail = np.minimum(p, 1.0 - p)
    t = np.sqrt(-2.0 * np.log(tail))
    x = t - (2.515517 + 0.802853 * t + 0.010328 * t**2) / (1 + 1.432788 * t + 0.189269 * t**2 + 0.001308 * t**3)
    x = np.where(p < 0.5, -x, x)
    erfc = np.vectorize(math.erfc, otypes=[np.float64])  # numpy has no erf; the sizes here are small
    for _ in range(4):  # Newton converges quadratically from the 4.5e-4 start
        x = x - (0.5 * erfc(-x / math.sqrt(2.0)) - p) / (np.exp(-0.5 * x**2) / math.sqrt(2.0 * math.pi))
    return x


def cvar_coefficient(beta: np.ndarray) -> np.ndarray:
    """``c(beta) = phi(Phi^{-1}(beta)) / beta`` (twin of ``marl_crowd.safety.cvar.cvar_coefficient``)."""
    return np.exp(-0.5 * normal_quantile(beta) ** 2) / math.sqrt(2.0 * math.pi) / beta


def control_point(state: np.ndarray, robot_model: str, lookahead: float) -> tuple[np.ndarray, np.ndarray]:
    """``p (N, 2)`` m and ``g (N, 2, 2)`` with ``p_dot = g u`` (twin of ``marl_crowd.safety.barrier.control_point``)."""
    if robot_model == "single_integrator":
        return state[:, :2], np.broadcast_to(np.eye(2), (state.shape[0], 2, 2))
    cos, sin = np.cos(state[:, 2]), np.sin(state[:, 2])
    point = state[:, :2] + lookahead * np.stack((cos, sin), axis=-1)
    g = np.stack((np.stack((cos, -lookahead * sin), -1), np.stack((sin, lookahead * cos), -1)), -2)
    return point, g


#: Twins of ``marl_crowd.safety.filter``'s DEADLOCK_FRACTION and DEADLOCK_MIN_SPEED.
DEADLOCK_FRACTION, DEADLOCK_MIN_SPEED = 0.1, 0.1


def deadlock_nominal(state: np.ndarray, config: dict, u_nom: np.ndarray, u_safe: np.ndarray) -> np.ndarray | None:
    """``u_nom (N, 2)`` with the rows held still turned by ``config["deadlock_turn"]`` (twin of
    ``marl_crowd.safety.filter.deadlock_nominal``); None when no row is held still."""
    _, g = control_point(state, config["robot_model"], config["lookahead"])
    nominal, safe = np.einsum("nij,nj->ni", g, u_nom), np.einsum("nij,nj->ni", g, u_safe)
    speed = np.linalg.norm(nominal, axis=-1)
    held = (speed > DEADLOCK_MIN_SPEED) & (np.linalg.norm(safe, axis=-1) < DEADLOCK_FRACTION * speed)
    if not held.any():
        return None
    cos, sin = math.cos(config["deadlock_turn"]), math.sin(config["deadlock_turn"])
    turned = np.stack((cos * nominal[:, 0] + sin * nominal[:, 1], -sin * nominal[:, 0] + cos * nominal[:, 1]), -1)
    control = np.linalg.solve(g, turned[..., None])[..., 0]
    return np.where(held[:, None], control, u_nom)


def barrier_rows(
    parts: dict[str, np.ndarray],
    config: dict,
    gmm: tuple[np.ndarray, ...],
    beta: np.ndarray | None,
    delta_r: np.ndarray | None,
    alpha: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray]:
    """Barrier rows ``G (N, K*M, 2)``, ``h (N, K*M)``, obstacle-major, padding ``G = 0, h = 1`` on
    empty slots: the CVaR rows (``config["risk"] == "cvar"``, twin of ``cvar_barrier_rows``) or the
    deterministic CBF rows (twin of ``cbf_barrier_rows`` on the filter's ``deterministic_rows``).
    ``config``: a ``FilterConfig`` as a dict; ``beta``, ``delta_r`` (m), ``alpha`` (1/s) ``(N, K)``."""
    mask = parts["obstacle_mask"]
    weights, means, stds = gmm
    point, g = control_point(parts["state"], config["robot_model"], config["lookahead"])
    offset_p = point[:, None, :] - parts["obstacle_pos"]
    radius = config["robot_radius"] + parts["obstacle_radius"] + (0.0 if delta_r is None else delta_r)
    grad = 2.0 * offset_p  # (N, K, 2)
    decay = alpha * ((offset_p**2).sum(-1) - radius**2)
    if config["risk"] == "cvar":
        if beta is None:
            raise ValueError("risk='cvar' needs beta (N, K)")
        beta = np.where(mask, beta, 0.5)[..., None]  # empty slots may carry beta = 0 (c = inf)
        sigma = stds * np.sqrt((grad**2).sum(-1))[..., None]  # (N, K, M)
        offset = decay[..., None] - (grad[:, :, None] * means).sum(-1) - cvar_coefficient(beta) * sigma
        if config["mode_rows"] == "smooth_max":
            tau = 0.1  # marl_crowd.safety.barrier.SMOOTH_MAX_TEMPERATURE
            low = offset.min(-1, keepdims=True)
            offset = low - tau * np.log(np.exp(-(offset - low) / tau).sum(-1, keepdims=True))
    else:
        velocity = (weights[..., None] * means).sum(-2)[:, :, None] if config["deterministic_rows"] == "mean" else means
        offset = decay[..., None] - (grad[:, :, None] * velocity).sum(-1)
    lie = np.einsum("nki,nij->nkj", grad, g)
    n, k, m = offset.shape
    G = np.where(mask[..., None, None], -lie[:, :, None], 0.0) * np.ones((1, 1, m, 1))
    h = np.where(mask[..., None], offset, 1.0)
    return G.reshape(n, k * m, 2), h.reshape(n, k * m)


def static_rows(parts: dict[str, np.ndarray], config: dict) -> tuple[np.ndarray, np.ndarray]:
    """The segment points' rows ``G (N, K_s, 2)``, ``h (N, K_s)``, padding ``G = 0, h = 1`` on empty
    slots (twin of ``static_rows`` of ``marl_crowd.safety.filter``: its ``alpha`` and clearance)."""
    point, g = control_point(parts["state"], config["robot_model"], config["lookahead"])
    offset_p = point[:, None, :] - parts["segment_points"]
    lookahead = config["lookahead"] if config["robot_model"] == "unicycle" else 0.0
    radius = config["robot_radius"] + config["static_margin"] + lookahead
    h = config["alpha"] * ((offset_p**2).sum(-1) - radius**2)
    lie = np.einsum("nki,nij->nkj", 2.0 * offset_p, g)
    mask = parts["segment_mask"]
    return np.where(mask[..., None], -lie, 0.0), np.where(mask, h, 1.0)


def input_set_rows(config: dict, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The input set as hard rows ``G (n, r, 2) u <= h (n, r)``: the single integrator's inscribed
    polygon (twin of ``polygon_input_rows``) or the box (of ``box_input_bounds``) as 4 rows."""
    v_max = config["v_max"]
    if config["robot_model"] == "single_integrator" and config["input_set"] == "polygon":
        sides = config["polygon_sides"]
        angle = (2 * np.arange(sides) + 1) * (math.pi / sides)
        G, h = np.stack((np.cos(angle), np.sin(angle)), -1), np.full(sides, v_max * math.cos(math.pi / sides))
    else:
        bound = v_max if config["robot_model"] == "single_integrator" else config["omega_max"]
        G, h = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]), np.array([v_max, v_max, bound, bound])
    return np.broadcast_to(G, (n,) + G.shape), np.broadcast_to(h, (n,) + h.shape)


# -- the QP ----------------------------------------------------------------------------------------


def _tolerance(G: np.ndarray, h: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Feasibility slack of candidates ``u (N, C, 2)`` on rows ``G (N, m, 2)``, ``h (N, m)``:
    relative to the rows' scale, so rows of norm 1e-8 and 1e8 are judged alike."""
    return 1e-9 * (1.0 + np.abs(h)[:, None] + np.abs(np.einsum("nmi,nci->ncm", np.abs(G), np.abs(u))))


def _project(u_nom: np.ndarray, G: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``argmin ½||u - u_nom||² s.t. G u <= h`` for 2 variables by enumerating active sets: the
    optimum is u_nom, the projection onto one row's line or the crossing of two rows -- whichever
    feasible candidate is nearest. Returns ``u (N, 2)`` and ``feasible (N,)`` bool."""
    norm2 = (G**2).sum(-1)  # (N, m)
    row = norm2 > 0  # zero rows (padding) have no line
    excess = np.einsum("nmi,ni->nm", G, u_nom) - h
    on_line = u_nom[:, None] - (excess / np.where(row, norm2, 1.0))[..., None] * G
    i, j = np.triu_indices(G.shape[1], k=1)
    a, b = G[:, i], G[:, j]  # (N, P, 2)
    det = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    crossed = np.abs(det) > 1e-12 * np.sqrt(norm2[:, i] * norm2[:, j])  # not parallel (nor zero)
    safe = np.where(crossed, det, 1.0)
    hi, hj = h[:, i], h[:, j]
    crossing = np.stack(((hi * b[..., 1] - hj * a[..., 1]) / safe, (a[..., 0] * hj - b[..., 0] * hi) / safe), -1)
    candidates = np.concatenate([u_nom[:, None], on_line, crossing], axis=1)  # (N, C, 2)
    valid = np.concatenate([np.ones_like(row[:, :1]), row, crossed], axis=1)
    candidates = np.where(valid[..., None], candidates, 0.0)
    residual = np.einsum("nmi,nci->ncm", G, candidates) - h[:, None]
    feasible = valid & (residual <= _tolerance(G, h, candidates)).all(-1)
    distance = np.where(feasible, ((candidates - u_nom[:, None]) ** 2).sum(-1), np.inf)
    best = distance.argmin(1)
    return candidates[np.arange(len(best)), best], feasible.any(1)


def _min_shared_slack(G_soft: np.ndarray, h_soft: np.ndarray, G_hard: np.ndarray, h_hard: np.ndarray) -> np.ndarray:
    """``t* = min t s.t. G_soft u <= h_soft + t, G_hard u <= h_hard, t >= 0`` (N,): an LP in
    ``(u, t)`` whose optimum is a vertex, found by enumerating every 3 of its constraint planes
    (the hard rows bound ``u``, ``t >= 0`` bounds ``t``)."""
    n = G_soft.shape[0]
    A = np.concatenate(
        [
            np.concatenate([G_soft, -np.ones(G_soft.shape[:2] + (1,))], -1),
            np.concatenate([G_hard, np.zeros(G_hard.shape[:2] + (1,))], -1),
            np.broadcast_to([[[0.0, 0.0, -1.0]]], (n, 1, 3)),
        ],
        axis=1,
    )  # (N, c, 3)
    b = np.concatenate([h_soft, h_hard, np.zeros((n, 1))], axis=1)
    triples = np.array(list(itertools.combinations(range(A.shape[1]), 3)))
    M, rhs = A[:, triples], b[:, triples]  # (N, T, 3, 3), (N, T, 3)
    singular = np.abs(np.linalg.det(M)) < 1e-12
    x = np.linalg.solve(np.where(singular[..., None, None], np.eye(3), M), rhs[..., None])[..., 0]
    tol = 1e-9 * (1.0 + np.abs(b)[:, None] + np.einsum("nci,nti->ntc", np.abs(A), np.abs(x)))
    feasible = ~singular & ((np.einsum("nci,nti->ntc", A, x) - b[:, None]) <= tol).all(-1)
    return np.where(feasible, x[..., 2], np.inf).min(1)


def solve_qp(
    u_nom: np.ndarray,
    G_soft: np.ndarray,
    h_soft: np.ndarray,
    G_hard: np.ndarray,
    h_hard: np.ndarray,
    G_firm: np.ndarray | None = None,
    h_firm: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``min ½||u - u_nom||² s.t. G_soft u <= h_soft, G_firm u <= h_firm, G_hard u <= h_hard`` for
    ``u (N, 2)``, exact.

    Where the rows conflict, the solution of the shared-slack relaxation, as
    ``marl_crowd.safety.solve_qp`` gives it with ``hard_rows`` = the hard and firm rows,
    ``always_hard_rows`` = the hard ones: the smallest ``t* >= 0`` with ``G_soft u <= h_soft + t*``
    feasible together with the hard and firm rows (where the firm rows conflict with the hard ones:
    the firm rows loosened by ``t*`` too), then the control nearest ``u_nom`` there. The hard rows
    (the input set) must be feasible. Sized for the safety layer's small problems: the relaxation
    enumerates every 3 of its ``m + 1`` planes, O(m^3) per infeasible element.

    Args: ``u_nom (N, 2)``, ``G_soft (N, m, 2)``, ``h_soft (N, m)``, ``G_hard (N, r, 2)``,
    ``h_hard (N, r)``, ``G_firm (N, f, 2)``, ``h_firm (N, f)`` (the static points' rows; none when None).
    Returns: ``u (N, 2)`` and ``infeasible (N,)`` bool (the relaxation was solved).
    """
    u_nom, G_soft, h_soft, G_hard, h_hard = (
        np.asarray(x, dtype=np.float64) for x in (u_nom, G_soft, h_soft, G_hard, h_hard)
    )
    if G_firm is None or h_firm is None:
        G_firm, h_firm = np.zeros((len(u_nom), 0, 2)), np.zeros((len(u_nom), 0))
    G_firm, h_firm = np.asarray(G_firm, dtype=np.float64), np.asarray(h_firm, dtype=np.float64)
    G_all = np.concatenate([G_hard, G_firm, G_soft], 1)
    u, feasible = _project(u_nom, G_all, np.concatenate([h_hard, h_firm, h_soft], 1))
    infeasible = ~feasible
    idx = np.flatnonzero(infeasible)
    if idx.size:
        G_top, h_top = np.concatenate([G_hard, G_firm], 1)[idx], np.concatenate([h_hard, h_firm], 1)[idx]
        slack = _min_shared_slack(G_soft[idx], h_soft[idx], G_top, h_top)
        conflict = ~np.isfinite(slack)  # the firm rows conflict with the hard ones: relax them too
        if conflict.any():
            j = idx[conflict]
            slack[conflict] = _min_shared_slack(
                np.concatenate([G_firm[j], G_soft[j]], 1),
                np.concatenate([h_firm[j], h_soft[j]], 1),
                G_hard[j],
                h_hard[j],
            )
        loosened_firm = h_firm[idx] + np.where(conflict, slack, 0.0)[:, None]
        relaxed, _ = _project(
            u_nom[idx], G_all[idx], np.concatenate([h_hard[idx], loosened_firm, h_soft[idx] + slack[:, None]], 1)
        )
        u[idx] = relaxed
    return u, infeasible


# -- the deployed policy ---------------------------------------------------------------------------


class DeployedPolicy:
    """An exported policy: ``policy(observations (N, D)) -> controls (N, 2)``, deterministic.

    onnxruntime runs the network; for an actor with a safety layer the QP is solved here (numpy).
    After a call, ``infeasible (N,)`` bool says where the relaxation was solved (None without a layer).
    """

    def __init__(self, onnx_path: str) -> None:
        import onnxruntime  # the deploy extra; imported only by what runs a graph

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = 1  # small batches: threads cost more than they give
        self.session = onnxruntime.InferenceSession(onnx_path, options, providers=["CPUExecutionProvider"])
        metadata = self.session.get_modelmeta().custom_metadata_map
        if METADATA_KEY not in metadata:
            raise ValueError(f"{onnx_path} has no {METADATA_KEY!r} metadata: export it with scripts/export_onnx.py")
        self.settings = json.loads(metadata[METADATA_KEY])
        self.method, self.layout = self.settings["method"], self.settings["layout"]
        self.outputs = [output.name for output in self.session.get_outputs()]
        # the graph's precision (export_onnx's dtype): observations are fed in it
        self.input_dtype = np.float64 if self.session.get_inputs()[0].type == "tensor(double)" else np.float32
        self.infeasible: np.ndarray | None = None

    def network(self, observations: np.ndarray) -> dict[str, np.ndarray]:
        """The graph's outputs by name (float64): ``controls``, or ``u_nom``, ``beta``, ``delta_r``, ``alpha``."""
        feed = {"observations": np.ascontiguousarray(observations, dtype=self.input_dtype)}
        return {
            name: value.astype(np.float64)
            for name, value in zip(self.outputs, self.session.run(None, feed), strict=True)
        }

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        out = self.network(observations)
        layer = self.settings.get("filter")
        if layer is None:
            self.infeasible = None
            return out["controls"]
        layout = self.layout
        intent_slots = layout.get("num_robot_obstacles", 0) if layout.get("robot_intent", False) else 0
        parts = split_observation(
            observations,
            layout["num_obstacles"],
            layout.get("num_segment_points", 0),
            layout.get("scan_beams", 0),
            intent_slots,
        )
        G, h = barrier_rows(parts, layer, obstacle_gmm(parts, self.settings), out["beta"], out["delta_r"], out["alpha"])
        G_s, h_s = static_rows(parts, layer) if "segment_points" in parts else (None, None)
        G_in, h_in = input_set_rows(layer, G.shape[0])
        u, self.infeasible = solve_qp(out["u_nom"], G, h, G_in, h_in, G_s, h_s)
        if layer.get("deadlock_turn", 0.0):
            turned = deadlock_nominal(parts["state"], layer, out["u_nom"], u)
            if turned is not None:
                u, self.infeasible = solve_qp(turned, G, h, G_in, h_in, G_s, h_s)
        return u
