"""Adaptive-CVaR-BF: the most conservative feasible risk level of a grid, in one batched QP solve."""

import math

import pytest
import torch

import marl_crowd
from marl_crowd.controllers import controller_context
from marl_crowd.evaluation import run_protocol
from marl_crowd.policies.observation import split_observation
from marl_crowd.policies.robots import CONTROLLERS, FilteredGoalSeeking, register_controller
from marl_crowd.policies.robots.adaptive_cvar import (
    DEFAULT_BETA_GRID,
    AdaptiveCVaRGoalSeeking,
    adaptive_cvar_bf,
    collision_cone_barrier,
    distance_barrier,
)
from marl_crowd.safety.cvar import cvar_coefficient

MODELS = ("single_integrator", "unicycle")


def crowd_scenes(model, barrier="distance", worlds=96, steps=60, seed=3, pedestrians=30, **world_options):
    """Observations of real crowd scenes (K = 3 slots), as the adaptive controller drives through them."""
    world = marl_crowd.make_world(
        worlds, seed=seed, robot_model=model, num_obstacles=3, num_pedestrians=pedestrians, **world_options
    )
    context = controller_context(world)
    controller = AdaptiveCVaRGoalSeeking(context, barrier=barrier)
    obs = world.reset()
    for _ in range(steps):
        flat = obs.reshape(-1, obs.shape[-1])
        u = controller(flat)
        yield flat, u, controller, context
        obs = world.step(u.reshape(worlds, world.num_robots, 2)).observations


def first_feasible(feasible):
    """Index of the smallest feasible grid value per robot, the last one where none is."""
    return torch.where(feasible.any(1), feasible.to(torch.uint8).argmax(1), feasible.shape[1] - 1)


@pytest.mark.parametrize("model", MODELS)
def test_chosen_beta_is_the_most_conservative_feasible_one_by_brute_force(model):
    # Smaller beta = a larger lower tail of H = a stricter row: c(beta) decreases in beta.
    grid = torch.tensor(DEFAULT_BETA_GRID, dtype=torch.float64)
    assert bool((cvar_coefficient(grid).diff() < 0).all())
    singles = None
    chosen_counts = torch.zeros(len(DEFAULT_BETA_GRID), dtype=torch.long)
    none_feasible = 0
    for obs, u, controller, context in crowd_scenes(model):
        if singles is None:  # one CVaR-BF-QP per beta, each solved on its own
            singles = [FilteredGoalSeeking(context, beta=b) for b in DEFAULT_BETA_GRID]
        controls, feasible = [], []
        for single in singles:
            controls.append(single(obs))
            feasible.append(~single.safety_pass.infeasible)
        controls, feasible = torch.stack(controls, 1), torch.stack(feasible, 1)
        expected = first_feasible(feasible)
        rows = torch.arange(obs.shape[0])
        assert torch.equal(controller.grid_index, expected)
        assert torch.equal(controller.grid_feasible, feasible)
        assert torch.equal(controller.chosen_beta, grid.float()[expected])
        assert torch.equal(u, controls[rows, expected])  # the chosen single solve's control, bit for bit
        layer = controller.safety_pass
        assert torch.equal(layer.infeasible, ~feasible.any(1))
        assert torch.equal(layer.u_safe, u) and torch.equal(layer.u_nom, singles[0].safety_pass.u_nom)
        # beta per observed slot: the chosen total split uniformly; empty slots 0
        seen = layer.observed.any(-1)
        assert torch.allclose(layer.beta[seen].sum(-1), controller.chosen_beta[seen], rtol=1e-6)
        assert bool((layer.beta[~split_observation(obs, context.layout).obstacle_mask] == 0).all())
        chosen_counts += torch.bincount(expected, minlength=len(DEFAULT_BETA_GRID))
        none_feasible += int((~feasible.any(1)).sum())
    # the 5760 robot-steps exercise the rule: many grid values chosen, and steps with none feasible
    assert int((chosen_counts > 0).sum()) >= 6 and chosen_counts[1:-1].sum() >= 20 and none_feasible > 0


def test_robot_slots_take_the_robots_gmm_as_in_cvar_bf_qp():
    """With other robots in their own slots (predicted by the tighter robot GMM), the chosen grid value's
    control is still that single CVaR-BF-QP's, bit for bit -- so both layers model robots alike."""
    tighter_than_pedestrians = 0
    for obs, u, controller, context in crowd_scenes(
        "single_integrator", worlds=24, steps=40, num_robots=3, num_robot_obstacles=1, robot_gmm_stds=(0.01, 0.02, 0.02)
    ):
        singles = [FilteredGoalSeeking(context, beta=b) for b in DEFAULT_BETA_GRID]
        controls = torch.stack([single(obs) for single in singles], 1)
        assert torch.equal(u, controls[torch.arange(obs.shape[0]), controller.grid_index])
        tighter_than_pedestrians += int(context.robot_gmm.stds[0] < context.gmm.stds[0])
    assert tighter_than_pedestrians == 40


