"""The oracle (policies/robots/oracle.py): its peeking leaves the world alone, its prediction is
the world's future, it avoids what goal seeking runs into, and it refuses what it cannot do."""

from __future__ import annotations

import math

import pytest
import torch

import marl_crowd
from marl_crowd.evaluation import run_protocol
from marl_crowd.policies.robots.base import bind_worlds

MODELS = ("single_integrator", "unicycle")


def bound_oracle(world, name: str = "oracle[horizon=10]"):
    controller = marl_crowd.make_controller(name, world)
    bind_worlds(controller, [world])
    return controller


def flat(observations: torch.Tensor) -> torch.Tensor:
    return observations.reshape(-1, observations.shape[-1])


def test_peeking_leaves_the_random_stream_and_the_trajectories_unchanged():
    # the oracle copies the world every step; the same seed stepped with the same controls and no
    # peeking must give the same crowd, the same robots and the same generator state
    peeked, plain = marl_crowd.make_world(3, seed=7), marl_crowd.make_world(3, seed=7)
    oracle = bound_oracle(peeked)
    obs = peeked.reset()
    plain.reset()
    for _ in range(30):
        controls = oracle(flat(obs)).reshape(3, 1, 2)
        obs = peeked.step(controls).observations
        plain.step(controls)
        assert torch.equal(peeked.positions, plain.positions)
        assert torch.equal(peeked.goals, plain.goals)
    assert torch.equal(peeked.generator.get_state(), plain.generator.get_state())


def test_predicted_positions_are_the_ones_the_world_produces():
    # pedestrians about to arrive: their new goals are drawn from the stream within the horizon,
    # so the prediction is exact only when the copy draws what the world then draws. The robots
    # start at the centre and head 4 m out, far from the ring (6 sqrt 2 m) where new goals fall, so
    # no draw is redrawn for being near a robot (the one way a robot changes the paper's crowd).
    world = marl_crowd.make_world(2, seed=3)
    world.reset()
    R = world.num_robots
    positions, goals = world.positions.clone(), world.goals.clone()
    positions[:, :R], goals[:, :R] = 0.0, torch.tensor([4.0, 0.0])
    goals[:, R:] = positions[:, R:] + 0.2 * torch.tensor([1.0, 0.0])  # within r + 0.1 m: they arrive at once
    obs = world.set_state(positions=positions, goals=goals)
    oracle = bound_oracle(world)
    positions, present = oracle.predict(world, torch.zeros(2, R, oracle.horizon, 2))
    assert bool(present[:, :, R:].all())
    for k in range(oracle.horizon):  # the world driven by the oracle, not by the copy's standing robots
        obs = world.step(oracle(flat(obs)).reshape(2, R, 2)).observations
        assert torch.equal(positions[k, :, R:], world.positions[:, R:]), f"step {k + 1}"
    assert not torch.equal(world.goals[:, R:], goals[:, R:])  # goals were redrawn on the way


@pytest.mark.parametrize("model", MODELS)
def test_the_planned_robot_paths_are_the_ones_the_world_steps(model):
    # the oracle rolls its candidates in closed form; the world steps them one Euler step at a time
    world = marl_crowd.make_world(3, seed=5, robot_model=model)
    world.reset()
    oracle = bound_oracle(world, "oracle[horizon=12,switch=5]")
    start, heading = world.positions[:, 0], world.headings[:, 0]
    grid = oracle._grid(start, world.goals[:, 0])  # (3, M, 2)
    first, second = grid[:, 1], grid[:, -2]  # a turn, then another control
    H, S, wall = oracle.horizon, oracle.switch, world.wall_half_extent
    controls = torch.cat([first[:, None].expand(-1, S, -1), second[:, None].expand(-1, H - S, -1)], dim=1)
    head, theta = oracle._segment(start, heading, first, S, wall)
    tail, _ = oracle._segment(head[:, -1], theta, second, H - S, wall)
    stepped = []
    for k in range(H):
        world.step(controls[:, None, k])
        stepped.append(world.positions[:, 0].clone())
    stepped = torch.stack(stepped, dim=1)
    torch.testing.assert_close(torch.cat([head, tail], dim=1), stepped, atol=1e-5, rtol=0)
    torch.testing.assert_close(oracle._sequence(start, heading, controls, wall), stepped, atol=1e-5, rtol=0)


