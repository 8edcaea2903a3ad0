"""rsl-rl ``VecEnv`` view of a world batch whose agents are its external pedestrians (``pedestrian_vec_env``).

One env per external pedestrian: env ``b * P + p`` is external pedestrian p of world b (B worlds x
P external pedestrians), all sharing one policy (parameter sharing). Observations are
``{"policy": (num_envs, 8 + 6 K_p)}`` (:mod:`marl_crowd.policies.observation.pedestrian`); actions
(num_envs, 2) are velocities in m/s, which the world saturates at each pedestrian's preferred
speed v_pref; rewards are the world's pedestrian rewards, social or adversarial by
``reward.pedestrian_objective`` (:func:`marl_crowd.rewards.pedestrian_reward`).

The robots are driven by a fixed controller (any name :func:`~marl_crowd.make_controller` takes,
or an exported policy file), or by a second learner: in joint training
(:mod:`marl_crowd.joint_training`) the robots' VecEnv steps the world and hands each step to
:meth:`PedestrianVecEnv.observe`.

A pedestrian's episode is its world's: when every robot of a world has ended, the world resets and
the episodes of its pedestrians end, as time-outs (rsl-rl bootstraps them: a pedestrian's task
has no terminal state). With ``respawn_robots`` a world ends when its round does (every robot has
ended once, ``crowd_reset="round"``), or never (``crowd_reset="never"``: the pedestrians' task is
a continuing one).

``extras["log"]``: the outcomes of the robot episodes that ended (percent success, collision,
collision with a pedestrian), what the crowd does to the robots -- an adversarial crowd's score.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict
from torch import Tensor

from marl_crowd.config import WorldConfig, world_config
from marl_crowd.controllers import make_controller
from marl_crowd.evaluation import controller_world_options
from marl_crowd.policies.pedestrians import PedestrianObservationSpec
from marl_crowd.policies.robots import RobotController
from marl_crowd.policies.robots.base import bind_worlds
from marl_crowd.world import CrowdWorld, StepResult


class PedestrianVecEnv(VecEnv):
    """rsl-rl ``VecEnv`` over the external pedestrians of a :class:`CrowdWorld` batch,
    ``num_envs = B * P_ext``; the robots are driven by ``robot_controller`` (None: by whoever steps
    the world and calls :meth:`observe`)."""

    def __init__(self, world: CrowdWorld, robot_controller: RobotController | None = None) -> None:
        if not world.external_pedestrians:
            raise ValueError(
                "a PedestrianVecEnv needs external pedestrians: build its world with "
                "pedestrian_policy='external' (or a mixture or list naming 'external')"
            )
        cfg = world.config
        self.world = world
        self.num_pedestrians = world.external_index.numel()
        self.num_envs = world.num_worlds * self.num_pedestrians
        self.num_actions = 2
        self.max_episode_length = cfg.max_steps
        self.device = world.device
        self.cfg = dataclasses.asdict(cfg)
        #: How the world builds these pedestrians' observations: a trained policy's checkpoint keeps it.
        observation = cfg.observation
        self.observation_spec = PedestrianObservationSpec(
            observation.pedestrian_neighbors, observation.sensing_radius, cfg.pedestrians.react_to_robots
        )
        self.robot_controller = robot_controller
        self._robot_observations = world.observations()
        if robot_controller is not None:
            bind_worlds(robot_controller, [world])
            robot_controller.reset(
                torch.ones(world.num_worlds * world.num_robots, dtype=torch.bool, device=self.device)
            )
        self._observations = self._pedestrian_observations()

    @property
    def episode_length_buf(self) -> Tensor:
        """(num_envs,) steps of each pedestrian's current episode (its world's)."""
        return self.world.steps.repeat_interleave(self.num_pedestrians)

    @episode_length_buf.setter
    def episode_length_buf(self, value: Tensor) -> None:
        raise NotImplementedError(
            "PedestrianVecEnv episodes cannot start at random lengths; use init_at_random_ep_len=False"
        )

    def get_observations(self) -> TensorDict:
        return TensorDict({"policy": self._observations}, batch_size=[self.num_envs], device=self.device)

    def step(self, actions: Tensor) -> tuple[TensorDict, Tensor, Tensor, dict[str, Any]]:
        if self.robot_controller is None:
            raise RuntimeError(
                "this PedestrianVecEnv has no robot controller: its world is stepped by the robots' "
                "learner, which hands each step to observe()"
            )
        if actions.shape != (self.num_envs, self.num_actions):
            raise ValueError(
                f"actions must have shape (num_envs, 2) = {(self.num_envs, 2)}, got {tuple(actions.shape)}"
            )
        world, B, R = self.world, self.world.num_worlds, self.world.num_robots
        controls = self.robot_controller(self._robot_observations.reshape(B * R, -1)).reshape(B, R, 2)
        result = world.step(controls, actions.reshape(B, self.num_pedestrians, 2))
        self._robot_observations = result.observations
        if bool(result.world_done.any()):
            self._robot_observations = world.reset(result.world_done)
            self.robot_controller.reset(result.world_done.repeat_interleave(R))
        return self.observe(result)

    def observe(self, result: StepResult) -> tuple[TensorDict, Tensor, Tensor, dict[str, Any]]:
        """The pedestrians' (observations, rewards, dones, extras) of a world step ``result``,
        read after the worlds it ended (``result.world_done``) have been reset."""
        self._observations = self._pedestrian_observations()
        dones = result.world_done.repeat_interleave(self.num_pedestrians)
        log: dict[str, Tensor] = {}
        episodes = result.episodes
        if len(episodes):  # a key with nothing to average would log NaN
            log["/robots/success_rate"] = 100.0 * episodes.success.float()
            log["/robots/collision_rate"] = 100.0 * episodes.collision.float()
            log["/robots/collision_pedestrian_rate"] = 100.0 * episodes.collision_pedestrian.float()
        rewards = result.pedestrian_rewards
        assert rewards is not None  # a world with external pedestrians (checked in __init__) sets them
        return self.get_observations(), rewards.reshape(-1), dones, {"time_outs": dones, "log": log}

    def _pedestrian_observations(self) -> Tensor:
        return self.world.pedestrian_observations()[:, self.world.external_index].reshape(self.num_envs, -1)


def pedestrian_vec_env(
    num_worlds: int,
    robot_controller: str | None = "goal_seeking",
    device: str | torch.device = "cpu",
    seed: int = 0,
    config: WorldConfig | None = None,
    controller_options: dict[str, Any] | None = None,
    **world_kwargs: Any,
) -> PedestrianVecEnv:
    """A :class:`PedestrianVecEnv` of ``num_worlds`` worlds whose robots ``robot_controller`` drives
    (a controller name or policy file, whose own robot and observation settings the world then
    takes; None: another learner). Every pedestrian is external unless ``pedestrian_policy`` says
    which."""
    options = dict(world_kwargs)
    if config is None or "external" not in config.pedestrians.drivers:
        options.setdefault("pedestrian_policy", "external")
    if robot_controller is not None:
        options = controller_world_options(robot_controller, options)
    world = CrowdWorld(num_worlds, world_config(config, **options), device=device, seed=seed)
    controller = (
        None if robot_controller is None else make_controller(robot_controller, world, **(controller_options or {}))
    )
    return PedestrianVecEnv(world, controller)
