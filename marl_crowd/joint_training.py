"""Joint training: the robots' PPO and the pedestrians' PPO, two rsl-rl learners stepping one world.

:class:`JointTrainer` builds one world batch whose pedestrians are external, the robots' view of it
(:class:`~marl_crowd.rl_env.CrowdVecEnv`, with the robot method's actor, :func:`~marl_crowd.training.make_runner`)
and the pedestrians' view (:class:`~marl_crowd.pedestrian_env.PedestrianVecEnv`), each with its own
:class:`~marl_crowd.training.CrowdRunner` -- its own rsl-rl ``PPO``, rollout storage, logger and
checkpoints (``log_dir/robots``, ``log_dir/pedestrians``). It drives the two ``PPO`` objects
itself (act / process_env_step / compute_returns / update), so one env step advances both:

1. each learner samples its actions from its own observations of the same state;
2. the world takes both (robot controls through the robots' VecEnv, which resets worlds whose
   robots have all ended), and each learner records its own rewards and dones of that step;
3. after ``steps_per_env`` steps (the robots' ``TrainConfig.steps_per_env``; the pedestrians'
   config must say the same) both compute their returns on the same rollout.

Update schedule (``schedule``): ``"simultaneous"`` -- both update after every rollout, each against
the other's policy of that rollout; ``"alternate"`` -- robots update after even iterations,
pedestrians after odd ones, the other learner's rollout then being dropped (its policy held fixed
for an iteration: a slower, steadier game).
"""

from __future__ import annotations

import dataclasses
import os
import time

import torch

from marl_crowd.pedestrian_env import PedestrianVecEnv
from marl_crowd.pedestrian_training import PedestrianTrainConfig, make_pedestrian_runner, save_pedestrian_policy
from marl_crowd.training import TrainConfig, export_run_policy, make_runner
from marl_crowd.world import CrowdWorld

SCHEDULES = ("simultaneous", "alternate")


class JointTrainer:
    """Robots (``robots``: method, PPO settings, world) and pedestrians (``pedestrians``: objective,
    PPO settings; its ``robot_controller``, ``num_worlds`` and ``world`` are unused -- the world is
    the robots' with every pedestrian external) learning in one world batch."""

    def __init__(
        self,
        robots: TrainConfig,
        pedestrians: PedestrianTrainConfig,
        schedule: str = "simultaneous",
        log_dir: str | None = None,
    ) -> None:
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
        if robots.steps_per_env != pedestrians.steps_per_env:
            raise ValueError(
                f"both learners collect the same rollout: steps_per_env must agree, got robots "
                f"{robots.steps_per_env}, pedestrians {pedestrians.steps_per_env}"
            )
        crowd = {key: value for key, value in pedestrians.world_options.items() if key != "discount"}
        self.robot_config = dataclasses.replace(robots, world={**robots.world, **crowd})
        self.pedestrian_config = pedestrians
        self.schedule = schedule
        self.robots, self.robot_env = make_runner(self.robot_config, _subdir(log_dir, "robots"))
        world = self.robot_env.world
        if not isinstance(world, CrowdWorld):
            raise ValueError("joint training drives the pedestrians of one scenario, not a mix of scenarios")
        self.pedestrian_env = PedestrianVecEnv(world)
        self.pedestrians, _ = make_pedestrian_runner(
            pedestrians, _subdir(log_dir, "pedestrians"), env=self.pedestrian_env
        )
        self.current_learning_iteration = 0

    def learns(self, it: int) -> tuple[bool, bool]:
        """Whether (robots, pedestrians) update after iteration ``it``."""
        if self.schedule == "simultaneous":
            return True, True
        return it % 2 == 0, it % 2 == 1

    def learn(self, iterations: int) -> None:
        """Run ``iterations`` joint iterations (rollout, then the schedule's updates)."""
        robot_env, pedestrian_env = self.robot_env, self.pedestrian_env
        runners = (self.robots, self.pedestrians)
        world = robot_env.world
        for runner in runners:
            runner.alg.train_mode()
            runner.logger.init_logging_writer()
        robot_obs, pedestrian_obs = robot_env.get_observations(), pedestrian_env.get_observations()
        start = self.current_learning_iteration
        try:
            for it in range(start, start + iterations):
                began = time.time()
                with torch.inference_mode():
                    for _ in range(self.robot_config.steps_per_env):
                        pedestrian_actions = self.pedestrians.alg.act(pedestrian_obs)
                        robot_actions = self.robots.alg.act(robot_obs)
                        robot_env.pedestrian_actions = pedestrian_actions.reshape(
                            world.num_worlds, pedestrian_env.num_pedestrians, 2
                        )
                        robot_obs, rewards, dones, extras = robot_env.step(robot_actions)
                        self.robots.alg.process_env_step(robot_obs, rewards, dones, extras)
                        self.robots.logger.process_env_step(rewards, dones, extras)
                        pedestrian_obs, rewards, dones, extras = pedestrian_env.observe(extras["result"])
                        self.pedestrians.alg.process_env_step(pedestrian_obs, rewards, dones, extras)
                        self.pedestrians.logger.process_env_step(rewards, dones, extras)
                    self.robots.alg.compute_returns(robot_obs)
                    self.pedestrians.alg.compute_returns(pedestrian_obs)
                collect_time = time.time() - began
                for runner, updates in zip(runners, self.learns(it), strict=True):
                    began = time.time()
                    if updates:
                        losses = runner.alg.update()
                    else:
                        runner.alg.storage.clear()
                        losses = {}
                    runner.current_learning_iteration = it
                    runner.logger.log(
                        it=it,
                        start_it=start,
                        total_it=start + iterations,
                        collect_time=collect_time,
                        learn_time=time.time() - began,
                        loss_dict=losses,
                        learning_rate=runner.alg.learning_rate,
                        action_std=runner.alg.get_policy().output_std,
                        rnd_weight=None,
                    )
                    if runner.logger.writer is not None and it % runner.cfg["save_interval"] == 0:
                        runner.save(os.path.join(runner.logger.log_dir, f"model_{it}.pt"))
                self.current_learning_iteration = it + 1
            for runner in runners:
                if runner.logger.writer is not None:
                    runner.save(os.path.join(runner.logger.log_dir, f"model_{runner.current_learning_iteration}.pt"))
        finally:
            for runner in runners:
                if runner.logger.writer is not None:
                    runner.logger.writer.close()

    def export(self, robot_policy: str, pedestrian_policy: str, overwrite: bool = False) -> None:
        """Write the robots' policy file (:func:`~marl_crowd.training.export_run_policy`) and the
        pedestrians' learned-pedestrian checkpoint."""
        export_run_policy(self.robots, self.robot_env, self.robot_config, robot_policy, overwrite=overwrite)
        save_pedestrian_policy(
            self.pedestrians,
            self.pedestrian_env,
            self.pedestrian_config,
            pedestrian_policy,
            overwrite=overwrite,
            metadata={"joint_with": self.robot_config.method, "schedule": self.schedule},
        )


def _subdir(log_dir: str | None, name: str) -> str | None:
    return None if log_dir is None else os.path.join(log_dir, name)


__all__ = ["SCHEDULES", "JointTrainer"]
