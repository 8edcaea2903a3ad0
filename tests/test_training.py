"""Training through the CVaR-BF-QP layer with rsl-rl: gradients, runs, export, resume, errors."""

import json
import math
import os
import random
import re
import signal
import threading
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensordict import TensorDict

import marl_crowd
from marl_crowd import vec_env
from marl_crowd.controllers import make_controller, policy_world_options
from marl_crowd.policies.actors import load_policy
from marl_crowd.safety.gmm import PAPER_GMM_LATERAL_RATIO, PAPER_GMM_STDS, PAPER_GMM_WEIGHTS
from marl_crowd.training import TrainConfig, latest_checkpoint, make_runner, resume

REPO = str(Path(__file__).resolve().parents[1])

SMALL = {"num_envs": 32, "steps_per_env": 8, "num_mini_batches": 2, "num_learning_epochs": 2, "hidden_dims": (32, 32)}


def head_rows(actor):
    """Weights and bias of the last layer's beta and Delta R rows (through_layer) or columns (latent)."""
    last = actor.mlp[-1]
    return torch.cat([last.weight[2:].flatten(), last.bias[2:]]).detach().clone()


def count_qp_calls(monkeypatch):
    import marl_crowd.policies.actors.cvar_barrier as module

    calls = {"grad": 0, "no_grad": 0}
    original = module.CVaRBarrierFilter.__call__

    def counting(self, *args, **kwargs):
        calls["grad" if torch.is_grad_enabled() else "no_grad"] += 1
        return original(self, *args, **kwargs)

    monkeypatch.setattr(module.CVaRBarrierFilter, "__call__", counting)
    return calls


