"""The batched world: shapes, independent resets, multi-robot worlds, observations, scenarios."""

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import marl_crowd
from marl_crowd.config import PLACEMENT_GAP


def run(world, steps):
    controller = marl_crowd.make_controller("goal_seeking", world)
    obs = world.reset()
    trajectory = []
    for _ in range(steps):
        result = world.step(controller(obs))
        obs = world.reset(result.world_done) if bool(result.world_done.any()) else result.observations
        trajectory.append(world.positions.clone())
    return torch.stack(trajectory)


def test_shapes_and_dtypes():
    world = marl_crowd.make_world(5, num_robots=2, num_pedestrians=7, num_obstacles=3)
    obs = world.reset()
    assert obs.shape == (5, 2, 8 + 6 * 3) and obs.dtype == torch.float32
    result = world.step(torch.zeros(5, 2, 2))
    assert result.rewards.shape == (5, 2) and result.terminated.dtype == torch.bool
    assert result.world_done.shape == (5,) and world.positions.shape == (5, 9, 2)
    assert world.pedestrian_observations().shape == (5, 7, 8 + 6 * 4)


def test_same_seed_same_run_different_seed_different_run():
    a = run(marl_crowd.make_world(16, seed=7), 150)
    b = run(marl_crowd.make_world(16, seed=7), 150)
    c = run(marl_crowd.make_world(16, seed=8), 150)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_reset_mask_touches_only_masked_worlds():
    world = marl_crowd.make_world(4, seed=0)
    for _ in range(3):
        world.step(torch.zeros(4, 1, 2))
    before = world.positions.clone()
    world.reset(torch.tensor([False, True, False, False]))
    assert torch.equal(world.positions[[0, 2, 3]], before[[0, 2, 3]])
    assert not torch.equal(world.positions[1], before[1])
    assert world.steps.tolist() == [3, 0, 3, 3]
    with pytest.raises(ValueError, match="reset mask must be a bool tensor of shape"):
        world.reset(torch.tensor([1, 0, 0, 0]))


def test_finished_worlds_do_not_hold_back_the_others():
    world = marl_crowd.make_world(32, seed=0, max_steps=100)
    controller = marl_crowd.make_controller("goal_seeking", world)
    obs, episodes = world.reset(), 0
    for _ in range(250):
        result = world.step(controller(obs))
        episodes += len(result.episodes)
        obs = world.reset(result.world_done) if bool(result.world_done.any()) else result.observations
    assert episodes > 32 * 2  # every world ran several episodes, each at its own pace
    assert int(world.steps.max()) <= 100 and len(set(world.steps.tolist())) > 1


@pytest.mark.parametrize(
    "bad, error, message",
    [
        (
            torch.zeros(2, 1, 3),
            ValueError,
            r"robot_actions must have shape \(num_worlds, num_robots, 2\) = \(2, 1, 2\)",
        ),
        (torch.zeros(2, 2), ValueError, r"must have shape"),
        (torch.full((2, 1, 2), float("nan")), ValueError, r"robot_actions must be finite"),
        (torch.zeros(2, 1, 2, dtype=torch.long), TypeError, r"floating-point"),
        ([[0.0, 0.0]], TypeError, r"torch.Tensor"),
    ],
)
def test_bad_robot_actions(bad, error, message):
    world = marl_crowd.make_world(2)
    with pytest.raises(error, match=message):
        world.step(bad)


def test_pedestrian_actions_only_for_external_pedestrians():
    with pytest.raises(ValueError, match="must be None"):
        marl_crowd.make_world(1).step(torch.zeros(1, 1, 2), torch.zeros(1, 20, 2))
    external = marl_crowd.make_world(1, pedestrian_policy="external", num_pedestrians=3)
    with pytest.raises(ValueError, match="pedestrian_actions are required"):
        external.step(torch.zeros(1, 1, 2))
    result = external.step(torch.zeros(1, 1, 2), torch.zeros(1, 3, 2))
    assert result.pedestrian_rewards.shape == (1, 3) and result.pedestrian_observations.shape == (1, 3, 32)


