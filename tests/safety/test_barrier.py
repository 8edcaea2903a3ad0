import math

import pytest
import torch
from scipy import stats

from marl_crowd.safety.barrier import (
    barrier_gradient,
    barrier_value,
    box_input_bounds,
    cbf_barrier_rows,
    control_point,
    cvar_barrier_rows,
    lie_derivative,
    polygon_input_rows,
)
from marl_crowd.safety.cvar import gaussian_cvar
from marl_crowd.safety.gmm import GaussianMixture, constant_velocity_gmm

F64 = torch.float64


def _c(beta):
    return stats.norm.pdf(stats.norm.ppf(beta)) / beta


def test_single_integrator_rows_hand_computed():
    # Robot at the origin, obstacle at (2, 0) moving towards it at 1 m/s; R = 0.3 + 0.4 + 0.3 = 1,
    # h = 4 - 1 = 3, grad = (-4, 0), L_g h = (-4, 0), -grad^T mu = -4, sigma^H = 0.2 * 4 = 0.8.
    # Row: -4 u_x - 4 + 3 - c(0.1) 0.8 >= 0, i.e. 4 u_x <= -1 - 0.8 c(0.1).
    point, g = control_point(torch.tensor([[0.0, 0.0, 1.0]], dtype=F64), "single_integrator")
    gmm = GaussianMixture(
        torch.ones(1, 1, 1, dtype=F64),
        torch.tensor([[[[-1.0, 0.0]]]], dtype=F64),
        stds=torch.full((1, 1, 1), 0.2, dtype=F64),
    )
    G, h = cvar_barrier_rows(
        point,
        g,
        torch.tensor([[[2.0, 0.0]]], dtype=F64),
        torch.tensor([[0.4]], dtype=F64),
        gmm,
        beta=torch.tensor([[0.1]], dtype=F64),
        delta_r=torch.tensor([[0.3]], dtype=F64),
        robot_radius=0.3,
        alpha=1.0,
    )
    torch.testing.assert_close(G, torch.tensor([[[4.0, 0.0]]], dtype=F64))
    torch.testing.assert_close(h, torch.tensor([[-1.0 - 0.8 * _c(0.1)]], dtype=F64))


def test_unicycle_rows_hand_computed():
    # Heading +y, look-ahead point (0, 0.2), g = [[0, -0.2], [1, 0]].
    # Obstacle 0 ahead at (0, 2.2): R = 1, h = 3, grad = (0, -4), L_g h = (-4, 0); full covariance
    # diag(0.04, 0.09) gives sigma^H = sqrt(16 * 0.09) = 1.2; mean (0.5, -1) gives -grad^T mu = -4.
    # Obstacle 1 beside at (1, 0.2), static, zero covariance: grad = (-2, 0), L_g h = (0, 0.4), h = 0.
    point, g = control_point(torch.tensor([[0.0, 0.0, math.pi / 2]], dtype=F64), "unicycle", lookahead=0.2)
    torch.testing.assert_close(point, torch.tensor([[0.0, 0.2]], dtype=F64))
    cov = torch.zeros(1, 2, 1, 2, 2, dtype=F64)
    cov[0, 0, 0] = torch.diag(torch.tensor([0.04, 0.09], dtype=F64))
    means = torch.tensor([[[[0.5, -1.0]], [[0.0, 0.0]]]], dtype=F64)
    gmm = GaussianMixture(torch.ones(1, 2, 1, dtype=F64), means, covariances=cov)
    G, h = cvar_barrier_rows(
        point,
        g,
        torch.tensor([[[0.0, 2.2], [1.0, 0.2]]], dtype=F64),
        torch.tensor([[0.7, 0.7]], dtype=F64),
        gmm,
        beta=torch.tensor([[0.2, 0.1]], dtype=F64),
        robot_radius=0.3,
        alpha=2.0,
    )
    torch.testing.assert_close(G, torch.tensor([[[4.0, 0.0], [0.0, -0.4]]], dtype=F64), atol=1e-12, rtol=0)
    torch.testing.assert_close(
        h, torch.tensor([[-4.0 + 2.0 * 3.0 - 1.2 * _c(0.2), 0.0]], dtype=F64), atol=1e-12, rtol=0
    )


def _unicycle_dynamics(state, u):
    return torch.stack((u[:, 0] * state[:, 2].cos(), u[:, 0] * state[:, 2].sin(), u[:, 1]), -1)


