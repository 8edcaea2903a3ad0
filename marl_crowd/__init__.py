"""marl_crowd: a batched crowd simulator in which robots and pedestrians are agents.

Entry points:

* :func:`make_world` -- the batched world (torch), ``reset()`` / ``step(robot_actions)`` on
  tensors of B worlds;
* :func:`parallel_env` -- a PettingZoo ``ParallelEnv`` over one world;
* :func:`vec_env` -- an rsl-rl ``VecEnv`` over many worlds (needs the ``rl`` extra);
* :func:`make_controller` -- a robot controller for a world, by name (:data:`CONTROLLERS`), policy
  file or import path.

All take the same flat keyword arguments (see :data:`marl_crowd.config.FLAT_FIELDS`), or a
:class:`WorldConfig` as ``config=``.
"""

from __future__ import annotations

from typing import Any

import torch

from marl_crowd import threads  # noqa: F401  (marl_crowd.threads.set_thread_budget; importing it applies nothing)
from marl_crowd.config import FLAT_FIELDS, WorldConfig, world_config
from marl_crowd.controllers import CONTROLLERS, controller_context, make_controller
from marl_crowd.metrics import EpisodeLog, EpisodeRecords, summarize
from marl_crowd.pettingzoo_env import CrowdParallelEnv, parallel_env
from marl_crowd.presets import PRESETS
from marl_crowd.world import CrowdWorld, StepResult


def make_world(
    num_worlds: int,
    device: str | torch.device = "cpu",
    seed: int = 0,
    config: WorldConfig | None = None,
    preset: str | None = None,
    **kwargs: Any,
) -> CrowdWorld:
    """B = ``num_worlds`` independent crowd worlds on ``device``, seeded with ``seed``; ``preset``
    is one of :data:`marl_crowd.presets.PRESETS`."""
    return CrowdWorld(num_worlds, world_config(config, preset=preset, **kwargs), device=device, seed=seed)


def vec_env(
    num_envs: int, device: str | torch.device = "cpu", seed: int = 0, config: WorldConfig | None = None, **kwargs: Any
) -> Any:
    """An rsl-rl ``VecEnv`` of ``num_envs`` robots (:func:`marl_crowd.rl_env.vec_env`); rsl-rl is
    imported only here, so the rest of the package works without the ``rl`` extra."""
    from marl_crowd.rl_env import vec_env as build

    return build(num_envs, device=device, seed=seed, config=config, **kwargs)


__all__ = [
    "CONTROLLERS",
    "FLAT_FIELDS",
    "PRESETS",
    "CrowdParallelEnv",
    "CrowdWorld",
    "EpisodeLog",
    "EpisodeRecords",
    "StepResult",
    "WorldConfig",
    "controller_context",
    "make_controller",
    "make_world",
    "parallel_env",
    "summarize",
    "vec_env",
    "world_config",
]
