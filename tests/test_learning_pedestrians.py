"""Pedestrians that learn with RL: their rewards (social, adversarial), the pedestrian VecEnv, PPO
saved as a learned-pedestrian checkpoint, joint training with the robots, and adversaries that raise
a fixed robot controller's collision rate against SFM pedestrians."""

import copy
import math

import pytest
import torch
from tensordict import TensorDict

import marl_crowd
from marl_crowd.config import RewardConfig, world_config
from marl_crowd.evaluation import evaluate
from marl_crowd.joint_training import JointTrainer
from marl_crowd.pedestrian_env import PedestrianVecEnv, pedestrian_vec_env
from marl_crowd.pedestrian_training import (
    PedestrianTrainConfig,
    make_pedestrian_runner,
    pedestrian_net,
    save_pedestrian_policy,
)
from marl_crowd.policies.pedestrians import LearnedPedestrian
from marl_crowd.rewards import pedestrian_reward
from marl_crowd.training import TrainConfig

INF = math.inf
SMALL = {"num_pedestrians": 3, "max_steps": 30}


def reward(objective, **facts):
    """pedestrian_reward of one pedestrian; ``facts`` override a pedestrian far from everyone."""
    values = {
        "previous_distance": 5.0,
        "distance": 4.9,
        "reached": False,
        "previous_robot_gap": 3.0,
        "robot_gap": 3.0,
        "pedestrian_gap": 3.0,
        **facts,
    }
    tensors = {k: torch.tensor([[v]], dtype=torch.bool if k == "reached" else torch.float64) for k, v in values.items()}
    return pedestrian_reward(RewardConfig(pedestrian_objective=objective), **tensors).item()


def test_social_reward_hand_computed():
    assert reward("social") == pytest.approx(2.0 * 0.1)  # progress only
    assert reward("social", reached=True) == pytest.approx(0.2 + 1.0)
    assert reward("social", robot_gap=0.0) == pytest.approx(0.2 - 1.0)  # contact: no intrusion term on top
    assert reward("social", pedestrian_gap=-0.1) == pytest.approx(0.2 - 1.0)
    # clearance 0.05 m inside the 0.2 m personal space: -0.1 (1 - 0.05 / 0.2)
    assert reward("social", pedestrian_gap=0.05) == pytest.approx(0.2 - 0.1 * 0.75)
    assert reward("social", robot_gap=0.2) == pytest.approx(0.2)  # at the edge: nothing


def test_adversarial_reward_hand_computed():
    assert reward("adversarial", distance=1.0) == pytest.approx(0.0)  # its goal does not matter
    assert reward("adversarial", previous_robot_gap=1.0, robot_gap=0.8) == pytest.approx(0.2)  # closing 0.2 m
    assert reward("adversarial", previous_robot_gap=0.8, robot_gap=1.0) == pytest.approx(-0.2)
    # touching the robot: the gap is clipped at 0 (no reward for overlapping deeper), plus the bonus
    assert reward("adversarial", previous_robot_gap=0.1, robot_gap=-0.3) == pytest.approx(0.1 + 5.0)
    assert reward("adversarial", pedestrian_gap=0.0) == pytest.approx(-1.0)  # overlapping the crowd
    assert reward("adversarial", previous_robot_gap=INF, robot_gap=1.0) == 0.0  # a robot appeared
    assert reward("adversarial", previous_robot_gap=1.0, robot_gap=INF) == 0.0  # the robot left


def test_bad_objective_names_the_option():
    with pytest.raises(ValueError, match=r"pedestrian_objective must be one of \('social', 'adversarial'\)"):
        world_config(pedestrian_objective="chase")
    with pytest.raises(ValueError, match="objective must be one of"):
        PedestrianTrainConfig(objective="chase")


@pytest.mark.parametrize("objective, expected", [("social", 2.0 * 0.1 - 1.0), ("adversarial", 0.1 + 5.0)])
def test_contact_with_a_robot_that_collides_is_rewarded(objective, expected):
    # the robot drives 0.15 m into a still pedestrian 0.1 m away and its episode ends (it leaves the
    # world in that step); the pedestrian's contact with it still counts
    world = marl_crowd.make_world(
        1,
        num_pedestrians=1,
        pedestrian_policy="external",
        motion_noise=False,
        scenario="random",
        pedestrian_objective=objective,
    )
    world.set_state(
        positions=torch.tensor([[[0.0, 0.0], [0.8, 0.0]]]),
        goals=torch.tensor([[[5.0, 0.0], [0.8, 5.1]]]),
        velocities=torch.zeros(1, 2, 2),
        preferred_speeds=torch.tensor([[1.5, 1.0]]),
    )
    result = world.step(torch.tensor([[[1.5, 0.0]]]), torch.tensor([[[0.0, 1.0]]]))  # the pedestrian moves 0.1 m
    assert result.episodes.collision_pedestrian.tolist() == [True] and not world.present[0, 0]
    assert result.pedestrian_rewards[0, 0].item() == pytest.approx(expected, abs=1e-5)