def test_robots_see_and_hit_each_other():
    world = marl_crowd.make_world(1, num_robots=2, num_pedestrians=1, pedestrian_policy="external", motion_noise=False)
    obs = world.set_state(
        positions=torch.tensor([[[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]]]),
        goals=torch.tensor([[[-5.0, 0.0], [5.0, 0.0], [5.0, 5.0]]]),
        velocities=torch.zeros(1, 3, 2),
    )
    # robot 0's nearest obstacle is robot 1: [x, y, vx, vy, R, mask]
    torch.testing.assert_close(obs[0, 0, 8:], torch.tensor([1.0, 0.0, 0.0, 0.0, 0.3, 1.0]))
    result = world.step(torch.tensor([[[1.5, 0.0], [-1.5, 0.0]]]), torch.zeros(1, 1, 2))
    assert result.clearance[0].tolist() == pytest.approx([0.1, 0.1], abs=1e-6)
    result = world.step(torch.tensor([[[1.5, 0.0], [-1.5, 0.0]]]), torch.zeros(1, 1, 2))
    assert result.terminated[0].tolist() == [True, True] and result.episodes.collision.tolist() == [True, True]


def test_finished_robot_leaves_the_world():
    world = marl_crowd.make_world(1, num_robots=2, num_pedestrians=1, pedestrian_policy="external", motion_noise=False)
    world.set_state(
        positions=torch.tensor([[[0.0, 0.0], [3.0, 0.0], [4.0, 4.0]]]),
        goals=torch.tensor([[[0.2, 0.0], [-5.0, 0.0], [5.0, 5.0]]]),
        velocities=torch.zeros(1, 3, 2),
    )
    result = world.step(torch.zeros(1, 2, 2), torch.zeros(1, 1, 2))  # robot 0 is within 0.3 m of its goal
    assert result.terminated[0].tolist() == [True, False] and not bool(result.world_done[0])
    # robot 1 walks through robot 0's spot without colliding, and no longer observes it
    obs = result.observations
    assert obs[0, 1, 8:11].tolist() == pytest.approx([4.0, 4.0, 0.0])  # nearest is now the pedestrian
    for _ in range(20):
        result = world.step(torch.tensor([[[0.0, 0.0], [-1.5, 0.0]]]), torch.zeros(1, 1, 2))
        assert not bool(result.terminated[0, 1])


