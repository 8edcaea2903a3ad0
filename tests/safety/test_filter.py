import math

import pytest
import torch

from marl_crowd.safety.filter import CVaRBarrierFilter, FilterConfig
from marl_crowd.safety.gmm import constant_velocity_gmm

F64 = torch.float64
MODELS = ["single_integrator", "unicycle"]


def _approaching_scene(model, B=48, K=4, seed=0, dtype=F64):
    """Robots with K obstacles 2.5-5 m away walking roughly towards them; u_nom heads into the nearest."""
    gen = torch.Generator().manual_seed(seed)
    pos = torch.randn(B, 2, generator=gen, dtype=dtype)
    bearing = 2 * math.pi * torch.rand(B, K, generator=gen, dtype=dtype)
    dist = 2.5 + 2.5 * torch.rand(B, K, generator=gen, dtype=dtype)
    dist[:, 0] = 2.5  # obstacle 0 is the nearest
    offset = torch.stack((bearing.cos(), bearing.sin()), -1)
    obstacles = pos[:, None] + dist[..., None] * offset
    heading = -offset + 0.3 * torch.randn(B, K, 2, generator=gen, dtype=dtype)
    velocity = (
        (0.3 + 0.7 * torch.rand(B, K, 1, generator=gen, dtype=dtype)) * heading / heading.norm(dim=-1, keepdim=True)
    )
    theta = bearing[:, 0]  # the unicycle faces obstacle 0
    state = torch.cat((pos, theta[:, None]), -1)
    beta = (
        0.5
        * torch.rand(B, K, generator=gen, dtype=dtype).softmax(-1)
        * (0.2 + 0.8 * torch.rand(B, 1, generator=gen, dtype=dtype))
    )
    delta_r = 0.2 * torch.rand(B, K, generator=gen, dtype=dtype)
    if model == "single_integrator":
        u_nom = 1.5 * offset[:, 0]
    else:
        u_nom = torch.stack((torch.full((B,), 1.5, dtype=dtype), 0.5 * torch.randn(B, generator=gen, dtype=dtype)), -1)
    return {
        "robot_state": state,
        "obstacle_pos": obstacles,
        "obstacle_radius": torch.full((B, K), 0.4, dtype=dtype),
        "obstacle_mask": torch.ones(B, K, dtype=torch.bool),
        "gmm": constant_velocity_gmm(velocity),
        "u_nom": u_nom,
        "beta": beta,
        "delta_r": delta_r,
    }


def _control_point_velocity(model, state, u, lookahead):
    """Point and its velocity from the dynamics, written out independently of marl_crowd.safety.barrier."""
    x, y, th = state.unbind(-1)
    if model == "single_integrator":
        return state[:, :2], u
    v, w = u.unbind(-1)
    point = torch.stack((x + lookahead * th.cos(), y + lookahead * th.sin()), -1)
    velocity = torch.stack((v * th.cos() - lookahead * w * th.sin(), v * th.sin() + lookahead * w * th.cos()), -1)
    return point, velocity


@pytest.mark.parametrize("model", MODELS)
def test_prop1_chance_constraint_holds_at_the_solution(model):
    """Prop. 1: at the QP's solution P(H_i >= 0) >= 1 - beta_i for every obstacle, by Monte Carlo."""
    cfg = FilterConfig(robot_model=model, alpha=1.0, lookahead=0.2)
    scene = _approaching_scene(model)
    u, info = CVaRBarrierFilter(cfg)(**scene)
    feasible = ~info.qp.infeasible
    assert feasible.float().mean() > 0.9
    n = 20_000
    z = scene["gmm"].sample(n, torch.Generator().manual_seed(1))  # (B, K, n, 2)
    point, point_velocity = _control_point_velocity(model, scene["robot_state"], u, cfg.lookahead)
    d = point[:, None] - scene["obstacle_pos"]  # (B, K, 2)
    R = cfg.robot_radius + scene["obstacle_radius"] + scene["delta_r"]
    h = d.square().sum(-1) - R**2
    hdot = 2 * (d[:, :, None] * (point_velocity[:, None, None] - z)).sum(-1)  # realised z
    H = hdot + cfg.alpha * h[..., None]
    p_safe = (H >= 0).to(F64).mean(-1)  # (B, K)
    beta = scene["beta"]
    se = (beta * (1 - beta) / n).sqrt()
    ok = p_safe >= 1 - beta - 3 * se
    assert ok[feasible].all(), (p_safe - (1 - beta))[feasible].min()
    # The test has teeth: rows bind and some risk is actually taken.
    barrier_active = info.qp.active[:, info.hard_rows :]
    assert barrier_active[feasible].any(-1).float().mean() > 0.5
    assert (p_safe[feasible] < 1).any()


