"""BarrierNet: per-obstacle class-K gains in the barrier rows, the actor's gain heads learning
through the CBF-QP, and its exported policy as a controller."""

import math

import pytest
import torch
from rsl_rl.utils import resolve_class
from tensordict import TensorDict

from marl_crowd.evaluation import evaluate
from marl_crowd.policies.actors.barriernet import GAIN_MAX, GAIN_MIN, BarrierNetActor
from marl_crowd.policies.observation import ObservationLayout
from marl_crowd.safety import CVaRBarrierFilter
from marl_crowd.safety.barrier import DEFAULT_ALPHA, cbf_barrier_rows, control_point, cvar_barrier_rows
from marl_crowd.safety.filter import FilterConfig
from marl_crowd.safety.gmm import constant_velocity_gmm
from marl_crowd.training import TrainConfig, make_runner, num_actions, rsl_rl_config

SMALL = {"num_envs": 32, "steps_per_env": 8, "num_mini_batches": 2, "num_learning_epochs": 2, "hidden_dims": (32, 32)}
F64 = torch.float64


def scene(batch=5, k=3, dtype=F64, seed=0):
    """Robots at random states with K obstacles 1-3 m away walking roughly towards them."""
    gen = torch.Generator().manual_seed(seed)
    state = torch.randn(batch, 3, generator=gen, dtype=dtype)
    angle = 2 * math.pi * torch.rand(batch, k, generator=gen, dtype=dtype)
    distance = 1.0 + 2.0 * torch.rand(batch, k, generator=gen, dtype=dtype)
    direction = torch.stack([angle.cos(), angle.sin()], -1)
    pos = state[:, None, :2] + distance[..., None] * direction
    vel = -0.8 * direction + 0.2 * torch.randn(batch, k, 2, generator=gen, dtype=dtype)
    radius = torch.full((batch, k), 0.4, dtype=dtype)
    mask = torch.rand(batch, k, generator=gen) < 0.8
    return state, pos, vel, radius, mask


# -- the barrier rows with one gain per obstacle ------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("model", ["single_integrator", "unicycle"])
def test_per_obstacle_gains_equal_to_alpha_give_the_scalar_rows_bit_for_bit(dtype, model):
    state, pos, vel, radius, mask = scene(dtype=dtype)
    point, g = control_point(state, model)
    gmm = constant_velocity_gmm(vel)
    beta = torch.full(mask.shape, 0.1, dtype=dtype)
    gains = torch.full(mask.shape, DEFAULT_ALPHA, dtype=dtype)
    for scalar, tensor in [
        (
            cbf_barrier_rows(point, g, pos, radius, vel, mask=mask),
            cbf_barrier_rows(point, g, pos, radius, vel, mask=mask, alpha=gains),
        ),
        (
            cvar_barrier_rows(point, g, pos, radius, gmm, beta, mask=mask),
            cvar_barrier_rows(point, g, pos, radius, gmm, beta, mask=mask, alpha=gains),
        ),
    ]:
        assert all(torch.equal(a, b) for a, b in zip(scalar, tensor, strict=True))


def test_each_row_takes_its_own_obstacles_gain():
    # Reference: obstacle i alone, with the scalar gain alpha_i.
    state, pos, vel, radius, mask = scene(k=3)
    point, g = control_point(state, "single_integrator")
    gains = torch.tensor([0.5, 2.0, 3.5], dtype=F64).expand(mask.shape[0], 3)
    G, h = cbf_barrier_rows(point, g, pos, radius, vel, mask=mask, alpha=gains)
    for i in range(3):
        one = slice(i, i + 1)
        G_i, h_i = cbf_barrier_rows(
            point, g, pos[:, one], radius[:, one], vel[:, one], mask=mask[:, one], alpha=float(gains[0, i])
        )
        torch.testing.assert_close(G[:, one], G_i, rtol=0, atol=0)
        torch.testing.assert_close(h[:, one], h_i, rtol=1e-15, atol=1e-15)