def test_pedestrian_vec_env_agents_and_episodes():
    env = pedestrian_vec_env(4, "goal_seeking", seed=0, **SMALL)
    assert env.num_envs == 4 * 3 and env.world.external_pedestrians
    assert env.get_observations()["policy"].shape == (12, 8 + 6 * 4)
    ended = 0
    for _ in range(31):  # the robots time out at 30 steps at the latest: every world ends once
        obs, rewards, dones, extras = env.step(torch.zeros(12, 2))
        assert rewards.shape == dones.shape == (12,) and torch.equal(extras["time_outs"], dones)
        assert torch.equal(dones.reshape(4, 3), dones.reshape(4, 3)[:, :1].expand(4, 3))  # a world's pedestrians
        ended += int(dones.reshape(4, 3)[:, 0].sum())
        assert torch.equal(env.episode_length_buf.reshape(4, 3)[:, 0], env.world.steps)
    assert ended >= 4 and env.world.present[:, :1].all()  # ended worlds were reset
    with pytest.raises(ValueError, match=r"actions must have shape \(num_envs, 2\) = \(12, 2\)"):
        env.step(torch.zeros(12, 3))


def test_pedestrian_vec_env_refuses_what_it_cannot_drive():
    with pytest.raises(ValueError, match="needs external pedestrians"):
        PedestrianVecEnv(marl_crowd.make_world(2, num_pedestrians=2))
    env = pedestrian_vec_env(2, None, **SMALL)
    with pytest.raises(RuntimeError, match="no robot controller"):
        env.step(torch.zeros(env.num_envs, 2))


def trained(seed=0, iterations=2, **options):
    cfg = PedestrianTrainConfig(num_worlds=8, steps_per_env=8, num_mini_batches=2, seed=seed, world=SMALL, **options)
    runner, env = make_pedestrian_runner(cfg)
    runner.learn(iterations)
    return runner, env, cfg


def test_checkpoint_commands_the_actors_mean_and_drives_any_world(tmp_path):
    runner, env, cfg = trained()
    actor = runner.alg.get_policy()
    assert actor.obs_normalizer.count > 0  # a normaliser that is not the identity is folded in
    observations = env.get_observations()
    with torch.no_grad():
        torch.testing.assert_close(
            pedestrian_net(actor, env, cfg)(observations["policy"]), actor(observations), atol=1e-5, rtol=1e-5
        )
    path = str(tmp_path / "peds.pt")
    save_pedestrian_policy(runner, env, cfg, path)
    policy = LearnedPedestrian.from_checkpoint(path)
    assert policy.net.observation == env.observation_spec and policy.metadata["train_config"]["objective"] == "social"
    # the world's own observation settings differ (2 neighbours, pedestrians blind to robots): the
    # checkpoint rebuilds the observation it was trained on
    world = marl_crowd.make_world(3, seed=1, pedestrian_policy=path, pedestrian_neighbors=2, **SMALL)
    with torch.no_grad():
        expected = actor(TensorDict({"policy": _observations_as_trained(world, env)}, batch_size=[9]))
    speeds = world.preferred_speeds[:, 1:].reshape(-1, 1)
    expected = expected * torch.clamp(speeds / expected.norm(dim=-1, keepdim=True), max=1.0)
    torch.testing.assert_close(policy(world.crowd_state()).reshape(-1, 2), expected, atol=1e-5, rtol=1e-5)
    world.step(torch.zeros(3, 1, 2))


def _observations_as_trained(world, env):
    from marl_crowd.policies.pedestrians.learned import observe

    return observe(world.crowd_state(), env.observation_spec).reshape(-1, env.observation_spec.size)


def test_pedestrian_training_is_deterministic():
    a, b = trained(seed=3, iterations=1)[0], trained(seed=3, iterations=1)[0]
    for x, y in zip(a.alg.get_policy().state_dict().values(), b.alg.get_policy().state_dict().values(), strict=True):
        assert torch.equal(x, y)