@pytest.mark.parametrize("model", MODELS)
def test_safe_nominal_control_is_unchanged(model):
    scene = _approaching_scene(model, B=8)
    scene["obstacle_pos"] = scene["obstacle_pos"] + 30.0 * (scene["obstacle_pos"] - scene["robot_state"][:, None, :2])
    scene["u_nom"] = 0.5 * scene["u_nom"]
    u, info = CVaRBarrierFilter(FilterConfig(robot_model=model))(**scene)
    assert not info.qp.infeasible.any()
    torch.testing.assert_close(u, scene["u_nom"], rtol=0, atol=1e-9)


@pytest.mark.parametrize("model", MODELS)
def test_masked_obstacles_are_ignored(model):
    scene = _approaching_scene(model, B=16)
    mask = torch.ones(16, 4, dtype=torch.bool)
    mask[:, 0] = False  # the nearest, in the way of u_nom
    beta = scene["beta"].clone()
    beta[:, 0] = 0.0
    filt = CVaRBarrierFilter(FilterConfig(robot_model=model))
    u, _ = filt(**{**scene, "obstacle_mask": mask, "beta": beta})
    reduced = {
        k: v[:, 1:] if k in ("obstacle_pos", "obstacle_radius", "obstacle_mask", "beta", "delta_r") else v
        for k, v in scene.items()
    }
    reduced["gmm"] = constant_velocity_gmm(scene["gmm"].means[:, 1:, 0])
    u_reduced, _ = filt(**reduced)
    torch.testing.assert_close(u, u_reduced)


def test_deterministic_mode_is_the_standard_cbf():
    # One obstacle, a box too large to bind: the CBF-QP is the projection onto one half-space.
    scene = _approaching_scene("single_integrator", B=16, K=1)
    cfg = FilterConfig(risk="deterministic", input_set="box", v_max=100.0, alpha=0.7)
    u, info = CVaRBarrierFilter(cfg)(**{**scene, "beta": None})
    assert info.G.shape == (16, 1, 2)
    d = scene["robot_state"][:, :2] - scene["obstacle_pos"][:, 0]
    R = 0.3 + 0.4 + scene["delta_r"][:, 0]
    v = scene["gmm"].mean()[:, 0]
    # 2 d^T (u - v) + alpha h >= 0  <=>  a^T u <= b with a = -2 d, b = -2 d^T v + alpha h.
    a = -2 * d
    b = -2 * (d * v).sum(-1) + 0.7 * (d.square().sum(-1) - R**2)
    excess = ((a * scene["u_nom"]).sum(-1) - b).clamp_min(0)
    expected = scene["u_nom"] - (excess / a.square().sum(-1))[:, None] * a
    assert (excess > 0).any()
    torch.testing.assert_close(u, expected)


def test_deterministic_per_mode_rows():
    scene = _approaching_scene("unicycle", B=8, K=3)
    u, info = CVaRBarrierFilter(FilterConfig(robot_model="unicycle", risk="deterministic", deterministic_rows="modes"))(
        **scene
    )
    assert info.G.shape == (8, 9, 2) and info.hard_rows == 0 and info.lb is not None


