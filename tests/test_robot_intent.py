"""The robot slots' intent (``robot_intent``): each observed robot's goal direction after the scan,
by hand in both frames, its twin, the layout's checks, and the deploy twin reading past it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import marl_crowd
from marl_crowd.policies.observation import ObservationLayout
from marl_crowd.policies.observation.robot import split_observation
from marl_crowd.safety.deploy import split_observation as deploy_split


def two_robots(frame: str, step_path: str = "batched"):
    world = marl_crowd.make_world(
        1,
        num_robots=2,
        num_pedestrians=2,
        num_obstacles=2,
        num_robot_obstacles=1,
        robot_intent=True,
        observation_frame=frame,
        scenario="random",
        motion_noise=False,
        step_path=step_path,
    )
    world.reset()
    # robot 0 at the origin heading +y, bound for (3, 4); robot 1 at (2, 0), bound for (2, 5); two
    # pedestrians far off
    positions = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [-6.0, -6.0], [6.0, -6.0]]])
    goals = torch.tensor([[[3.0, 4.0], [2.0, 5.0], [6.0, 6.0], [-6.0, 6.0]]])
    headings = torch.tensor([[math.pi / 2, 0.0, 0.0, 0.0]])
    return world, world.set_state(positions=positions, goals=goals, headings=headings)


@pytest.mark.parametrize("frame", ["world", "robot"])
def test_each_robot_sees_its_teammates_goal_direction(frame):
    world, obs = two_robots(frame)
    layout = world.layout
    assert layout.robot_intent and layout.size == 8 + 6 * 2 + 2
    parts = split_observation(obs[0], layout)
    intent = parts.robot_intent  # (R, K_r, 2)
    assert intent is not None and intent.shape == (2, 1, 2)
    # robot 1 heads +y, robot 0 for (3, 4) from the origin; in the robot frame rotated by minus the
    # observer's heading (robot 0 faces +y, robot 1 +x)
    expected = [[0.0, 1.0], [0.6, 0.8]] if frame == "world" else [[1.0, 0.0], [0.6, 0.8]]
    torch.testing.assert_close(intent[:, 0], torch.tensor(expected), atol=1e-6, rtol=0)
    # everything before the intents is what the world without them observes
    plain = marl_crowd.make_world(
        1, num_robots=2, num_pedestrians=2, num_obstacles=2, num_robot_obstacles=1, observation_frame=frame,
        scenario="random", motion_noise=False,
    )  # fmt: skip
    plain.reset()
    before = plain.set_state(
        positions=torch.tensor([[[0.0, 0.0], [2.0, 0.0], [-6.0, -6.0], [6.0, -6.0]]]),
        goals=torch.tensor([[[3.0, 4.0], [2.0, 5.0], [6.0, 6.0], [-6.0, 6.0]]]),
        headings=torch.tensor([[math.pi / 2, 0.0, 0.0, 0.0]]),
    )
    assert torch.equal(obs[..., : plain.layout.size], before)


def test_an_empty_robot_slot_and_a_robot_on_its_goal_show_no_intent():
    world, _ = two_robots("world")
    positions = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [-6.0, -6.0], [6.0, -6.0]]])
    obs = world.set_state(positions=positions, goals=positions.clone())  # everyone on its goal
    assert torch.equal(split_observation(obs[0], world.layout).robot_intent, torch.zeros(2, 1, 2))
    far = torch.tensor([[[0.0, 0.0], [30.0, 0.0], [-6.0, -6.0], [6.0, -6.0]]])  # beyond the 20 m sensing radius
    obs = world.set_state(positions=far, goals=far + 1.0)
    assert torch.equal(split_observation(obs[0], world.layout).robot_intent, torch.zeros(2, 1, 2))


@pytest.mark.parametrize("frame", ["world", "robot"])
def test_the_fused_twin_writes_the_intents_as_torch_does(frame):
    """Random steps of 8 worlds of 3 robots among 6 pedestrians, both step paths from one seed."""
    runs = []
    for path in ("batched", "fused"):
        world = marl_crowd.make_world(
            8, seed=4, num_robots=3, num_pedestrians=6, num_obstacles=3, num_robot_obstacles=2,
            robot_intent=True, observation_frame=frame, scenario="random", step_path=path,
        )  # fmt: skip
        noise = torch.Generator().manual_seed(0)
        obs = [world.reset()]
        for _ in range(30):
            result = world.step((torch.rand(8, 3, 2, generator=noise) * 2 - 1) * 1.5)
            obs.append(result.observations)
            if bool(result.world_done.any()):
                world.reset(result.world_done)
        runs.append(torch.stack(obs))
    intents = runs[0][..., world.layout.intent]
    assert intents.abs().sum() > 0
    torch.testing.assert_close(runs[1], runs[0], atol=0, rtol=0)


def test_the_layout_and_the_world_refuse_intent_without_robot_slots():
    with pytest.raises(ValueError, match="robot_intent must be a bool, True only with num_robot_obstacles >= 1"):
        ObservationLayout(2, "world", "single_integrator", robot_intent=True)
    with pytest.raises(ValueError, match="robot_intent"):
        marl_crowd.make_world(1, num_robots=2, num_obstacles=2, robot_intent=True)
    # a layout saved before the option existed has no intents
    old = ObservationLayout(3, "world", "single_integrator", num_robot_obstacles=1).to_dict()
    del old["robot_intent"]
    assert not ObservationLayout.from_dict(old).robot_intent


def test_the_deploy_twin_reads_past_the_intents():
    world, obs = two_robots("world")
    flat = obs[0].numpy()
    parts = deploy_split(flat, 2, intent_slots=1)
    np.testing.assert_array_equal(parts["obstacle_pos"], split_observation(obs[0], world.layout).obstacle_pos.numpy())
    with pytest.raises(ValueError, match=r"shape \(N, 20\)"):
        deploy_split(flat, 2)  # the intents are not an observation of 20 floats
