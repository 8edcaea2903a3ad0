"""K observed agents for every method, the CrowdNav++-style attention models, their export, and
the intrusion penalty on predicted positions."""

import os

import pytest
import torch
from tensordict import TensorDict

import marl_crowd
from marl_crowd.evaluation import evaluate
from marl_crowd.policies.actors import load_policy
from marl_crowd.policies.actors.crowdnav import CrowdNavModel
from marl_crowd.policies.prediction import PredictorNet, PredictorSpec
from marl_crowd.rewards import intrusion_penalty
from marl_crowd.training import TrainConfig, export_run_policy, make_runner, rsl_rl_config

K = 3
SMALL = {
    "num_envs": 32,
    "steps_per_env": 8,
    "num_mini_batches": 2,
    "num_learning_epochs": 2,
    "hidden_dims": (32, 32),
    "attention_dim": 16,
    "attention_heads": 2,
}


@pytest.fixture
def predictor(tmp_path):
    """A predictor checkpoint whose corrections are not zero (training it is test_prediction's job)."""
    torch.manual_seed(0)
    net = PredictorNet(PredictorSpec())
    torch.nn.init.normal_(net.mlp[-1].weight, std=0.05)
    path = str(tmp_path / "predictor.pt")
    net.save(path)
    return path


def config(method, predictor_path="runs/predictor.pt", **world):
    return TrainConfig(method=method, predictor=predictor_path, world={"num_obstacles": K, **world}, **SMALL)


@pytest.mark.parametrize("method", ["ppo", "cvar_bf", "cvar_bf_latent", "crowdnav_cv", "crowdnav_inferred"])
def test_each_method_trains_with_k_observed_agents(method, predictor, learn_and_record):
    runner, env = make_runner(config(method, predictor))
    assert env.get_observations()["policy"].shape == (32, 8 + 6 * K)
    actor = runner.alg.get_policy()
    before = {name: p.detach().clone() for name, p in actor.named_parameters()}
    learn_and_record(runner)
    after = dict(actor.named_parameters())
    assert any(not torch.equal(before[name], after[name]) for name in before)
    if method.startswith("crowdnav"):
        learned = [name for name in before if not name.startswith("predictor.")]
        assert all(not torch.equal(before[name], after[name]) for name in learned if "attention" in name)
        assert isinstance(runner.alg.critic, CrowdNavModel)  # the critic shares the encoder design
    if method == "crowdnav_inferred":  # the pretrained predictor stays as it was
        frozen = [name for name in before if name.startswith("predictor.")]
        assert frozen and all(torch.equal(before[name], after[name]) for name in frozen)


def test_same_seed_same_crowdnav_training(predictor):
    def train():
        runner, _ = make_runner(
            TrainConfig(method="crowdnav_inferred", predictor=predictor, seed=3, world={"num_obstacles": K}, **SMALL)
        )
        runner.learn(2)
        return torch.cat([p.detach().flatten() for p in runner.alg.get_policy().parameters()])

    assert torch.equal(train(), train())