@pytest.mark.parametrize("model", MODELS)
def test_collision_cone_grid_matches_one_solve_per_beta(model):
    counts = torch.zeros(len(DEFAULT_BETA_GRID), dtype=torch.long)
    singles = None
    for obs, u, controller, context in crowd_scenes(model, barrier="collision_cone", worlds=64, steps=50, seed=5):
        if singles is None:
            singles = [
                AdaptiveCVaRGoalSeeking(context, barrier="collision_cone", beta_grid=(b,)) for b in DEFAULT_BETA_GRID
            ]
        controls = torch.stack([single(obs) for single in singles], 1)
        feasible = torch.stack([~single.safety_pass.infeasible for single in singles], 1)
        expected = first_feasible(feasible)
        assert torch.equal(controller.grid_index, expected)
        assert torch.equal(u, controls[torch.arange(obs.shape[0]), expected])
        counts += torch.bincount(expected, minlength=len(DEFAULT_BETA_GRID))
    assert counts[1:-1].sum() >= 10 and counts[-1] > 0


def their_h_dist_cone(p, p_o, v_r, v_o, radius, v_obs_est=1.0, rate=10.0):
    """A scalar transcription of their h_dist_cone / collision_cone_value (numpy branch)."""
    p_rel, v_rel = [p_o[0] - p[0], p_o[1] - p[1]], [v_o[0] - v_r[0], v_o[1] - v_r[1]]
    n_p, n_v = math.hypot(*p_rel), math.hypot(*v_rel)
    dot = 0.0 if n_p < 1e-5 or n_v < 1e-5 else (p_rel[0] * v_rel[0] + p_rel[1] * v_rel[1]) / (n_p * n_v)
    h_dist = (p[0] - p_o[0]) ** 2 + (p[1] - p_o[1]) ** 2 - radius**2
    w = math.hypot(*v_o) / v_obs_est
    return h_dist - radius**2 * w * (1.0 / rate) * math.log(1 + math.exp(-rate * dot))


def test_collision_cone_barrier_value_and_gradient():
    gen = torch.Generator().manual_seed(0)
    B, K = 64, 3
    point = torch.randn(B, 2, generator=gen, dtype=torch.float64) * 2
    obstacles = torch.randn(B, K, 2, generator=gen, dtype=torch.float64) * 2
    v_r = torch.randn(B, 2, generator=gen, dtype=torch.float64)
    v_o = torch.randn(B, K, 2, generator=gen, dtype=torch.float64)
    v_o[0, 0] = v_r[0]  # zero relative velocity: cosine 0
    v_o[1, 0] = 0.0  # a standing obstacle: the distance barrier
    radius = torch.rand(B, K, generator=gen, dtype=torch.float64) + 0.3
    value, grad = collision_cone_barrier(point, obstacles, radius, v_r, v_o, rate=10.0, speed=1.3)
    for b in range(B):
        for k in range(K):
            expected = their_h_dist_cone(
                point[b].tolist(),
                obstacles[b, k].tolist(),
                v_r[b].tolist(),
                v_o[b, k].tolist(),
                radius[b, k].item(),
                v_obs_est=1.3,
            )
            assert value[b, k].item() == pytest.approx(expected, rel=1e-12, abs=1e-12)
    # the gradient in p (velocities held): autograd of the value
    p = point.clone().requires_grad_(True)
    auto = torch.autograd.grad(collision_cone_barrier(p, obstacles, radius, v_r, v_o, 10.0, 1.3)[0].sum(), p)[0]
    ok = torch.ones(B, K, dtype=torch.bool)
    ok[0, 0] = False  # at the clamp the gradient of the cosine is 0 by definition
    per_obstacle = torch.stack(
        [
            torch.autograd.grad(collision_cone_barrier(p, obstacles, radius, v_r, v_o, 10.0, 1.3)[0][:, k].sum(), p)[0]
            for k in range(K)
        ],
        1,
    )
    assert torch.allclose(grad[ok], per_obstacle[ok], atol=1e-10)
    assert torch.allclose(auto, per_obstacle.sum(1))
    # a standing obstacle is the distance barrier
    d_value, d_grad = distance_barrier(point, obstacles, radius)
    assert torch.allclose(value[1, 0], d_value[1, 0]) and torch.allclose(grad[1, 0], d_grad[1, 0])
    # head-on inflates R^2 by about 1 + w, receding by almost nothing
    p0, o0 = torch.zeros(1, 2, dtype=torch.float64), torch.tensor([[[2.0, 0.0]]], dtype=torch.float64)
    r0, still = torch.ones(1, 1, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64)
    toward, away = torch.tensor([[[-1.0, 0.0]]], dtype=torch.float64), torch.tensor([[[1.0, 0.0]]], dtype=torch.float64)
    assert collision_cone_barrier(p0, o0, r0, still, toward)[0].item() == pytest.approx(4 - 1 - 1, abs=1e-4)
    assert collision_cone_barrier(p0, o0, r0, still, away)[0].item() == pytest.approx(4 - 1, abs=1e-4)