def parameters(runner):
    return copy.deepcopy(
        {
            **runner.alg.get_policy().state_dict(),
            **{f"critic.{k}": v for k, v in runner.alg.critic.state_dict().items()},
        }
    )


def changed(before, runner):
    after = parameters(runner)
    return {key for key in before if key.endswith("weight") and not torch.equal(before[key], after[key])}


def joint(schedule):
    robots = TrainConfig(method="ppo", num_envs=8, steps_per_env=8, num_mini_batches=2, world=SMALL)
    pedestrians = PedestrianTrainConfig(steps_per_env=8, num_mini_batches=2)
    return JointTrainer(robots, pedestrians, schedule=schedule)


def test_joint_run_changes_both_learners():
    trainer = joint("simultaneous")
    assert trainer.robot_env.world is trainer.pedestrian_env.world and trainer.robot_env.world.external_pedestrians
    robots, pedestrians = parameters(trainer.robots), parameters(trainer.pedestrians)
    trainer.learn(2)
    assert changed(robots, trainer.robots) == {k for k in robots if k.endswith("weight")}
    assert changed(pedestrians, trainer.pedestrians) == {k for k in pedestrians if k.endswith("weight")}
    assert trainer.robots.current_learning_iteration == trainer.pedestrians.current_learning_iteration == 1


def test_alternate_schedule_updates_one_learner_per_iteration():
    trainer = joint("alternate")
    robots, pedestrians = parameters(trainer.robots), parameters(trainer.pedestrians)
    trainer.learn(1)  # iteration 0: the robots only
    assert changed(robots, trainer.robots) and not changed(pedestrians, trainer.pedestrians)
    robots = parameters(trainer.robots)
    trainer.learn(1)  # iteration 1: the pedestrians only
    assert not changed(robots, trainer.robots) and changed(pedestrians, trainer.pedestrians)


def test_joint_trainer_checks_its_schedule_and_rollouts():
    with pytest.raises(ValueError, match="schedule must be one of"):
        JointTrainer(TrainConfig(), PedestrianTrainConfig(), schedule="random")
    with pytest.raises(ValueError, match="steps_per_env must agree"):
        JointTrainer(TrainConfig(steps_per_env=8), PedestrianTrainConfig(steps_per_env=16))


def test_script_trains_alone_and_jointly(command, tmp_path):
    script = command("train_pedestrians_rl")
    tiny = [
        "--iterations",
        "1",
        "--num-worlds",
        "4",
        "--steps-per-env",
        "4",
        "--num-mini-batches",
        "1",
        "--num-pedestrians",
        "2",
        "--max-steps",
        "20",
    ]
    alone = script.main(["--out", str(tmp_path / "adv.pt"), "--objective", "adversarial", *tiny])
    assert LearnedPedestrian.from_checkpoint(alone).metadata["train_config"]["objective"] == "adversarial"
    robot = str(tmp_path / "robot.pt")
    together = script.main(["--out", str(tmp_path / "joint.pt"), "--joint-method", "ppo", "--robot-out", robot, *tiny])
    world = marl_crowd.make_world(2, pedestrian_policy=together, num_pedestrians=2)
    controller = marl_crowd.make_controller(robot, world)
    world.step(controller(world.observations().reshape(2, -1)).reshape(2, 1, 2))


# A small open world, one pedestrian per world (its one neighbour slot then always holds the robot),
# which a goal-seeking robot crosses in about 5 s.
ADVERSARY_WORLD = {
    "scenario": "random",
    "arena_size": 10.0,
    "min_start_goal_distance": 6.0,
    "num_pedestrians": 1,
    "max_steps": 80,
}


@pytest.mark.slow  # about 15 s
def test_adversarial_pedestrians_raise_the_collision_rate_of_a_fixed_controller(tmp_path):
    cfg = PedestrianTrainConfig(
        objective="adversarial",
        robot_controller="goal_seeking",
        num_worlds=256,
        steps_per_env=16,
        seed=0,
        world=ADVERSARY_WORLD,
    )
    runner, env = make_pedestrian_runner(cfg)
    runner.learn(25)
    path = str(tmp_path / "adversary.pt")
    save_pedestrian_policy(runner, env, cfg, path)
    rates = {}
    for crowd in ("sfm", path):
        result = evaluate("goal_seeking", seeds=4, episodes=128, pedestrian_policy=crowd, **ADVERSARY_WORLD)
        rates[crowd] = result["summary"]["collision_rate"]["mean"]
    # measured: 18 % against SFM, 28 % against the adversary (512 episodes each; std error ~2 %)
    assert rates[path] > rates["sfm"] + 6.0, rates