def crossing(model: str, name: str) -> str:
    """Outcome of one episode: a robot from (-3, 0) to (3, 0) and one noiseless pedestrian walking
    from (0, -3) up across its path, timed to meet it in the middle under goal seeking."""
    world = marl_crowd.make_world(1, seed=0, robot_model=model, num_pedestrians=1, motion_noise=False)
    world.reset()
    obs = world.set_state(
        positions=torch.tensor([[[-3.0, 0.0], [0.0, -3.0]]]),
        goals=torch.tensor([[[3.0, 0.0], [0.0, 8.0]]]),
        velocities=torch.zeros(1, 2, 2),
        headings=torch.tensor([[0.0, math.pi / 2]]),
        preferred_speeds=torch.tensor([[1.5, 1.5]]),
    )
    controller = marl_crowd.make_controller(name, world)
    bind_worlds(controller, [world])
    for _ in range(world.config.max_steps):
        result = world.step(controller(flat(obs)).reshape(1, 1, 2))
        obs = result.observations
        if result.episodes.world.numel():
            return "collision" if bool(result.episodes.collision[0]) else "success"
    return "timeout"


@pytest.mark.parametrize("model", MODELS)
def test_goal_seeking_hits_a_crossing_pedestrian_and_the_oracle_does_not(model):
    assert crossing(model, "goal_seeking") == "collision"
    assert crossing(model, "oracle") == "success"


@pytest.mark.parametrize(
    "option",
    [
        "horizon=0",
        "horizon=2.5",
        "horizon=True",
        "switch=0",
        "switch=26",
        "headings=0",
        "speeds=0",
        "turn_rates=4",
        "turn_rates=0",
    ],
)
def test_bad_options_are_refused_by_name(option):
    world = marl_crowd.make_world(1, seed=0)
    with pytest.raises(ValueError, match=option.split("=")[0]):
        marl_crowd.make_controller(f"oracle[{option}]", world)


def test_it_refuses_observations_without_their_worlds():
    world = marl_crowd.make_world(2, seed=0)
    obs = flat(world.reset())
    oracle = marl_crowd.make_controller("oracle", world)
    with pytest.raises(RuntimeError, match="bound"):
        oracle(obs)  # raw observations: no world to predict
    bind_worlds(oracle, [world])
    with pytest.raises(ValueError, match="shape"):
        oracle(obs[:1])  # fewer rows than the bound worlds' robots
    moved = obs.clone()
    moved[:, 0] += 1.0
    with pytest.raises(ValueError, match="current state"):
        oracle(moved)  # rows that are not the bound world's robots now
    other = marl_crowd.make_world(2, seed=0, robot_model="unicycle")
    with pytest.raises(ValueError, match="unicycle"):
        bind_worlds(oracle, [other])


def test_a_non_privileged_controller_ignores_the_binding():
    world = marl_crowd.make_world(2, seed=0)
    obs = flat(world.reset())
    controller = marl_crowd.make_controller("goal_seeking", world)
    before = controller(obs)
    bind_worlds(controller, [world])
    assert torch.equal(controller(obs), before) and not hasattr(controller, "worlds")


@pytest.mark.parametrize("model", MODELS)
def test_several_world_batches_in_lockstep_are_planned_each_with_its_own_crowd(model):
    # evaluate.py steps one world batch per seed in lockstep with one controller: each batch must
    # score what it scores alone (a row planned against another batch's crowd would not)
    name = "oracle[horizon=6,headings=8,turn_rates=5]"

    def runs(seeds):  # 30-step episodes (timeouts count too): the runs must agree, not succeed
        worlds = [marl_crowd.make_world(2, seed=seed, robot_model=model, max_steps=30) for seed in seeds]
        return run_protocol(marl_crowd.make_controller(name, worlds[0]), worlds)

    together, alone = runs((1, 2)), runs((1,)) + runs((2,))
    assert [run["episodes"] for run in together] == [2, 2]
    for a, b in zip(together, alone, strict=True):
        assert all(a[key] == b[key] or (math.isnan(a[key]) and math.isnan(b[key])) for key in a)


def test_rollout_viewer_and_bench_bind_it(command):
    metrics = command("rollout").main(
        ["--controller", "oracle[horizon=5]", "--episodes", "2", "--robot-model", "unicycle"]
    )
    assert metrics["episodes"] == 2
    from marl_crowd.viewer.session import Session

    session = Session("goal_seeking", seed=0)
    session.set_controller("oracle[horizon=5]")  # binds it to the session's world
    assert session.step() and session.step()
    assert command("bench_controllers").measure("oracle[horizon=5]", "single_integrator", 4, 2, 1) > 0


def test_a_safety_filter_passes_the_worlds_on_to_the_oracle():
    world = marl_crowd.make_world(2, seed=3, max_steps=20)
    filtered = bound_oracle(world, "oracle[horizon=6,headings=8,turn_rates=5]+sf")
    observations = world.reset()
    controls = filtered(flat(observations))
    assert controls.shape == (2, 2) and filtered.safety_pass is not None
    assert torch.equal(filtered.safety_pass.u_nom, filtered.inner(flat(observations)))  # the oracle's plan