def test_bad_gains_are_refused():
    state, pos, vel, radius, mask = scene(k=2)
    point, g = control_point(state, "single_integrator")
    for bad, match in [
        (torch.ones(5, 3, dtype=F64), r"alpha must be a number or have shape \(5, 2\)"),
        (torch.tensor([[1.0, 0.0]], dtype=F64).expand(5, 2), "alpha must be finite and > 0"),
        (torch.tensor([[1.0, math.nan]], dtype=F64).expand(5, 2), "alpha must be finite and > 0"),
    ]:
        with pytest.raises(ValueError, match=match):
            cbf_barrier_rows(point, g, pos, radius, vel, mask=mask, alpha=bad)


def active_barrier_scene():
    """One robot heading for an obstacle that walks at it: the barrier row is active at u_nom."""
    state = torch.zeros(1, 3, dtype=F64)
    pos = torch.tensor([[[1.5, 0.2]]], dtype=F64)
    vel = torch.tensor([[[-0.8, 0.0]]], dtype=F64)
    return state, pos, vel, torch.full((1, 1), 0.4, dtype=F64), torch.ones(1, 1, dtype=torch.bool)


@pytest.mark.parametrize("solver", ["active_set", "piqp"])
def test_qp_output_gradient_in_the_gain_matches_finite_differences(solver):
    state, pos, vel, radius, mask = active_barrier_scene()
    layer = CVaRBarrierFilter(FilterConfig(risk="deterministic", solver=solver))
    gmm = constant_velocity_gmm(vel)
    u_nom = torch.tensor([[1.2, 0.0]], dtype=F64)

    def u_safe(alpha):
        return layer(state, pos, radius, mask, gmm, u_nom, alpha=alpha)[0]

    alpha = torch.tensor([[1.3]], dtype=F64, requires_grad=True)
    _, info = layer(state, pos, radius, mask, gmm, u_nom, alpha=alpha)
    assert info.qp.active[:, 32:].all(), "the barrier row must be active"
    assert torch.autograd.gradcheck(u_safe, (alpha,), eps=1e-6, atol=1e-6)
    (grad,) = torch.autograd.grad(u_safe(alpha).sum(), alpha)
    assert grad.abs().sum() > 0


# -- the actor --------------------------------------------------------------------------------


def build_actor(k=1, **overrides):
    cfg = TrainConfig(method="barriernet", world={"num_obstacles": k}, **SMALL)
    layout = ObservationLayout(k, "world", "single_integrator").to_dict()
    actor_class, actor_cfg = resolve_class({**rsl_rl_config(cfg, layout)["actor"], **overrides})
    obs = TensorDict({"policy": torch.zeros(1, ObservationLayout.from_dict(layout).size)}, batch_size=[1])
    return actor_class(obs, {"actor": ["policy"]}, "actor", num_actions(cfg), **actor_cfg).double()


def observations_near_an_obstacle(n=6, seed=0):
    gen = torch.Generator().manual_seed(seed)
    obs = torch.zeros(n, 14, dtype=F64)
    obs[:, 2:4] = torch.tensor([5.0, 0.0])  # goal straight ahead
    obs[:, 7] = 0.3
    obs[:, 8:10] = torch.tensor([1.0, 0.0]) + 0.3 * torch.randn(n, 2, generator=gen, dtype=F64)
    obs[:, 10:12] = torch.tensor([-0.8, 0.0])  # walking toward the robot
    obs[:, 12] = 0.4
    obs[:, 13] = 1.0
    return obs


def test_barriernet_trains_its_control_and_gain_heads_through_the_qp(monkeypatch, learn_and_record):
    calls = {"grad": 0}
    original = CVaRBarrierFilter.__call__

    def counting(self, *args, **kwargs):
        calls["grad"] += torch.is_grad_enabled()
        return original(self, *args, **kwargs)

    monkeypatch.setattr(CVaRBarrierFilter, "__call__", counting)
    runner, _ = make_runner(TrainConfig(method="barriernet", **SMALL))
    actor = runner.alg.get_policy()
    assert isinstance(actor, BarrierNetActor) and actor.filter.config.risk == "deterministic"
    before = [p.detach().clone() for p in actor.parameters()]
    gain_rows = torch.cat([actor.mlp[-1].weight[2:].flatten(), actor.mlp[-1].bias[2:]]).detach().clone()
    learn_and_record(runner)
    assert any(not torch.equal(a, b) for a, b in zip(before, actor.parameters(), strict=True))
    assert not torch.equal(torch.cat([actor.mlp[-1].weight[2:].flatten(), actor.mlp[-1].bias[2:]]), gain_rows)
    assert calls["grad"] > 0  # the QP ran inside PPO's loss