def test_unicycle_lie_derivative_matches_finite_differences():
    gen = torch.Generator().manual_seed(0)
    state = torch.randn(16, 3, generator=gen, dtype=F64) * torch.tensor([2.0, 2.0, 3.0], dtype=F64)
    u = torch.randn(16, 2, generator=gen, dtype=F64)
    obstacles = torch.randn(16, 4, 2, generator=gen, dtype=F64) * 3
    radius = torch.rand(16, 4, generator=gen, dtype=F64)
    eps = 1e-6
    xdot = _unicycle_dynamics(state, u)
    plus, _ = control_point(state + eps * xdot, "unicycle", 0.3)
    minus, _ = control_point(state - eps * xdot, "unicycle", 0.3)
    point, g = control_point(state, "unicycle", 0.3)
    torch.testing.assert_close((g @ u[..., None]).squeeze(-1), (plus - minus) / (2 * eps), rtol=1e-7, atol=1e-8)
    hdot = (barrier_value(plus, obstacles, radius) - barrier_value(minus, obstacles, radius)) / (2 * eps)
    lie = lie_derivative(barrier_gradient(point, obstacles), g)
    torch.testing.assert_close((lie * u[:, None]).sum(-1), hdot, rtol=1e-6, atol=1e-6)


def _random_scene(B=8, K=5, seed=0, dtype=F64):
    gen = torch.Generator().manual_seed(seed)
    state = torch.randn(B, 3, generator=gen, dtype=dtype)
    obstacles = state[:, None, :2] + 3 * torch.randn(B, K, 2, generator=gen, dtype=dtype)
    radius = torch.full((B, K), 0.4, dtype=dtype)
    gmm = constant_velocity_gmm(torch.randn(B, K, 2, generator=gen, dtype=dtype))
    beta = 0.5 * torch.rand(B, K, generator=gen, dtype=dtype).softmax(-1) * 0.99
    delta_r = torch.rand(B, K, generator=gen, dtype=dtype) * 0.5
    return state, obstacles, radius, gmm, beta, delta_r, gen


@pytest.mark.parametrize("model", ["single_integrator", "unicycle"])
def test_row_slack_is_the_mode_cvar(model):
    state, obstacles, radius, gmm, beta, delta_r, gen = _random_scene()
    point, g = control_point(state, model, 0.2)
    G, h = cvar_barrier_rows(point, g, obstacles, radius, gmm, beta, delta_r, alpha=1.5)
    B, K, M = gmm.weights.shape
    assert G.shape == (B, K * M, 2) and h.shape == (B, K * M)
    u = torch.randn(B, 2, generator=gen, dtype=F64)
    slack = h - (G @ u[..., None]).squeeze(-1)
    # Independent loop over rows: mu^H and sigma^H from the paper's eq. 16 written out.
    for b in range(B):
        for k in range(K):
            d = point[b] - obstacles[b, k]
            R = 0.3 + radius[b, k] + delta_r[b, k]
            for m in range(M):
                mu_h = 2 * d @ (g[b] @ u[b]) - 2 * d @ gmm.means[b, k, m] + 1.5 * (d @ d - R**2)
                sigma_h = 2 * gmm.stds[b, k, m] * d.norm()
                torch.testing.assert_close(slack[b, k * M + m], gaussian_cvar(mu_h, sigma_h, beta[b, k]))


@pytest.mark.parametrize("model", ["single_integrator", "unicycle"])
def test_smooth_max_row_is_the_smooth_minimum_of_the_mode_rows(model):
    """The code's collapse: one row per obstacle with the modes' G and offset -tau logsumexp(-h_m / tau),
    between the strictest mode row's offset minus tau log M and that offset."""
    state, obstacles, radius, gmm, beta, delta_r, _ = _random_scene()
    point, g = control_point(state, model, 0.2)
    G, h = cvar_barrier_rows(point, g, obstacles, radius, gmm, beta, delta_r)
    Gs, hs = cvar_barrier_rows(point, g, obstacles, radius, gmm, beta, delta_r, mode_rows="smooth_max", temperature=0.1)
    B, K, M = gmm.weights.shape
    assert Gs.shape == (B, K, 2) and hs.shape == (B, K)
    per_mode = h.view(B, K, M)
    torch.testing.assert_close(Gs, G.view(B, K, M, 2)[:, :, 0])  # the modes' rows are parallel
    for b in range(B):
        for k in range(K):
            low = min(float(x) for x in per_mode[b, k])  # shifted, so that exp does not underflow
            expected = low - 0.1 * math.log(sum(math.exp(-(float(x) - low) / 0.1) for x in per_mode[b, k]))
            assert hs[b, k].item() == pytest.approx(expected, rel=1e-9, abs=1e-9)
    strictest = per_mode.amin(-1)
    assert bool((hs <= strictest + 1e-12).all()) and bool((hs >= strictest - 0.1 * math.log(M) - 1e-12).all())
    with pytest.raises(ValueError, match="mode_rows must be one of"):
        cvar_barrier_rows(point, g, obstacles, radius, gmm, beta, delta_r, mode_rows="max")
    with pytest.raises(ValueError, match="temperature must be > 0"):
        cvar_barrier_rows(point, g, obstacles, radius, gmm, beta, delta_r, mode_rows="smooth_max", temperature=0.0)