@pytest.mark.parametrize("method", ["cvar_bf", "cvar_bf_latent", "ppo"])
def test_each_method_trains_and_changes_its_parameters(method, monkeypatch, learn_and_record):
    calls = count_qp_calls(monkeypatch)
    runner, env = make_runner(TrainConfig(method=method, **SMALL))
    actor = runner.alg.get_policy()
    before = [p.detach().clone() for p in actor.parameters()]
    heads_before = head_rows(actor)
    learn_and_record(runner)
    after = list(actor.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
    if method == "cvar_bf":
        assert not torch.equal(head_rows(actor), heads_before)  # beta / Delta R heads learn ...
        assert calls["grad"] > 0  # ... through the QP inside PPO's loss
    if method == "cvar_bf_latent":
        assert calls["grad"] == 0 and calls["no_grad"] > 0  # the QP only maps samples to controls
    if method == "ppo":
        assert calls["grad"] == calls["no_grad"] == 0


def observations_near_an_obstacle(n=6, seed=0):
    gen = torch.Generator().manual_seed(seed)
    obs = torch.zeros(n, 14, dtype=torch.float64)
    obs[:, 2:4] = torch.tensor([5.0, 0.0])  # goal straight ahead
    obs[:, 6] = 0.0
    obs[:, 7] = 0.3
    obs[:, 8:10] = torch.tensor([1.0, 0.0]) + 0.3 * torch.randn(n, 2, generator=gen, dtype=torch.float64)
    obs[:, 10:12] = torch.tensor([-0.8, 0.0])  # walking toward the robot
    obs[:, 12] = 0.4
    obs[:, 13] = 1.0
    return obs


def test_through_layer_log_prob_gradient_flows_into_beta_and_delta_r_heads():
    runner, _ = make_runner(TrainConfig(method="cvar_bf", **SMALL))
    actor = runner.alg.get_policy().double()
    obs = observations_near_an_obstacle()
    td = TensorDict({"policy": obs}, batch_size=[obs.shape[0]])
    actions = actor(td, stochastic_output=True).detach()
    actor.zero_grad()
    actor(td, stochastic_output=True)
    actor.get_output_log_prob(actions).sum().backward()
    grad = actor.mlp[-1].weight.grad
    assert grad[2:].abs().sum() > 0  # beta and Delta R rows get gradient through the QP
    # with the obstacle hidden (mask 0) no barrier row is active: those rows get exactly none
    hidden = obs.clone()
    hidden[:, 13] = 0.0
    td = TensorDict({"policy": hidden}, batch_size=[obs.shape[0]])
    actor.zero_grad()
    actor(td, stochastic_output=True)
    actor.get_output_log_prob(actions).sum().backward()
    assert actor.mlp[-1].weight.grad[2:].abs().sum() == 0


@pytest.mark.parametrize("learned", ["beta", "delta_r", "none"])
def test_ablations_fix_the_parameters_the_policy_does_not_learn(learned):
    """learned_parameters fixes beta at the CVaR-BF-QP baseline's 0.1 and / or Delta R at 0; the fixed
    heads then get no gradient through the layer, the learned ones do."""
    runner, _ = make_runner(TrainConfig(method="cvar_bf", learned_parameters=learned, **SMALL))
    actor = runner.alg.get_policy().double()
    obs = observations_near_an_obstacle()
    td = TensorDict({"policy": obs}, batch_size=[obs.shape[0]])
    actions = actor(td, stochastic_output=True).detach()
    layer = actor._last[1]  # the LayerOutput of that pass
    if learned in ("delta_r", "none"):
        torch.testing.assert_close(layer.beta, torch.full_like(layer.beta, 0.1))
    else:
        assert not torch.allclose(layer.beta, torch.full_like(layer.beta, 0.1))
    if learned in ("beta", "none"):
        assert bool((layer.delta_r == 0).all())
    else:
        assert bool((layer.delta_r > 0).all())
    actor.zero_grad()
    actor(td, stochastic_output=True)
    actor.get_output_log_prob(actions).sum().backward()
    grad = actor.mlp[-1].weight.grad
    beta_grad, delta_grad = grad[2].abs().sum(), grad[3].abs().sum()  # K = 1: rows 2 (beta), 3 (Delta R)
    assert (beta_grad > 0) == (learned == "beta") and (delta_grad > 0) == (learned == "delta_r")


def test_mode_rows_reach_the_layer_and_the_exported_policy(tmp_path):
    runner, env = make_runner(TrainConfig(method="cvar_bf", mode_rows="smooth_max", **SMALL))
    assert runner.alg.get_policy().filter.config.mode_rows == "smooth_max"
    from marl_crowd.training import export_run_policy

    path = str(tmp_path / "policy.pt")
    export_run_policy(runner, env, TrainConfig(method="cvar_bf", mode_rows="smooth_max", **SMALL), path)
    assert load_policy(path).actor.filter.config.mode_rows == "smooth_max"


@pytest.mark.parametrize("solver", ["active_set", "piqp"])
def test_gradcheck_through_actor_heads_and_layer(solver):
    runner, _ = make_runner(TrainConfig(method="cvar_bf", solver=solver, **SMALL))
    actor = runner.alg.get_policy().double()
    obs = observations_near_an_obstacle(4, seed=1)
    parts = actor._parts(TensorDict({"policy": obs}, batch_size=[4]))
    latent = actor.get_latent(TensorDict({"policy": obs}, batch_size=[4]))
    hidden = latent
    for layer in list(actor.mlp)[:-1]:
        hidden = layer(hidden)
    hidden = hidden.detach()
    weight = actor.mlp[-1].weight.detach().clone().requires_grad_(True)
    bias = actor.mlp[-1].bias.detach().clone().requires_grad_(True)

    def safe_control(w, b):
        return actor.heads_to_layer(hidden @ w.T + b, parts).u_safe

    active = actor.heads_to_layer(hidden @ weight.T + bias, parts).info.qp.active[:, 32:].any(1)
    assert active.any(), "the test needs at least one active barrier row"
    assert torch.autograd.gradcheck(safe_control, (weight, bias), eps=1e-6, atol=1e-5)


def test_export_reproduces_actions(tmp_path):
    from marl_crowd.training import export_run_policy

    for method in ("cvar_bf", "cvar_bf_latent", "ppo"):
        cfg = TrainConfig(method=method, **SMALL)
        runner, env = make_runner(cfg)
        runner.learn(1)
        path = str(tmp_path / f"{method}.pt")
        export_run_policy(runner, env, cfg, path)
        with pytest.raises(FileExistsError):
            export_run_policy(runner, env, cfg, path)
        policy = load_policy(path)
        obs = env.get_observations()
        actor = runner.alg.get_policy().eval()
        with torch.inference_mode():
            expected = actor.deterministic_controls(obs) if method != "ppo" else actor(obs)
        torch.testing.assert_close(policy(obs["policy"]), expected)
        assert (policy.safety_pass is None) == (method == "ppo")  # what the safety layer did at that call
        if method != "ppo":
            torch.testing.assert_close(policy.safety_pass.u_safe, expected)
        policy.reset(torch.ones(obs.shape[0], dtype=torch.bool))  # no memory to forget


@pytest.mark.parametrize("method", ["ppo", "cvar_bf"])
def test_held_unseen_inputs_ignore_what_never_varied_in_training(method, tmp_path):
    from marl_crowd import make_controller
    from marl_crowd.policies.observation.robot import OBSTACLE_RADIUS, RADIUS, ROBOT_STATE_DIM
    from marl_crowd.training import export_run_policy

    cfg = TrainConfig(method=method, **SMALL)
    runner, env = make_runner(cfg)
    runner.learn(1)
    path = str(tmp_path / "policy.pt")
    export_run_policy(runner, env, cfg, path)
    plain, held = load_policy(path), load_policy(path, hold_unseen=True)
    std = plain.actor.obs_normalizer._std[0]
    radius = ROBOT_STATE_DIM + OBSTACLE_RADIUS  # the first slot's pedestrian radius: equal for all in training
    assert std[radius] == 0 and torch.isinf(held.actor.obs_normalizer._std[0][radius])
    assert torch.equal(held.actor.obs_normalizer._std[0][std > 0], std[std > 0])  # every other input as trained
    obs = env.get_observations()["policy"]
    torch.testing.assert_close(held(obs), plain(obs), rtol=0, atol=1e-5)  # as trained in the training world
    larger = obs.clone()
    larger[:, radius] += 0.1  # larger pedestrians: a 10-sigma input to the plain policy
    assert not torch.allclose(plain(larger), plain(obs), atol=1e-3)
    if method == "ppo":  # the network alone decides: holding the radius gives the training world's controls
        torch.testing.assert_close(held(larger), held(obs), rtol=0, atol=1e-5)
    else:  # the network's outputs are the training world's; the layer (not checked here) reads the true radius
        passes = []
        for policy, observations in ((held, larger), (held, obs), (plain, larger)):
            policy(observations)
            passes.append(policy.safety_pass)
        for name in ("u_nom", "beta"):
            torch.testing.assert_close(getattr(passes[0], name), getattr(passes[1], name), rtol=0, atol=1e-5)
        # delta_r's bound is 1.5 (R_r + R_o) with the true radii: the same squashed head, a larger bound
        sums = obs[:, RADIUS] + obs[:, radius]
        torch.testing.assert_close(passes[0].delta_r[:, 0], passes[1].delta_r[:, 0] * (sums + 0.1) / sums)
        assert not torch.allclose(passes[2].u_nom, passes[1].u_nom, atol=1e-3)
    world = marl_crowd.CrowdWorld(2, env.world.config, seed=0)
    controller = make_controller(f"{path}[hold_unseen_inputs=True]", world)
    assert torch.isinf(controller.actor.obs_normalizer._std[0][radius])
    for bad, message in (("[hold_unseen_inputs=1]", "must be True or False"), ("[beta=0.2]", "the options are")):
        with pytest.raises(ValueError, match=message):
            make_controller(path + bad, world)


def test_a_policys_layer_can_take_the_worlds_gmm_and_the_deadlock_turn():
    """``policy.pt[gmm=world]``: the proposed actor's layer predicts with the world's GMM (e.g. one
    fitted to real people); the network's outputs stay the same, the layer's rows change.
    ``policy.pt[deadlock_turn=0.5]``: its layer turns a robot it holds still."""
    path = os.path.join(REPO, "docs", "reproduction", "policies", "cvar_bf_single_integrator_s0.pt")
    options = {"gmm_weights": (0.5, 0.3, 0.2), "gmm_stds": (0.005, 0.09, 0.3), "gmm_lateral_ratio": 0.01}
    world = marl_crowd.make_world(8, seed=1, **policy_world_options(path), **options)
    obs = world.observations()[:, 0]
    trained, fitted = make_controller(path, world), make_controller(f"{path}[gmm=world]", world)
    assert fitted.actor.gmm_params == (options["gmm_weights"], options["gmm_stds"], 0.01)
    assert trained.actor.gmm_params == (PAPER_GMM_WEIGHTS, PAPER_GMM_STDS, PAPER_GMM_LATERAL_RATIO)
    trained(obs)
    fitted(obs)
    torch.testing.assert_close(trained.safety_pass.u_nom, fitted.safety_pass.u_nom)  # the same network
    torch.testing.assert_close(trained.safety_pass.beta, fitted.safety_pass.beta)
    seen = trained.safety_pass.observed.any(-1)
    assert seen.any() and not torch.allclose(trained.safety_pass.u_safe[seen], fitted.safety_pass.u_safe[seen])
    with pytest.raises(ValueError, match="gmm must be 'policy' or 'world'"):
        make_controller(f"{path}[gmm=fitted]", world)
    turning = make_controller(f"{path}[deadlock_turn=0.5]", world)
    assert turning.actor.filter.config.deadlock_turn == 0.5 and trained.actor.filter.config.deadlock_turn == 0.0
    with pytest.raises(ValueError, match="deadlock_turn must be in"):
        make_controller(f"{path}[deadlock_turn=2.0]", world)
    ppo = os.path.join(REPO, "docs", "reproduction", "policies", "ppo_single_integrator_s0.pt")
    with pytest.raises(ValueError, match="needs an actor with a CVaR safety layer"):
        make_controller(f"{ppo}[gmm=world]", marl_crowd.make_world(1, **policy_world_options(ppo)))
    with pytest.raises(ValueError, match="deadlock_turn needs an actor with a safety layer"):
        make_controller(f"{ppo}[deadlock_turn=0.5]", marl_crowd.make_world(1, **policy_world_options(ppo)))


def test_a_policy_acts_with_its_own_noise_from_its_seed():
    path = os.path.join(REPO, "docs", "reproduction", "policies", "cvar_bf_single_integrator_s0.pt")
    world = marl_crowd.make_world(8, seed=1, **policy_world_options(path))
    obs = world.observations()[:, 0]
    plain = make_controller(path, world)(obs)
    runs = [make_controller(f"{path}[noise_seed={seed}]", world) for seed in (3, 3, 4)]
    state = torch.get_rng_state()  # (building an actor draws its initial weights from it)
    first, again, other = (policy(obs) for policy in runs)
    assert torch.equal(torch.get_rng_state(), state)  # the global RNG is not drawn from
    assert torch.equal(first, again) and not torch.equal(first, other) and not torch.equal(first, plain)
    assert not torch.equal(runs[0](obs), first)  # the stream goes on from call to call
    # the sampled action goes through the layer again (the training's controls): inside the input set
    assert runs[1].safety_pass is not None and float(first.norm(dim=-1).max()) <= 1.5 + 1e-6
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="noise_seed must be an integer >= 0"):
            make_controller(f"{path}[noise_seed={bad}]", world)