def test_k_nearest_within_sensing_radius_and_robot_frame():
    kwargs = {
        "num_pedestrians": 3,
        "pedestrian_policy": "external",
        "motion_noise": False,
        "num_obstacles": 4,
        "sensing_radius": 3.0,
    }
    state = {
        "positions": torch.tensor([[[0.0, 0.0], [0.0, 2.0], [1.0, 0.0], [4.0, 0.0]]]),
        "goals": torch.tensor([[[0.0, 5.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]]),
        "velocities": torch.tensor([[[0.0, 1.0], [0.5, 0.0], [0.0, 0.0], [0.0, 0.0]]]),
        "headings": torch.tensor([[math.pi / 2, 0.0, 0.0, 0.0]]),
    }
    world = marl_crowd.make_world(1, **kwargs)
    obs = world.set_state(**state)[0, 0]
    assert obs[:8].tolist() == pytest.approx([0, 0, 0, 5, 0, 1, math.pi / 2, 0.3])
    slots = obs[8:].reshape(4, 6)
    assert slots[0].tolist() == pytest.approx([1.0, 0.0, 0.0, 0.0, 0.4, 1.0])  # nearest first
    assert slots[1].tolist() == pytest.approx([0.0, 2.0, 0.5, 0.0, 0.4, 1.0])
    assert slots[2:].abs().sum() == 0  # the agent 4 m away is out of range; the last slot is empty

    robot_frame = marl_crowd.make_world(1, observation_frame="robot", **kwargs)
    slots = robot_frame.set_state(**state)[0, 0, 8:].reshape(4, 6)
    # heading +90 deg: world +x is robot -y, world +y is robot +x
    assert slots[0, :2].tolist() == pytest.approx([0.0, -1.0], abs=1e-6)
    assert slots[1, :4].tolist() == pytest.approx([2.0, 0.0, 0.0, -0.5], abs=1e-6)
    own = robot_frame.observations()[0, 0, :8]
    assert own.tolist() == pytest.approx([0, 0, 5, 0, 1, 0, 0, 0.3], abs=1e-6)


@pytest.mark.parametrize("scenario", ["random", "circle_crossing", "square_crossing"])
@pytest.mark.parametrize("robot_model", ["single_integrator", "unicycle"])
def test_scenarios_place_without_overlap(scenario, robot_model):
    world = marl_crowd.make_world(64, seed=0, scenario=scenario, robot_model=robot_model, num_robots=2)
    gaps = torch.cdist(world.positions, world.positions) - world.radii[:, :, None] - world.radii[:, None, :]
    gaps = gaps + torch.eye(world.num_agents) * 1e9
    assert gaps.min() >= PLACEMENT_GAP - 1e-5
    start_goal = (world.positions[:, :2] - world.goals[:, :2]).norm(dim=-1)
    assert start_goal.min() >= world.config.robot.start_goal_distance
    assert world.positions.abs().max() <= 6.0 + 1e-5


def test_circle_and_square_crossing_goals():
    circle = marl_crowd.make_world(8, seed=0, scenario="circle_crossing")
    peds = slice(1, None)
    torch.testing.assert_close(circle.goals[:, peds], -circle.positions[:, peds], atol=0.51, rtol=0)
    square = marl_crowd.make_world(8, seed=0, scenario="square_crossing")
    assert (torch.sign(square.goals[:, peds, 0]) == -torch.sign(square.positions[:, peds, 0])).all()


def test_pedestrian_gets_a_new_goal_on_arrival():
    world = marl_crowd.make_world(1, num_pedestrians=1, pedestrian_policy="external", motion_noise=False)
    world.set_state(
        positions=torch.tensor([[[-5.0, -5.0], [0.0, 0.0]]]),
        goals=torch.tensor([[[5.0, 5.0], [0.25, 0.0]]]),
        velocities=torch.zeros(1, 2, 2),
    )
    world.preferred_speeds[0, 1] = 1.0
    result = world.step(torch.zeros(1, 1, 2), torch.tensor([[[1.0, 0.0]]]))
    assert not torch.allclose(world.goals[0, 1], torch.tensor([0.25, 0.0]))
    assert result.pedestrian_rewards[0, 0].item() == pytest.approx(2 * 0.1 + 1.0, abs=1e-6)  # progress + bonus


def test_set_state_validates():
    world = marl_crowd.make_world(1)
    with pytest.raises(TypeError, match="unknown field"):
        world.set_state(radii=torch.zeros(1, 21))
    with pytest.raises(ValueError, match=r"positions must have shape \(1, 21, 2\)"):
        world.set_state(positions=torch.zeros(21, 2))


# ---------------------------------------------------------------------------- huge and non-finite actions


@pytest.mark.parametrize("path", ["fused", "batched"])
def test_huge_finite_actions_move_at_v_max_in_their_direction(path):
    # 1e20: its float32 norm overflows (1e19 does not); 3e38: near float32's largest
    commands = torch.tensor([[[1e20, 0.0]], [[3e38, -3e38]], [[-1e30, 2e29]], [[1e19, 1e19]], [[3.0, 4.0]]])
    world = marl_crowd.make_world(len(commands), num_pedestrians=4, seed=2, step_path=path)
    before = world.positions[:, 0].clone()
    world.step(commands)
    direction = commands[:, 0].double() / commands[:, 0].double().norm(dim=-1, keepdim=True)
    expected = 1.5 * direction.float()
    torch.testing.assert_close(world.velocities[:, 0], expected)
    torch.testing.assert_close(world.controls[:, 0], expected)
    torch.testing.assert_close(world.positions[:, 0], before + 0.1 * expected)
    assert (world._fused is not None) is (path == "fused")


def test_huge_actions_step_alike_on_both_paths():
    runs = []
    for path in ("fused", "batched"):
        world = marl_crowd.make_world(3, num_pedestrians=6, seed=5, step_path=path)
        scale = torch.Generator().manual_seed(0)
        for _ in range(20):
            world.step(
                (torch.rand(3, 1, 2, generator=scale) - 0.5) * 10.0 ** torch.randint(0, 39, (3, 1, 1), generator=scale)
            )
        runs.append((world.positions.clone(), world.velocities.clone(), world.returns.clone()))
    for fused, batched in zip(*runs, strict=True):
        assert torch.equal(fused, batched)


def test_huge_unicycle_actions_clamp_as_before():
    world = marl_crowd.make_world(2, robot_model="unicycle", num_pedestrians=4, seed=2, step_path="batched")
    twin = marl_crowd.make_world(2, robot_model="unicycle", num_pedestrians=4, seed=2, step_path="batched")
    world.step(torch.tensor([[[3e38, -1e20]], [[-1e20, 3e38]]]))
    twin.step(torch.tensor([[[3.0, -4.0]], [[-3.0, 4.0]]]))  # beyond the limits too
    assert torch.equal(world.positions, twin.positions) and torch.equal(world.controls, twin.controls)
    torch.testing.assert_close(world.controls[:, 0], torch.tensor([[1.5, -math.pi / 2], [-1.5, math.pi / 2]]))


@pytest.mark.parametrize("path", ["fused", "batched"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_actions_are_an_error_and_nothing_moves(path, bad):
    world = marl_crowd.make_world(2, num_pedestrians=4, seed=2, step_path=path)
    before = world.positions.clone()
    actions = torch.zeros(2, 1, 2)
    actions[1, 0, 1] = bad
    with pytest.raises(ValueError, match=r"^robot_actions must be finite; got NaN or inf at index \(1, 0, 1\)$"):
        world.step(actions)
    assert torch.equal(world.positions, before) and int(world.steps.max()) == 0


# ---------------------------------------------------------------------------- seeds


def test_seeds_are_64_bit():
    top = marl_crowd.make_world(1, num_pedestrians=2, seed=2**64 - 1)
    assert top.generator.initial_seed() == 2**64 - 1
    marl_crowd.make_world(1, num_pedestrians=2, seed=np.int64(7))
    for bad in (2**64, 2**70, -1, True, 1.5, "3"):
        with pytest.raises(
            ValueError,
            match=r"^seed must be an integer from 0 to 2\*\*64 - 1 = 18446744073709551615, "
            rf"got {re.escape(repr(bad))}$",
        ):
            marl_crowd.make_world(1, num_pedestrians=2, seed=bad)
    with pytest.raises(ValueError, match=r"^seed must be an integer from 0 to 2\*\*64 - 1"):
        top.seed(2**64)


# ---------------------------------------------------------------------------- the command line

ROLLOUT = Path(__file__).resolve().parent.parent / "scripts" / "rollout.py"


@pytest.mark.parametrize(
    "arguments, message",
    [
        (
            ["--seed", str(2**70)],
            r"seed must be an integer from 0 to 2\*\*64 - 1 = 18446744073709551615, got "
            r"1180591620717411303424",
        ),
        (["--seed", "2**70"], r"argument --seed: invalid int value: '2\*\*70'"),
        (["--wall-half-extent", "1"], r"wall_half_extent must be >= 9.485 m: scenario 'paper' places starts and goals"),
        (["--v-max", "inf"], r"v_max must be a number > 0 m/s \(finite\), got inf"),
        (["--dt", "1e6"], r"dt must be <= 2 robot_radius / v_max = 2 x 0.3 / 1.5 = 0.4 s"),
    ],
)
def test_rollout_refuses_impossible_settings_in_one_line(arguments, message):
    result = subprocess.run(
        [sys.executable, str(ROLLOUT), "--episodes", "2", "--num-pedestrians", "2", *arguments],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2 and result.stdout == ""
    error, hint = result.stderr.splitlines()
    assert re.match(rf"rollout.py: error: {message}", error), error
    assert hint == "(see rollout.py --help for the options)"