def test_sampled_rows_approach_closed_form():
    state, obstacles, radius, gmm, beta, delta_r, gen = _random_scene(B=4, K=3)
    point, g = control_point(state, "single_integrator")
    G, h = cvar_barrier_rows(point, g, obstacles, radius, gmm, beta, delta_r)
    Gs, hs = cvar_barrier_rows(point, g, obstacles, radius, gmm, beta, delta_r, n_samples=200_000, generator=gen)
    torch.testing.assert_close(Gs, G)
    # sigma^H is a few m^2/s here; the estimate's error is ~ sigma^H / sqrt(beta N).
    torch.testing.assert_close(hs, h, atol=0.05, rtol=0.0)


def test_deterministic_rows_are_sigma_zero():
    state, obstacles, radius, gmm, beta, delta_r, _ = _random_scene()
    point, g = control_point(state, "unicycle", 0.2)
    zero_std = GaussianMixture(gmm.weights, gmm.means, stds=torch.zeros_like(gmm.stds))
    G_cvar, h_cvar = cvar_barrier_rows(point, g, obstacles, radius, zero_std, beta, delta_r)
    G_modes, h_modes = cbf_barrier_rows(point, g, obstacles, radius, gmm.means, delta_r)
    torch.testing.assert_close(G_modes, G_cvar)
    torch.testing.assert_close(h_modes, h_cvar)
    G_mean, h_mean = cbf_barrier_rows(point, g, obstacles, radius, gmm.mean(), delta_r, alpha=1.0)
    assert G_mean.shape == (8, 5, 2) and h_mean.shape == (8, 5)
    # Standard CBF: 2 d^T (g u - v) + alpha h >= 0 with v the predicted (mixture-mean) velocity.
    d = point[:, None] - obstacles
    R = 0.3 + radius + delta_r
    torch.testing.assert_close(G_mean, -2 * torch.einsum("bki,bij->bkj", d, g))
    torch.testing.assert_close(h_mean, -2 * (d * gmm.mean()).sum(-1) + d.square().sum(-1) - R**2)


def test_masked_obstacles_give_padding_rows_and_finite_gradients():
    state, obstacles, radius, gmm, beta, delta_r, _ = _random_scene()
    mask = torch.rand(8, 5, generator=torch.Generator().manual_seed(5)) < 0.5
    beta = torch.where(mask, beta, 0.0).requires_grad_(True)  # beta = 0 is allowed where inactive
    point, g = control_point(state, "single_integrator")
    G, h = cvar_barrier_rows(point, g, obstacles, radius, gmm, beta, delta_r, mask=mask)
    rows = mask.repeat_interleave(3, dim=1)
    assert (G[~rows] == 0).all() and (h[~rows] == 1).all()
    G_all, h_all = cvar_barrier_rows(point, g, obstacles, radius, gmm, torch.where(mask, beta, 0.01), delta_r)
    torch.testing.assert_close(h[rows], h_all[rows])
    h.sum().backward()
    assert torch.isfinite(beta.grad).all() and (beta.grad[~mask] == 0).all()