def test_same_seed_same_training():
    def train():
        runner, _ = make_runner(TrainConfig(method="cvar_bf", seed=3, **SMALL))
        runner.learn(2)
        return torch.cat([p.detach().flatten() for p in runner.alg.get_policy().parameters()])

    assert torch.equal(train(), train())


def test_vec_env_shapes_resets_and_logs():
    env = vec_env(6, num_robots=2, max_steps=5, num_pedestrians=4)
    assert env.num_envs == 6 and env.get_observations()["policy"].shape == (6, 14)
    for _step in range(5):
        obs, rewards, dones, extras = env.step(torch.zeros(6, 2))
    assert extras["time_outs"].all() and dones.all()  # every robot timed out at step 5
    assert (env.world.robot_steps == 0).all()  # ... and every robot started a new episode (respawn_robots)
    assert extras["log"]["/episode/timeout_rate"].tolist() == [100.0] * 6  # percent
    with pytest.raises(ValueError, match=r"actions must have shape \(num_envs, num_actions\) = \(6, 2\)"):
        env.step(torch.zeros(6, 3))
    with pytest.raises(ValueError, match="multiple of num_robots"):
        vec_env(5, num_robots=2)


def test_train_script_refuses_overwrite_resumes_and_validates(tmp_path, command, capsys):
    script = command("train")
    run_dir = str(tmp_path / "run")
    common = [
        "--num-envs",
        "16",
        "--steps-per-env",
        "4",
        "--num-mini-batches",
        "1",
        "--hidden-dims",
        "16",
        "--save-interval",
        "1",
    ]
    script.main(["--run-dir", run_dir, "--iterations", "2", *common])
    assert os.path.basename(latest_checkpoint(run_dir)) == "model_1.pt"
    saved = Path(os.path.join(run_dir, "model_1.pt")).read_bytes()
    with pytest.raises(SystemExit) as exit_info:
        script.main(["--run-dir", run_dir, "--iterations", "1", *common])
    assert exit_info.value.code == 2 and re.search("exists; pass --overwrite", capsys.readouterr().err)
    assert Path(os.path.join(run_dir, "model_1.pt")).read_bytes() == saved  # untouched

    script.main(["--resume", run_dir, "--iterations", "2"])
    assert os.path.basename(latest_checkpoint(run_dir)) == "model_3.pt"
    assert Path(os.path.join(run_dir, "model_1.pt")).read_bytes() == saved  # earlier checkpoints kept
    assert torch.load(os.path.join(run_dir, "model_3.pt"), weights_only=False)["iter"] == 3
    assert json.loads(Path(os.path.join(run_dir, "config.json")).read_text())["method"] == "cvar_bf"
    assert load_policy(os.path.join(run_dir, "policy.pt")).metadata["iteration"] == 3

    with pytest.raises(SystemExit):  # argparse rejects an unknown method
        script.main(["--run-dir", str(tmp_path / "x"), "--method", "sac"])
    capsys.readouterr()
    for flags, expected in [
        (["--beta-max", "1.5"], r"TrainConfig.beta_max must be in \(0, 1\)"),
        (["--pedestrian-radius", "-1"], "pedestrian_radius must be a number > 0"),
    ]:
        with pytest.raises(SystemExit) as exit_info:  # one error line, no traceback
            script.main(["--run-dir", str(tmp_path / "y"), *flags])
        assert exit_info.value.code == 2 and re.search(expected, capsys.readouterr().err)
    assert not os.path.exists(tmp_path / "y")  # refused before the run directory was made


