"""The proposed actor over K > 1 pedestrians with an attention encoder: training in both modes,
permutation equivariance over the slots, blindness to empty slots, the risk budget, export."""

import math

import pytest
import torch
from rsl_rl.utils import resolve_class
from tensordict import TensorDict

from marl_crowd.evaluation import evaluate
from marl_crowd.policies.actors.attention import CVaRAttentionActor
from marl_crowd.policies.observation import ObservationLayout
from marl_crowd.training import TrainConfig, make_runner, num_actions, rsl_rl_config

K = 4
SMALL = {
    "num_envs": 32,
    "steps_per_env": 8,
    "num_mini_batches": 2,
    "num_learning_epochs": 2,
    "hidden_dims": (32, 32),
    "world": {"num_obstacles": K, "num_pedestrians": 8},
}
F64 = torch.float64


def build_actor(method="cvar_bf_attn", **overrides):
    cfg = TrainConfig(method=method, **SMALL)
    layout = ObservationLayout(K, "world", "single_integrator").to_dict()
    actor_class, actor_cfg = resolve_class({**rsl_rl_config(cfg, layout)["actor"], **overrides})
    obs = TensorDict({"policy": torch.zeros(1, ObservationLayout.from_dict(layout).size)}, batch_size=[1])
    return actor_class(obs, {"actor": ["policy"]}, "actor", num_actions(cfg), **actor_cfg).double()