@pytest.mark.parametrize("model", MODELS)
def test_gradients_match_finite_differences(model):
    scene = _approaching_scene(model, B=4, K=2, seed=3)
    filt = CVaRBarrierFilter(FilterConfig(robot_model=model))
    _, info = filt(**scene)
    assert info.qp.active[:, info.hard_rows :].any(-1).all() and not info.qp.infeasible.any()
    inputs = tuple(scene[k].clone().requires_grad_(True) for k in ("u_nom", "beta", "delta_r"))

    def f(u_nom, beta, delta_r):
        return filt(**{**scene, "u_nom": u_nom, "beta": beta, "delta_r": delta_r})[0]

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5)
    u = f(*inputs)
    grads = torch.autograd.grad(u.sum(), inputs)
    for g in grads:
        assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_surrounded_robot_is_flagged_with_finite_gradients():
    # Eight obstacles closing in from every side: no control satisfies all rows.
    B, K = 2, 8
    angle = 2 * math.pi * torch.arange(K, dtype=F64) / K
    ring = torch.stack((angle.cos(), angle.sin()), -1)
    scene = {
        "robot_state": torch.zeros(B, 3, dtype=F64),
        "obstacle_pos": 1.5 * ring.expand(B, K, 2),
        "obstacle_radius": torch.full((B, K), 0.4, dtype=F64),
        "obstacle_mask": torch.ones(B, K, dtype=torch.bool),
        "gmm": constant_velocity_gmm(-1.0 * ring.expand(B, K, 2)),
        "u_nom": torch.tensor([[1.0, 0.0], [0.0, -0.5]], dtype=F64, requires_grad=True),
        "beta": torch.full((B, K), 0.05, dtype=F64, requires_grad=True),
        "delta_r": torch.full((B, K), 0.1, dtype=F64, requires_grad=True),
    }
    u, info = CVaRBarrierFilter()(**scene)
    assert info.qp.infeasible.all() and torch.isfinite(u).all()
    grads = torch.autograd.grad(u.sum(), (scene["u_nom"], scene["beta"], scene["delta_r"]), allow_unused=True)
    assert all(g is None or torch.isfinite(g).all() for g in grads)


def test_inference_mode_and_float32():
    scene = _approaching_scene("single_integrator", B=8, dtype=torch.float32)
    filt = CVaRBarrierFilter()
    with torch.inference_mode():
        u, info = filt(**scene)
    assert u.dtype == torch.float32 and not u.requires_grad
    u_grad, _ = filt(**{**scene, "u_nom": scene["u_nom"].clone().requires_grad_(True)})
    torch.testing.assert_close(u, u_grad.detach())
    assert (u.norm(dim=-1) <= 1.5 + 1e-5).all()  # inscribed polygon: speed limit holds


def test_piqp_agrees_with_active_set():
    scene = _approaching_scene("single_integrator", B=16)
    u_as, info_as = CVaRBarrierFilter(FilterConfig(solver="active_set"))(**scene)
    u_pi, info_pi = CVaRBarrierFilter(FilterConfig(solver="piqp"))(**scene)
    feasible = ~info_as.qp.infeasible
    assert (info_pi.qp.infeasible == info_as.qp.infeasible).all()
    torch.testing.assert_close(u_pi[feasible], u_as[feasible], atol=1e-5, rtol=0)


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"robot_model": "bicycle"}, "robot_model must be one of"),
        ({"alpha": 0.0}, "alpha must be > 0"),
        ({"beta_max": 1.0}, r"beta_max must lie in \(0, 1\)"),
        ({"polygon_sides": 2}, "polygon_sides must be >= 3"),
        ({"risk": "robust"}, "risk must be one of"),
        ({"delta_r_max": -1.0}, "delta_r_max must be >= 0"),
    ],
)
def test_config_validation(overrides, match):
    with pytest.raises(ValueError, match=match):
        FilterConfig(**overrides)


def test_cvar_needs_beta():
    scene = _approaching_scene("single_integrator", B=2)
    with pytest.raises(ValueError, match="needs beta"):
        CVaRBarrierFilter()(**{**scene, "beta": None})