def test_resume_continues_after_the_checkpoint(tmp_path):
    cfg = TrainConfig(method="ppo", save_interval=1, **SMALL)
    runner, _ = make_runner(cfg, log_dir=str(tmp_path))
    runner.learn(2)
    fresh, _ = make_runner(cfg)
    assert resume(fresh, latest_checkpoint(str(tmp_path))) == 2
    for a, b in zip(fresh.alg.get_policy().parameters(), runner.alg.get_policy().parameters(), strict=True):
        torch.testing.assert_close(a, b)


def test_rollback_after_ctrl_c_restores_the_last_finished_iteration():
    cfg = TrainConfig(method="ppo", **SMALL)
    runner, _ = make_runner(cfg)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # Python's own, whatever started pytest
    # the Ctrl-C lands at a random point of a later iteration, timed from the end of the first update (on
    # a loaded machine the first iteration alone can outlast a timer started with learn)
    ctrl_c = threading.Timer(random.uniform(0.0, 1.0), os.kill, (os.getpid(), signal.SIGINT))
    keep_state = runner.logger.on_update  # the runner's: it keeps the state after each update

    def keep_state_then_arm(it):
        keep_state(it)
        if ctrl_c.ident is None:  # not started yet
            ctrl_c.start()

    runner.logger.on_update = keep_state_then_arm
    try:
        with pytest.raises(KeyboardInterrupt):
            runner.learn(10**6)
    finally:
        ctrl_c.cancel()
        signal.signal(signal.SIGINT, previous)
    it = runner.rollback()
    assert it is not None and runner.current_learning_iteration == it
    reference, _ = make_runner(cfg)  # the same training, stopped after iteration it
    reference.learn(it + 1)
    got, expected = runner.alg.save(), reference.alg.save()
    for key in ("actor_state_dict", "critic_state_dict"):
        torch.testing.assert_close(got[key], expected[key], rtol=0, atol=0)
    torch.testing.assert_close(got["optimizer_state_dict"]["state"], expected["optimizer_state_dict"]["state"])
    assert runner.alg.learning_rate == reference.alg.learning_rate