def test_beta_grid_is_an_option_and_is_validated():
    world = marl_crowd.make_world(4, seed=1, num_obstacles=3, num_pedestrians=8)
    context = controller_context(world)
    obs = world.reset().reshape(4, -1)
    controller = adaptive_cvar_bf(context, beta_grid=[0.1, 0.3])
    assert controller.beta_grid == (0.1, 0.3)
    controller(obs)
    assert controller.grid_feasible.shape == (4, 2)
    assert bool(torch.isin(controller.chosen_beta, torch.tensor([0.1, 0.3])).all())
    assert controller.config.beta_max == 0.3
    for bad in ([], [0.0, 0.2], [0.2, 1.0], [0.2, 0.1], [0.2, 0.2], 0.1, "0.1", [True]):
        with pytest.raises(ValueError, match=r"beta_grid.*increasing.*\(0, 1\)"):
            adaptive_cvar_bf(context, beta_grid=bad)
    with pytest.raises(ValueError, match="barrier must be one of"):
        adaptive_cvar_bf(context, barrier="cone")
    with pytest.raises(ValueError, match="unknown adaptive_cvar_bf option.*beta_grid"):
        adaptive_cvar_bf(context, beta=0.1)
    with pytest.raises(ValueError, match="delta_r"):
        adaptive_cvar_bf(context, delta_r=-0.1)
    with pytest.raises(ValueError, match="FilterConfig.alpha"):
        adaptive_cvar_bf(context, alpha=0.0)
    assert adaptive_cvar_bf(context, alpha=1.0, solver="piqp", input_set="box").config.solver == "piqp"


@pytest.fixture
def registered():
    had = CONTROLLERS.get("adaptive_cvar_bf")
    register_controller("adaptive_cvar_bf", adaptive_cvar_bf, overwrite=True)
    yield "adaptive_cvar_bf"
    if had is None:
        CONTROLLERS.pop("adaptive_cvar_bf", None)
    else:
        CONTROLLERS["adaptive_cvar_bf"] = had


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("barrier", ("distance", "collision_cone"))
def test_both_robot_models_through_the_evaluation_protocol(registered, model, barrier):
    options = {"robot_model": model, "num_obstacles": 3, "num_pedestrians": 10, "max_steps": 80}
    worlds = [marl_crowd.make_world(4, seed=seed, **options) for seed in (0, 1)]
    controller = marl_crowd.make_controller(registered, worlds[0], barrier=barrier)
    assert isinstance(controller, AdaptiveCVaRGoalSeeking) and controller.barrier == barrier
    runs = run_protocol(controller, worlds, name=registered)
    assert len(runs) == 2
    for run in runs:
        assert 0 <= run["infeasible_rate"] <= 100
        assert 0.05 - 1e-6 <= run["mean_beta"] <= 0.5 + 1e-6  # the chosen total beta of each step
        assert run["mean_delta_r"] == 0.0
        assert run["success_rate"] + run["collision_rate"] + run["timeout_rate"] == pytest.approx(100.0)


def test_deterministic():
    def rollout():
        world = marl_crowd.make_world(16, seed=7, robot_model="unicycle", num_obstacles=3, num_pedestrians=12)
        controller = adaptive_cvar_bf(controller_context(world), barrier="collision_cone")
        obs, out = world.reset(), []
        for _ in range(25):
            u = controller(obs.reshape(16, -1))
            out.append((u, controller.safety_pass.beta, controller.safety_pass.infeasible, controller.grid_feasible))
            obs = world.step(u.reshape(16, 1, 2)).observations
        return out

    first, second = rollout(), rollout()
    for a, b in zip(first, second, strict=True):
        assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    # the same batch twice to one controller: the same answer (no memory)
    world = marl_crowd.make_world(8, seed=2, num_obstacles=3, num_pedestrians=12)
    controller = adaptive_cvar_bf(controller_context(world))
    obs = world.reset().reshape(8, -1)
    assert torch.equal(controller(obs), controller(obs))
    controller.reset(torch.ones(8, dtype=torch.bool))