def observations_with_empty_slots(layout, n=6, seed=0):
    """(n, 8 + 6K) world-frame observations; slot 0 observed in all, slot 1 in half, the last never."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.zeros(n, layout["robot_state_dim"] + K * layout["obstacle_dim"])
    obs[:, :7] = torch.randn(n, 7, generator=gen)
    obs[:, 7] = 0.3
    slots = obs[:, 8:].view(n, K, 6)
    slots[..., :2] = obs[:, None, :2] + 2 * torch.randn(n, K, 2, generator=gen)
    slots[..., 2:4] = torch.randn(n, K, 2, generator=gen)
    slots[..., 4] = 0.4
    slots[:, 0, 5] = 1.0
    slots[: n // 2, 1, 5] = 1.0
    slots[:, 1:, :5] *= slots[:, 1:, 5:]  # empty slots read zero, as the world writes them
    return obs


@pytest.mark.parametrize("method", ["crowdnav_cv", "crowdnav_inferred"])
def test_attention_ignores_masked_slots(method, predictor):
    cfg = config(method, predictor)
    runner, env = make_runner(cfg)
    torch.manual_seed(1)
    actor, critic = runner.alg.get_policy().eval(), runner.alg.critic.eval()
    obs = observations_with_empty_slots(env.layout)
    empty_all = obs.clone()
    empty_all[:, 8 + 5 :: 6] = 0.0  # a robot that sees nobody
    for model in (actor, critic):
        for base in (obs, empty_all):
            out = model(TensorDict({"policy": base}, batch_size=[6]))
            changed = base.clone()
            slots = changed[:, 8:].view(6, K, 6)
            hidden = slots[..., 5] == 0
            slots[..., :5] = torch.where(hidden.unsqueeze(-1), 5 * torch.randn(6, K, 5), slots[..., :5])
            assert torch.equal(model(TensorDict({"policy": changed}, batch_size=[6])), out)
        moved = obs.clone()
        moved[:, 8:10] += 0.5  # the observed agent of slot 0 moves: the output changes
        assert not torch.allclose(model(TensorDict({"policy": moved}, batch_size=[6])), out)


def test_export_load_evaluate_round_trip_with_the_predictor_inside(predictor, tmp_path):
    for method in ("crowdnav_cv", "crowdnav_inferred"):
        cfg = config(method, predictor)
        runner, env = make_runner(cfg)
        runner.learn(1)
        path = str(tmp_path / f"{method}.pt")
        export_run_policy(runner, env, cfg, path)
        obs = env.get_observations()
        with torch.inference_mode():
            expected = runner.alg.get_policy().eval()(obs)
        moved = predictor + ".moved"
        os.replace(predictor, moved)  # the policy file must not need the predictor's file
        try:
            policy = load_policy(path)
            torch.testing.assert_close(policy(obs["policy"]), expected)
            assert policy.safety_pass is None
            for name in (path, path + "+sf"):  # everywhere a controller runs, with the safety filter too
                summary = evaluate(name, seeds=1, episodes=2, num_pedestrians=4, max_steps=30)["summary"]
                assert summary["success_rate"]["runs"] == 1
        finally:
            os.replace(moved, predictor)


def test_bad_crowdnav_settings_are_clear_errors(predictor):
    with pytest.raises(FileNotFoundError, match="no trajectory-predictor checkpoint at .*train_predictor.py"):
        make_runner(config("crowdnav_inferred", "nowhere/predictor.pt"))
    with pytest.raises(ValueError, match="predicts 5 steps of 0.1 s; the run needs prediction_horizon=3"):
        make_runner(TrainConfig(method="crowdnav_inferred", predictor=predictor, prediction_horizon=3, **SMALL))
    with pytest.raises(ValueError, match="learned predictor reads world-frame observations"):
        make_runner(config("crowdnav_inferred", predictor, observation_frame="robot"))
    with pytest.raises(ValueError, match="relative_features=False is not an option"):
        make_runner(TrainConfig(method="crowdnav_cv", relative_features=False, **SMALL))
    with pytest.raises(ValueError, match=r"TrainConfig.attention_dim must be a positive multiple of attention_heads"):
        TrainConfig(method="crowdnav_cv", attention_dim=10, attention_heads=4)
    # the constant-velocity model works in the robot frame as well
    runner, env = make_runner(config("crowdnav_cv", observation_frame="robot"))
    assert rsl_rl_config(config("crowdnav_cv"), env.layout)["actor"]["predictor"]["kind"] == "constant_velocity"
    runner.learn(1)


def test_intrusion_penalty_by_hand():
    # robot (r 0.3) at the origin; pedestrians (r 0.4) walking toward it at 1 m/s from 1.02 m and 1.45 m,
    # one walking away. Contact below 0.7 m: from 1.02 m at step 4 (0.62 m), from 1.45 m never within 5 steps.
    positions = torch.tensor([[[0.0, 0.0], [1.02, 0.0], [-1.45, 0.0], [0.0, 0.75]]])
    velocities = torch.tensor([[[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]])
    radii = torch.tensor([[0.3, 0.4, 0.4, 0.4]])
    present = torch.ones(1, 4, dtype=torch.bool)
    reward = marl_crowd.world_config(future_intrusion_steps=5).reward
    assert intrusion_penalty(reward, positions, velocities, radii, present, 1, 0.1).item() == pytest.approx(-20 / 32)
    far = positions.clone()
    far[0, 1, 0] = 1.5
    assert intrusion_penalty(reward, far, velocities, radii, present, 1, 0.1).item() == 0.0
    gone = present.clone()
    gone[0, 1] = False  # agents that left the world do not count
    assert intrusion_penalty(reward, positions, velocities, radii, gone, 1, 0.1).item() == 0.0
    off = marl_crowd.world_config().reward  # the default: no penalty
    assert intrusion_penalty(off, positions, velocities, radii, present, 1, 0.1).item() == 0.0
    code = marl_crowd.world_config(future_intrusion_steps=5, reward_set="paper_code").reward
    assert intrusion_penalty(code, positions, velocities, radii, present, 1, 0.1).item() == pytest.approx(-2 / 32)


def test_intrusion_penalty_enters_the_world_reward():
    def rewards(steps):
        world = marl_crowd.make_world(1, seed=0, num_pedestrians=1, motion_noise=False, future_intrusion_steps=steps)
        world.set_state(
            positions=torch.tensor([[[0.0, 0.0], [1.25, 0.0]]]),
            velocities=torch.tensor([[[0.0, 0.0], [-1.0, 0.0]]]),
            goals=torch.tensor([[[0.0, 5.0], [-5.0, 0.0]]]),
            preferred_speeds=torch.tensor([[1.5, 1.0]]),
        )
        return world.step(torch.zeros(1, 1, 2)).rewards.item()

    # after the step the pedestrian stands about 1.15 m away, walking in at about 1 m/s: contact
    # (< 0.7 m) at the 5th predicted step, -20 / 2^6
    assert rewards(5) - rewards(0) == pytest.approx(-20 / 64, abs=1e-6)
    assert rewards(3) == rewards(0)