@pytest.mark.parametrize("max_steps", [400, 4])
def test_logs_have_no_nan_when_no_episode_ended(max_steps, tmp_path):
    cfg = TrainConfig(method="cvar_bf", save_interval=100, world={"max_steps": max_steps}, **SMALL)
    runner, _ = make_runner(cfg, log_dir=str(tmp_path))
    runner.learn(1)
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    tags = events.Tags()["scalars"]
    assert all(math.isfinite(e.value) for tag in tags for e in events.Scalars(tag))
    if max_steps == 4:  # every episode times out within the 8 steps of the iteration
        assert [e.value for e in events.Scalars("/episode/timeout_rate")] == [100.0]  # percent
    else:
        assert not runner.logger.rewbuffer  # no episode ended: rsl-rl's mean of nothing is NaN
        assert not [tag for tag in tags if tag.startswith("/episode/")]


@pytest.mark.slow
def test_cvar_bf_training_improves_success_rate():
    from marl_crowd.evaluation import run_protocol
    from marl_crowd.policies.actors.export import RobotPolicy

    cfg = TrainConfig(method="cvar_bf", num_envs=256, steps_per_env=32, seed=0)
    runner, env = make_runner(cfg)

    def success(actor):
        worlds = [marl_crowd.CrowdWorld(50, cfg.world_config, seed=s) for s in (100, 101)]
        policy = RobotPolicy(actor, "cvar_bf", env.layout, {})
        runs = run_protocol(policy, worlds)
        actor.train()
        return sum(r["success_rate"] for r in runs) / len(runs)

    untrained = success(runner.alg.get_policy())
    runner.learn(60)
    trained = success(runner.alg.get_policy())
    assert trained > untrained + 0.15, (untrained, trained)
