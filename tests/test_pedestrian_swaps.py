"""Who the pedestrians are: mixtures, learned checkpoints, presets and swaps at reset."""

import pytest
import torch

import marl_crowd
from marl_crowd.config import FLAT_FIELDS, flat_value, world_config
from marl_crowd.drivers import assignment
from marl_crowd.presets import PRESETS


def test_mixture_and_per_pedestrian_assignment():
    assert assignment({"sfm": 0.5, "external": 0.5}, 4) == ("sfm", "sfm", "external", "external")
    assert assignment({"sfm": 0.25, "external": 0.75}, 8).count("external") == 6
    assert assignment(("sfm", "external", "sfm"), 3) == ("sfm", "external", "sfm")
    with pytest.raises(ValueError, match="fractions must sum to 1"):
        assignment({"sfm": 0.5, "external": 0.4}, 4)
    with pytest.raises(ValueError, match="one name per pedestrian"):
        assignment(("sfm", "sfm"), 3)
    with pytest.raises(ValueError, match="unknown policy 'zombie'; use one of .* or a checkpoint path"):
        assignment("zombie", 3)
    with pytest.raises(ValueError, match="no learned-pedestrian checkpoint"):
        assignment("missing/peds.pt", 3)


def test_mixed_crowd_external_and_scripted():
    world = marl_crowd.make_world(
        2, num_pedestrians=4, pedestrian_policy={"sfm": 0.5, "external": 0.5}, motion_noise=False
    )
    assert world.external_index.tolist() == [2, 3]
    with pytest.raises(
        ValueError,
        match=r"pedestrian_actions must have shape \(num_worlds, num_pedestrians, 2\) = "
        r"\(2, 2, 2\)",
    ):
        world.step(torch.zeros(2, 1, 2), torch.zeros(2, 4, 2))
    before = world.positions.clone()
    result = world.step(torch.zeros(2, 1, 2), torch.tensor([[[0.5, 0.0], [0.0, 0.0]]] * 2))
    moved = world.positions - before
    # pedestrians 2, 3 are agents 3, 4: one walks at 0.5 m/s along x, one is told to stand still
    torch.testing.assert_close(moved[:, 3], torch.tensor([[0.05, 0.0]] * 2), atol=1e-6, rtol=0)
    torch.testing.assert_close(moved[:, 4], torch.zeros(2, 2))
    assert (moved[:, 1:3].norm(dim=-1) > 0).all()  # the SFM ones walk
    assert result.pedestrian_rewards.shape == (2, 2)
    env = marl_crowd.parallel_env(num_pedestrians=4, pedestrian_policy={"sfm": 0.5, "external": 0.5})
    env.reset(seed=0)
    assert env.agents == ["robot_0", "pedestrian_2", "pedestrian_3"]


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_each_preset_changes_exactly_what_it_names(preset):
    base, changed = world_config(), world_config(preset=preset)
    differing = {name for name in FLAT_FIELDS if flat_value(base, name) != flat_value(changed, name)}
    assert differing == set(PRESETS[preset])
    # and the world built from it reads the change back
    world = marl_crowd.make_world(16, seed=0, preset=preset)
    R = world.num_robots
    expected_num = PRESETS[preset].get("num_pedestrians", 20)
    assert world.num_pedestrians == expected_num and world.positions.shape[1] == 1 + expected_num
    assert torch.all(world.radii[:, R:] == PRESETS[preset].get("pedestrian_radius", 0.4))
    low, high = PRESETS[preset].get("pedestrian_speed_range", (0.5, 1.5))
    speeds = world.preferred_speeds[:, R:]
    assert speeds.min() >= low and speeds.max() <= high
    assert [g.name for g in world.drivers] == [PRESETS[preset].get("pedestrian_policy", "sfm")]
    assert world.observations().shape == (16, 1, 14)  # the robot's spaces do not change


def test_swaps_at_reset_keep_the_robot_spaces():
    env = marl_crowd.parallel_env()
    space = env.observation_space("robot_0")
    obs, _ = env.reset(seed=0, options={"preset": "ood_dense"})
    assert env.world.num_pedestrians == 30 and env.observation_space("robot_0") is space
    assert space.contains(obs["robot_0"])
    env.reset(options={"pedestrian_radius": 0.5, "pedestrian_speed_range": (1.0, 2.0)})
    assert env.world.num_pedestrians == 30 and float(env.world.radii[0, 1]) == 0.5
    env.step({"robot_0": space.sample()[:2] * 0})
    with pytest.raises(ValueError, match="cannot change which pedestrians are 'external'"):
        env.reset(options={"pedestrian_policy": "external"})
    world = marl_crowd.make_world(3)
    with pytest.raises(ValueError, match=r"reconfigure cannot change \['robot_model'\]"):
        world.reconfigure(robot_model="unicycle")
    world.reconfigure(num_pedestrians=5)
    assert world.positions.shape == (3, 6, 2) and world.step(torch.zeros(3, 1, 2)).observations.shape == (3, 1, 14)


def test_learned_pedestrian_checkpoint_round_trip(tmp_path, command):
    script = command("train_pedestrians")
    path = str(tmp_path / "peds.pt")
    script.main(
        ["--out", path, "--num-worlds", "16", "--steps", "60", "--iterations", "400", "--num-pedestrians", "10"]
    )
    with pytest.raises(SystemExit):  # never overwrite silently
        script.main(["--out", path])

    learned = script.goal_progress(path, 16, 40, seed=5, num_pedestrians=10)
    # pedestrians that walk in random directions make no progress on average
    world = marl_crowd.make_world(16, seed=5, num_pedestrians=10, pedestrian_policy="external")
    gen, random_progress = torch.Generator().manual_seed(0), 0.0
    for _ in range(40):
        goals, before = world.goals[:, 1:].clone(), (world.positions[:, 1:] - world.goals[:, 1:]).norm(dim=-1)
        world.step(torch.zeros(16, 1, 2), torch.randn(16, 10, 2, generator=gen))
        random_progress += (before - (world.positions[:, 1:] - goals).norm(dim=-1)).mean().item() / 40
    assert learned > 0.04 and learned > 5 * abs(random_progress)

    env = marl_crowd.parallel_env(pedestrian_policy=path, num_pedestrians=10)
    env.reset(seed=0)
    before = env.world.positions.clone()
    env.step({"robot_0": [0.0, 0.0]})
    assert (env.world.positions[0, 1:] - before[0, 1:]).norm(dim=-1).mean() > 0.02


def test_bad_checkpoint_is_refused(tmp_path):
    path = tmp_path / "not_peds.pt"
    torch.save({"weights": 1}, path)
    with pytest.raises(ValueError, match="is not a learned-pedestrian checkpoint"):
        marl_crowd.make_world(1, pedestrian_policy=str(path))
