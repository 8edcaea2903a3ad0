"""rsl-rl ``VecEnv`` view of a world batch (``marl_crowd.vec_env``): one env per robot (B worlds x R robots).

Robots of all worlds share one policy (parameter sharing); env ``b * R + r`` is robot r of world
b. Finished worlds reset automatically inside ``step``; ``extras["time_outs"]`` flags the
timeouts so PPO bootstraps them. In a world with several robots, a robot that has ended waits,
reported ``done`` with reward 0, until the last robot of its world ends and the world resets.

Robot actions go through ``action_to_control`` when one is given (e.g. the CVaR-BF actor's
``controls``: the safety layer's projection) and are the robot controls otherwise.

``extras["log"]`` (averaged per episode by rsl-rl's logger): success / collision / timeout rates
(percent), discounted return, minimum clearance of the episodes that ended, and, with a safety
layer, the QP infeasibility rate (percent) and the mean beta and Delta R of the steps. A key is
left out of a step that has nothing for it, so an iteration without an ended episode logs no
``/episode/*`` value rather than NaN.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict
from torch import Tensor

from marl_crowd.config import WorldConfig, world_config
from marl_crowd.world import CrowdWorld

ActionToControl = Callable[[Tensor], tuple[Tensor, dict[str, Tensor]]]


class CrowdVecEnv(VecEnv):
    """rsl-rl ``VecEnv`` over a :class:`CrowdWorld` batch: one env per robot, ``num_envs = B * R``.

    Env ``b * R + r`` is robot r of world b. Observations are ``{"policy": (num_envs, D)}``;
    actions (num_envs, num_actions) are the robot controls, or become (num_envs, 2) controls
    through ``action_to_control`` when one is given; rewards and dones are (num_envs,).
    """

    def __init__(self, world: CrowdWorld, num_actions: int = 2,
                 action_to_control: ActionToControl | None = None) -> None:
        self.world = world
        self.num_robots = world.num_robots
        self.num_envs = world.num_worlds * world.num_robots
        self.num_actions = num_actions
        self.max_episode_length = world.config.max_steps
        self.device = world.device
        self.cfg = dataclasses.asdict(world.config)
        self.action_to_control = action_to_control
        self.layout = world.layout.to_dict()
        self._observations = world.reset()

    @property
    def episode_length_buf(self) -> Tensor:
        """(num_envs,) steps of each robot's world in its current episode."""
        return self.world.steps.repeat_interleave(self.num_robots)

    @episode_length_buf.setter
    def episode_length_buf(self, value: Tensor) -> None:
        # rsl-rl's init_at_random_ep_len would desynchronise robots of one world; refuse loudly
        raise NotImplementedError("CrowdVecEnv episodes cannot start at random lengths; "
                                  "use init_at_random_ep_len=False")

    def get_observations(self) -> TensorDict:
        flat = self._observations.reshape(self.num_envs, -1)
        return TensorDict({"policy": flat}, batch_size=[self.num_envs], device=self.device)

    def step(self, actions: Tensor) -> tuple[TensorDict, Tensor, Tensor, dict[str, Any]]:
        if actions.shape != (self.num_envs, self.num_actions):
            raise ValueError(f"actions must have shape (num_envs, num_actions) = {(self.num_envs, self.num_actions)}, "
                             f"got {tuple(actions.shape)}")
        log: dict[str, Tensor] = {}
        if self.action_to_control is None:
            controls = actions
        else:
            controls, stats = self.action_to_control(actions)
            log["/safety/infeasible_rate"] = 100.0 * stats["infeasible"].float().mean()
            observing = stats["observed"] > 0  # beta and delta_r only matter with an obstacle in view
            _log_values(log, "/safety/beta", stats["beta"][observing].float())
            _log_values(log, "/safety/delta_r", stats["delta_r"][observing].float())
        waiting = ~self.world.present[:, : self.num_robots].reshape(-1)
        result = self.world.step(controls.reshape(self.world.num_worlds, self.num_robots, 2))
        dones = (result.terminated | result.truncated).reshape(-1) | waiting
        episodes = result.episodes
        _log_values(log, "/episode/success_rate", 100.0 * episodes.success.float())
        _log_values(log, "/episode/collision_rate", 100.0 * episodes.collision.float())
        _log_values(log, "/episode/timeout_rate", 100.0 * episodes.timeout.float())
        _log_values(log, "/episode/discounted_return", episodes.discounted_return)
        _log_values(log, "/episode/min_clearance", episodes.min_clearance[torch.isfinite(episodes.min_clearance)])
        extras = {"time_outs": result.truncated.reshape(-1), "log": log, "episodes": episodes}
        self._observations = (self.world.reset(result.world_done) if bool(result.world_done.any())
                              else result.observations)
        return self.get_observations(), result.rewards.reshape(-1), dones, extras


def _log_values(log: dict[str, Tensor], key: str, values: Tensor) -> None:
    # rsl-rl's logger averages each key over the iteration's steps; a key given only empty tensors
    # would average to NaN, so a step with nothing to report leaves the key out.
    if values.numel():
        log[key] = values


def vec_env(num_envs: int, device: str | torch.device = "cpu", seed: int = 0, config: WorldConfig | None = None,
            num_actions: int = 2, action_to_control: ActionToControl | None = None, **world_kwargs: Any) -> CrowdVecEnv:
    """An rsl-rl VecEnv of ``num_envs`` robots: ``num_envs / num_robots`` worlds of ``num_robots``."""
    cfg = world_config(config, **world_kwargs)
    if num_envs % cfg.num_robots:
        raise ValueError(f"num_envs ({num_envs}) must be a multiple of num_robots ({cfg.num_robots})")
    world = CrowdWorld(num_envs // cfg.num_robots, cfg, device=device, seed=seed)
    return CrowdVecEnv(world, num_actions=num_actions, action_to_control=action_to_control)
