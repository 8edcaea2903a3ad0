"""The PettingZoo view with several robots and learned / external pedestrians: PettingZoo's own API and
seed tests, what respawn means there, and the example that trains through it."""

import importlib.util
import pathlib

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test

import marl_crowd
from marl_crowd.policies.pedestrians import PedestrianNet, PedestrianObservationSpec

ROOT = pathlib.Path(__file__).resolve().parents[1]

# as in test_pettingzoo.py: a warning of PettingZoo's checks is a failed check, except the env's own
# note that parallel_api_test's reset(options={"options": 1}) is not a world option
pytestmark = pytest.mark.filterwarnings(
    "error::UserWarning",
    r"default:reset options \['options'\] are not world options:UserWarning",
)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A learned-pedestrian checkpoint (an untrained net: what matters here is that it drives)."""
    torch.manual_seed(0)
    path = str(tmp_path_factory.mktemp("peds") / "peds.pt")
    PedestrianNet(PedestrianObservationSpec(num_neighbors=3, see_robots=True)).save(path)
    return path


def configs(checkpoint):
    return {
        "robots_learned_and_external_pedestrians": {
            "num_robots": 3,
            "num_pedestrians": 6,
            "pedestrian_policy": {"external": 0.5, checkpoint: 0.5},
        },
        "robots_learned_pedestrians": {"num_robots": 2, "num_pedestrians": 4, "pedestrian_policy": checkpoint},
        "robots_external_pedestrians_adversarial": {
            "num_robots": 2,
            "num_pedestrians": 3,
            "pedestrian_policy": "external",
            "pedestrian_objective": "adversarial",
        },
    }


NAMES = (
    "robots_learned_and_external_pedestrians",
    "robots_learned_pedestrians",
    "robots_external_pedestrians_adversarial",
)


@pytest.mark.parametrize("name", NAMES)
def test_api(checkpoint, name):
    env = marl_crowd.parallel_env(max_steps=60, **configs(checkpoint)[name])
    parallel_api_test(env, num_cycles=200)


@pytest.mark.parametrize("name", NAMES)
def test_seed(checkpoint, name):
    parallel_seed_test(lambda: marl_crowd.parallel_env(max_steps=60, **configs(checkpoint)[name]), num_cycles=100)


def test_agents_are_the_robots_and_the_external_pedestrians(checkpoint):
    env = marl_crowd.parallel_env(motion_noise=False, **configs(checkpoint)["robots_learned_and_external_pedestrians"])
    env.reset(seed=0)
    assert env.agents == ["robot_0", "robot_1", "robot_2", "pedestrian_0", "pedestrian_1", "pedestrian_2"]
    before = env.world.positions[0, 3:].clone()
    env.step({agent: np.zeros(2, np.float32) for agent in env.agents})
    moved = (env.world.positions[0, 3:] - before).norm(dim=-1)
    assert (moved[:3] < 1e-6).all() and (moved[3:] > 0).all()  # the external ones stood, the learned ones walked


def test_respawn_is_refused_with_the_reason():
    # PettingZoo's agent lifecycle has no "start again": an ended agent leaves `agents` for the episode
    with pytest.raises(ValueError, match="one episode per robot"):
        marl_crowd.parallel_env(num_robots=2, respawn_robots=True)


def test_example_trains_both_policies_through_the_parallel_api():
    spec = importlib.util.spec_from_file_location("pettingzoo_ppo", ROOT / "examples" / "pettingzoo_ppo.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    policies = example.main(["--updates", "1", "--steps", "24", "--num-pedestrians", "4"])
    torch.manual_seed(0)  # the example's seed: the same initial weights, in the same order
    env = marl_crowd.parallel_env(num_robots=2, num_pedestrians=4, pedestrian_policy={"external": 0.5, "sfm": 0.5})
    initial = {
        "robot": example.ActorCritic(env.observation_space("robot_0").shape[0], 2),
        "pedestrian": example.ActorCritic(env.observation_space("pedestrian_0").shape[0], 2),
    }
    for name, policy in policies.items():
        for (key, trained), fresh in zip(policy.state_dict().items(), initial[name].state_dict().values(), strict=True):
            assert torch.isfinite(trained).all()
            if key.endswith("weight"):
                assert not torch.equal(trained, fresh), (name, key)
