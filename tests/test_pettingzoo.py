"""The PettingZoo view: API and seed tests of pettingzoo itself, determinism, action validation."""

import os

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import marl_crowd

# A warning in PettingZoo's checks is a failed check: every UserWarning here is an error (PettingZoo's
# parallel_api_test reports its findings with warnings.warn, e.g. "Live agent was not given
# observation"). One warning is the env's own, on purpose: parallel_api_test calls
# reset(options={"options": 1}) to see that reset takes options, and the env says that it ignored a
# key that is not a world option. That one stays a warning (it is shown in the summary), not an error.
pytestmark = pytest.mark.filterwarnings(
    "error::UserWarning",
    r"default:reset options \['options'\] are not world options:UserWarning",
)

OFFICE_MAP = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "maps", "office.yaml")
CONFIGS = {
    "default": {},
    "external_pedestrians": {"pedestrian_policy": "external", "num_pedestrians": 6},
    "three_robots": {"num_robots": 3},
    "unicycle": {"robot_model": "unicycle"},
    **{
        scene: {"scenario": scene, "num_pedestrians": 8}
        for scene in ("corridor", "doorway", "intersection", "parallel_traffic", "room")
    },
    "map": {"scenario": f"map[file={OFFICE_MAP}]", "num_pedestrians": 8},
}


@pytest.mark.parametrize("kwargs", CONFIGS.values(), ids=CONFIGS.keys())
def test_pettingzoo_api(kwargs):
    parallel_api_test(marl_crowd.parallel_env(max_steps=60, **kwargs), num_cycles=200)


@pytest.mark.parametrize("kwargs", CONFIGS.values(), ids=CONFIGS.keys())
def test_pettingzoo_seed(kwargs):
    parallel_seed_test(lambda: marl_crowd.parallel_env(max_steps=60, **kwargs), num_cycles=100)


def rollout(seed, steps=80, **kwargs):
    env = marl_crowd.parallel_env(max_steps=steps, **kwargs)
    obs, _ = env.reset(seed=seed)
    for i, agent in enumerate(env.possible_agents):
        env.action_space(agent).seed(seed + i)
    trajectory = [env.state()]
    while env.agents:
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        obs, *_ = env.step(actions)
        trajectory.append(env.state())
    return np.stack(trajectory)


@pytest.mark.parametrize("kwargs", [{}, {"num_robots": 2, "pedestrian_policy": "external", "num_pedestrians": 4}])
def test_same_seed_same_trajectory_different_seed_different(kwargs):
    a, b, c = rollout(3, **kwargs), rollout(3, **kwargs), rollout(4, **kwargs)
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)


def test_spaces_cached_and_observations_inside():
    env = marl_crowd.parallel_env(pedestrian_policy="external", num_pedestrians=3)
    obs, infos = env.reset(seed=0)
    assert env.agents == ["robot_0", "pedestrian_0", "pedestrian_1", "pedestrian_2"]
    for agent in env.agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert obs[agent].dtype == np.float32 and env.observation_space(agent).contains(obs[agent])
    assert env.state().shape == env.state_space.shape and env.state().dtype == np.float32
    assert env.metadata["observation_layout"]["num_obstacles"] == 1


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.array([np.nan, 0.0]), "must be finite"),
        (np.array([np.inf, 0.0]), "must be finite"),
        (np.zeros(3), r"shape \(2,\)"),
        (np.zeros((1, 2)), r"shape \(2,\)"),
    ],
)
def test_invalid_actions_raise(bad, message):
    env = marl_crowd.parallel_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step({"robot_0": bad})


def test_missing_unknown_and_finished_actions_raise():
    env = marl_crowd.parallel_env(max_steps=2)
    env.reset(seed=0)
    with pytest.raises(KeyError, match="missing action"):
        env.step({})
    with pytest.raises(KeyError, match="not live"):
        env.step({"robot_0": np.zeros(2), "robot_7": np.zeros(2)})
    env.step({"robot_0": np.zeros(2)})
    _, _, term, trunc, infos = env.step({"robot_0": np.zeros(2)})
    assert trunc["robot_0"] and not term["robot_0"] and infos["robot_0"]["episode"]["timeout"]
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"robot_0": np.zeros(2)})


def test_render_rgb_array_shows_agents():
    env = marl_crowd.parallel_env(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    orange = (frame[..., 0] > 200) & (frame[..., 1] > 100) & (frame[..., 1] < 160) & (frame[..., 2] < 60)
    assert orange.sum() > 500  # 20 pedestrian discs are drawn
    with pytest.raises(ValueError, match="render_mode"):
        marl_crowd.parallel_env(render_mode="human")


@pytest.mark.parametrize("action", [[1e20, 0.0], [3e38, -3e38], [-1e300, 1e299], [2e19, 1.5e19]])
def test_huge_finite_actions_move_a_robot_at_v_max_in_their_direction(action):
    env = marl_crowd.parallel_env(num_pedestrians=2, pedestrian_policy="external", motion_noise=False)
    env.reset(seed=0)
    before = env.world.positions[0, 0].numpy().copy()
    env.step({"robot_0": np.array(action), "pedestrian_0": [1e300, 0.0], "pedestrian_1": [0.0, -3e38]})
    shrunk = np.array(action) / np.abs(action).max()  # its norm would overflow even in float64
    direction = shrunk / np.hypot(*shrunk)
    np.testing.assert_allclose(env.world.velocities[0, 0].numpy(), 1.5 * direction, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(env.world.positions[0, 0].numpy(), before + 0.15 * direction, rtol=1e-6, atol=1e-6)
    speeds = env.world.preferred_speeds[0, 1:].numpy()
    np.testing.assert_allclose(env.world.velocities[0, 1:].numpy(), [[speeds[0], 0.0], [0.0, -speeds[1]]], rtol=1e-6)


def test_huge_unicycle_actions_clamp_each_component():
    env = marl_crowd.parallel_env(robot_model="unicycle", num_pedestrians=2)
    env.reset(seed=0)
    env.step({"robot_0": [1e300, -3e38]})
    np.testing.assert_allclose(env.world.controls[0, 0].numpy(), [1.5, -np.pi / 2], rtol=1e-6)