def test_gain_heads_get_gradient_only_when_a_barrier_row_is_active():
    actor = build_actor()
    obs = observations_near_an_obstacle()
    td = TensorDict({"policy": obs}, batch_size=[obs.shape[0]])
    actions = actor(td, stochastic_output=True).detach()
    assert actor._last[1].info.qp.active[:, 32:].any(), "the test needs an active barrier row"
    actor.zero_grad()
    actor(td, stochastic_output=True)
    actor.get_output_log_prob(actions).sum().backward()
    assert actor.mlp[-1].weight.grad[2:].abs().sum() > 0
    # the obstacle far behind the robot: no barrier row is active, the gain rows get exactly none
    far = obs.clone()
    far[:, 8:10] = torch.tensor([-15.0, 0.0])
    far[:, 10:12] = 0.0
    td = TensorDict({"policy": far}, batch_size=[obs.shape[0]])
    actor.zero_grad()
    actor(td, stochastic_output=True)
    assert not actor._last[1].info.qp.active[:, 32:].any()
    actor.get_output_log_prob(actions).sum().backward()
    assert actor.mlp[-1].weight.grad[2:].abs().sum() == 0
    assert actor.mlp[-1].weight.grad[:2].abs().sum() > 0  # u_nom still learns


def test_actor_heads_gradcheck_through_the_cbf_qp():
    actor = build_actor(k=2)
    obs = torch.cat([observations_near_an_obstacle(4, seed=1), torch.zeros(4, 6, dtype=F64)], dim=1)
    obs[:, 14:16] = torch.tensor([0.2, 1.2])  # a second obstacle beside, standing
    obs[:, 18:20] = torch.tensor([0.4, 1.0])
    parts = actor._parts(TensorDict({"policy": obs}, batch_size=[4]))
    heads = torch.randn(4, 4, dtype=F64, generator=torch.Generator().manual_seed(2))
    heads[:, 0] = 2.0  # u_nom towards the obstacle ahead
    heads.requires_grad_(True)
    layer = actor.heads_to_layer(heads, parts)
    assert layer.info.qp.active[:, 32:].any(), "the test needs an active barrier row"
    assert ((layer.alpha > GAIN_MIN) & (layer.alpha < GAIN_MAX)).all()
    assert torch.autograd.gradcheck(lambda x: actor.heads_to_layer(x, parts).u_safe, (heads,), eps=1e-6, atol=1e-5)


def test_gains_stay_in_their_range_and_bad_ranges_are_refused():
    actor = build_actor(k=3)
    heads = torch.tensor([[0.0, 0.0, -1e4, 0.0, 1e4]], dtype=F64)
    gains = actor.gains(heads)
    assert gains[0, 0] == GAIN_MIN and gains[0, 2] == GAIN_MAX and (gains > 0).all()
    assert gains[0, 1] == pytest.approx((GAIN_MIN + GAIN_MAX) / 2)
    with pytest.raises(ValueError, match="0 < gain_min < gain_max"):
        build_actor(gain_min=0.0)
    with pytest.raises(ValueError, match="filter_cfg risk='deterministic'"):
        build_actor(filter_cfg={"risk": "cvar"})


def test_export_load_evaluate_round_trip(exported_policy):
    cfg = TrainConfig(method="barriernet", **SMALL)
    path, policy, obs, expected = exported_policy(cfg)
    layer = policy.safety_pass
    assert layer.beta.isnan().all() and (layer.delta_r == 0).all()  # no risk level, no margin
    torch.testing.assert_close(layer.u_safe, expected)
    for name in (path, path + "+sf"):
        summary = evaluate(name, seeds=1, episodes=2, num_pedestrians=4, max_steps=30)["summary"]
        assert 0 <= summary["infeasible_rate"]["mean"] <= 100
        if name == path:
            assert math.isnan(summary["mean_beta"]["mean"]) and summary["mean_delta_r"]["mean"] == 0.0
        else:  # the post-hoc CVaR-BF-QP filter reports its own beta
            assert summary["mean_beta"]["mean"] == pytest.approx(0.1)