def _call(**overrides):
    state, obstacles, radius, gmm, beta, delta_r, _ = _random_scene(B=2, K=3)
    point, g = control_point(state, "single_integrator")
    kwargs = {"beta": beta, "delta_r": delta_r}
    kwargs.update(overrides)
    return cvar_barrier_rows(point, g, obstacles, radius, gmm, **kwargs)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (
            {"beta": torch.tensor([[0.0, 0.1, 0.1], [0.1, 0.1, 0.1]], dtype=F64)},
            r"beta \(of an active obstacle\) must lie in the open interval",
        ),
        ({"beta": torch.tensor([[0.1, 0.1, 1.0], [0.1, 0.1, 0.1]], dtype=F64)}, "open interval"),
        ({"beta": torch.full((2, 3), 0.2, dtype=F64)}, r"sum of beta .* must be <= beta_max = 0.5"),
        ({"beta": torch.full((2, 3), 0.2, dtype=F64), "beta_max": 0.3}, "beta_max = 0.3"),
        ({"delta_r": torch.full((2, 3), -0.1, dtype=F64)}, r"delta_r must lie in \[0, delta_r_max\]"),
        ({"delta_r": torch.full((2, 3), 1.06, dtype=F64)}, "delta_r must lie in"),  # > 1.5 (0.3 + 0.4)
        ({"delta_r": torch.full((2, 3), 0.6, dtype=F64), "delta_r_max": 0.5}, "delta_r must lie in"),
        ({"alpha": 0.0}, "alpha must be > 0"),
        ({"beta": torch.full((2, 2), 0.1, dtype=F64)}, r"beta must have shape \(2, 3\)"),
        ({"mask": torch.ones(2, 3)}, "mask must be a bool tensor"),
    ],
)
def test_validation_errors(overrides, match):
    with pytest.raises(ValueError, match=match):
        _call(**overrides)


def test_validation_accepts_boundary_and_masked_values():
    mask = torch.tensor([[True, True, False], [True, False, False]])
    beta = torch.tensor([[0.25, 0.25, 0.0], [0.5, 0.9, 0.0]], dtype=F64)  # sums of active: 0.5, 0.5
    delta_r = torch.tensor([[0.0, 1.05, 7.0], [1.05, -1.0, 0.0]], dtype=F64)
    _call(beta=beta, delta_r=delta_r, mask=mask)


def test_shape_errors():
    state, obstacles, radius, gmm, beta, delta_r, _ = _random_scene(B=2, K=3)
    point, g = control_point(state, "single_integrator")
    with pytest.raises(ValueError, match="obstacle_radius must have shape"):
        cvar_barrier_rows(point, g, obstacles, radius[:, :2], gmm, beta)
    with pytest.raises(ValueError, match="gmm batch shape"):
        cvar_barrier_rows(point, g, obstacles[:, :2], radius[:, :2], gmm, beta[:, :2])
    with pytest.raises(ValueError, match="obstacle_velocity must have shape"):
        cbf_barrier_rows(point, g, obstacles, radius, torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match=r"robot_state must have shape \(B, 3\)"):
        control_point(torch.zeros(2, 2), "unicycle")
    with pytest.raises(ValueError, match="model must be"):
        control_point(torch.zeros(2, 3), "bicycle")


@pytest.mark.parametrize("n_sides", [4, 7, 32])
def test_polygon_is_inscribed(n_sides):
    G, h = polygon_input_rows(1.5, n_sides, batch_size=3, dtype=F64)
    assert G.shape == (3, n_sides, 2) and h.shape == (3, n_sides)
    angle = 2 * math.pi * torch.arange(n_sides, dtype=F64) / n_sides
    vertices = 1.5 * torch.stack((angle.cos(), angle.sin()), -1)
    slack = h[0] - vertices @ G[0].T  # (vertex, row)
    assert (slack >= -1e-12).all()
    assert ((slack.abs() < 1e-12).sum(-1) == 2).all()  # each vertex on two faces
    u = 2 * torch.rand(10_000, 2, generator=torch.Generator().manual_seed(0), dtype=F64) - 1
    inside = ((u * 1.5) @ G[0].T <= h[0]).all(-1)
    assert (u[inside].norm(dim=-1) <= 1.0 + 1e-12).all()


def test_box_bounds():
    lb, ub = box_input_bounds("unicycle", 1.5, 0.7, batch_size=2)
    torch.testing.assert_close(ub, torch.tensor([[1.5, 0.7]]).expand(2, 2))
    torch.testing.assert_close(lb, -ub)
    lb, ub = box_input_bounds("single_integrator", 1.5, 0.7, batch_size=1, dtype=F64)
    torch.testing.assert_close(ub, torch.tensor([[1.5, 1.5]], dtype=F64))