def crowd_observations(n=16, seed=0, empty=0.3):
    """(n, 8 + 6K) world-frame observations: pedestrians 0.8-4 m around the robot, a share of the
    slots empty (zeros, mask 0), one row with every slot empty."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.zeros(n, 8 + 6 * K, dtype=F64)
    obs[:, 0:2] = torch.randn(n, 2, generator=gen, dtype=F64)
    obs[:, 2:4] = obs[:, 0:2] + torch.tensor([5.0, 1.0], dtype=F64)
    obs[:, 4:6] = 0.5 * torch.randn(n, 2, generator=gen, dtype=F64)
    obs[:, 6] = math.pi * (2 * torch.rand(n, generator=gen, dtype=F64) - 1)
    obs[:, 7] = 0.3
    slots = obs[:, 8:].view(n, K, 6)
    angle = 2 * math.pi * torch.rand(n, K, generator=gen, dtype=F64)
    distance = 0.8 + 3.2 * torch.rand(n, K, generator=gen, dtype=F64)
    direction = torch.stack([angle.cos(), angle.sin()], -1)
    slots[..., 0:2] = obs[:, None, 0:2] + distance[..., None] * direction
    slots[..., 2:4] = -0.8 * direction + 0.3 * torch.randn(n, K, 2, generator=gen, dtype=F64)
    slots[..., 4] = 0.4
    slots[..., 5] = (torch.rand(n, K, generator=gen) >= empty).to(F64)
    slots[-1, :, 5] = 0.0
    slots *= slots[..., 5:6]  # empty slots are zero, as the world writes them
    return obs


def normalised_actor(obs, method="cvar_bf_attn"):
    """An actor whose normalisers have seen ``obs`` (so they are not the identity)."""
    actor = build_actor(method)
    actor.update_normalization(TensorDict({"policy": obs}, batch_size=[obs.shape[0]]))
    return actor.eval()


def run(actor, obs):
    td = TensorDict({"policy": obs}, batch_size=[obs.shape[0]])
    raw = actor.mlp(actor.get_latent(td))
    return raw, actor.heads_to_layer(raw, actor._parts(td))


@pytest.mark.parametrize("method", ["cvar_bf_attn", "cvar_bf_attn_latent"])
def test_each_mode_trains_with_k_pedestrians(method, learn_and_record):
    runner, env = make_runner(TrainConfig(method=method, **SMALL))
    actor = runner.alg.get_policy()
    assert isinstance(actor, CVaRAttentionActor) and env.layout["num_obstacles"] == K
    assert env.num_actions == (2 if method == "cvar_bf_attn" else 2 + 2 * K)
    before = {name: p.detach().clone() for name, p in actor.named_parameters()}
    learn_and_record(runner)
    changed = {
        name.split(".")[1]
        for name, p in actor.named_parameters()
        if name.startswith("mlp.") and not torch.equal(before[name], p)
    }
    # the per-slot (beta, Delta R) head learns: through the QP (through_layer) or as Gaussian means (latent)
    assert {"slot_head", "slot_embed", "key", "control_head"} <= changed
    assert actor.mlp.slot_norm.count > 0  # normalised over the observed slots


def test_slots_are_treated_alike_permuting_them_permutes_beta_and_delta_r():
    obs = crowd_observations()
    actor = normalised_actor(obs)
    raw, layer = run(actor, obs)
    for seed in range(3):
        order = torch.randperm(K, generator=torch.Generator().manual_seed(seed))
        permuted = obs.clone()
        permuted[:, 8:] = obs[:, 8:].view(-1, K, 6)[:, order].reshape(obs.shape[0], -1)
        raw_p, layer_p = run(actor, permuted)
        torch.testing.assert_close(raw_p[:, :2], raw[:, :2])  # u_nom: invariant
        torch.testing.assert_close(raw_p[:, 2:].view(-1, 2, K), raw[:, 2:].view(-1, 2, K)[..., order])
        torch.testing.assert_close(layer_p.beta, layer.beta[:, order])
        torch.testing.assert_close(layer_p.delta_r, layer.delta_r[:, order])
        torch.testing.assert_close(layer_p.u_safe, layer.u_safe, atol=1e-9, rtol=1e-9)  # the same QP, rows permuted


def test_what_an_empty_slot_holds_changes_nothing():
    obs = crowd_observations(seed=1)
    mask = obs[:, 8:].view(-1, K, 6)[..., 5] > 0.5
    assert (~mask).any() and mask.any()
    garbage = obs.clone()
    slots = garbage[:, 8:].view(-1, K, 6)
    noise = 50.0 * torch.randn(slots[..., :5].shape, generator=torch.Generator().manual_seed(3), dtype=F64)
    slots[..., :5] = torch.where(mask.unsqueeze(-1), slots[..., :5], noise)
    actor = normalised_actor(obs)
    reference = normalised_actor(garbage)  # normalisers updated on the garbage: statistics of observed slots only
    for name, buffer in actor.mlp.slot_norm.named_buffers():
        torch.testing.assert_close(buffer, dict(reference.mlp.slot_norm.named_buffers())[name])
    raw, layer = run(actor, obs)
    raw_g, layer_g = run(actor, garbage)
    torch.testing.assert_close(raw_g[:, :2], raw[:, :2])
    for got, expected in [(raw_g[:, 2 : 2 + K], raw[:, 2 : 2 + K]), (raw_g[:, 2 + K :], raw[:, 2 + K :])]:
        torch.testing.assert_close(got[mask], expected[mask])
    torch.testing.assert_close(layer_g.beta, layer.beta)
    torch.testing.assert_close(layer_g.delta_r, layer.delta_r)
    assert (layer.beta[~mask] == 0).all() and (layer.delta_r[~mask] == 0).all()
    torch.testing.assert_close(layer_g.u_safe, layer.u_safe)
    assert torch.isfinite(layer.u_safe).all()  # the row with no pedestrian in view too


def test_the_risk_budget_holds_for_any_heads():
    obs = crowd_observations(n=64, seed=2, empty=0.5)
    actor = build_actor()
    td = TensorDict({"policy": obs}, batch_size=[64])
    parts, beta_max = actor._parts(td), actor.filter.config.beta_max
    gen = torch.Generator().manual_seed(4)
    for scale in (1.0, 30.0, 1e4):
        heads = scale * torch.randn(64, 2 + 2 * K, generator=gen, dtype=F64)
        layer = actor.heads_to_layer(heads, parts)  # the layer itself checks its inputs
        active = parts.obstacle_mask
        assert (layer.beta[active] >= actor.beta_min).all() and (layer.beta[~active] == 0).all()
        assert (layer.beta.sum(1) <= beta_max + 1e-15).all()  # = beta_max (to rounding) once the softmax saturates
        delta_r_max = actor.delta_r_scale * (parts.radius.unsqueeze(1) + parts.obstacle_radius)
        assert ((layer.delta_r >= 0) & (layer.delta_r <= delta_r_max)).all()
        assert torch.isfinite(layer.u_safe).all()


def test_same_seed_same_training():
    def train():
        runner, _ = make_runner(TrainConfig(method="cvar_bf_attn", seed=5, **SMALL))
        runner.learn(1)
        return torch.cat([p.detach().flatten() for p in runner.alg.get_policy().parameters()])

    assert torch.equal(train(), train())


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="embed_dim must be an integer >= 1"):
        build_actor(embed_dim=0)
    with pytest.raises(ValueError, match="world-frame observations"):
        build_actor(layout=ObservationLayout(K, "robot", "single_integrator").to_dict())


@pytest.mark.parametrize("method", ["cvar_bf_attn", "cvar_bf_attn_latent"])
def test_export_load_evaluate_round_trip(method, exported_policy):
    cfg = TrainConfig(method=method, **SMALL)
    path, policy, obs, expected = exported_policy(cfg)
    assert policy.safety_pass.beta.shape == (obs.shape[0], K)
    torch.testing.assert_close(policy.safety_pass.u_safe, expected)
    for name in (path, path + "+sf"):  # the policy file's K = 4 is what the evaluation world observes
        summary = evaluate(name, seeds=1, episodes=2, num_pedestrians=6, max_steps=30)["summary"]
        assert 0 < summary["mean_beta"]["mean"] < 0.5 and 0 <= summary["infeasible_rate"]["mean"] <= 100
