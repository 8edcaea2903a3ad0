"""PPO for a parameter-shared pedestrian policy (rsl-rl), saved as a learned-pedestrian checkpoint.

The pedestrians of a world batch are the agents of a :class:`~marl_crowd.pedestrian_env.PedestrianVecEnv`
(the robots driven by a fixed controller); :func:`make_pedestrian_runner` puts rsl-rl's PPO over it
(:class:`~marl_crowd.training.CrowdRunner`: atomic checkpoints, TensorBoard logs). The actor is an
MLP of the shape of :class:`~marl_crowd.policies.pedestrians.PedestrianNet` -- the net of the learned-pedestrian
checkpoint -- so :func:`save_pedestrian_policy` writes a file that ``pedestrian_policy="x.pt"``
loads anywhere; the actor's observation normaliser is folded into the first layer, and the
Gaussian's mean is the velocity the checkpoint commands.

The objective (``PedestrianTrainConfig.objective``) is the world's ``reward.pedestrian_objective``:
``"social"`` (reach goals without contact or personal-space intrusion) or ``"adversarial"`` (force
robot collisions; :func:`marl_crowd.rewards.pedestrian_reward`). Learned pedestrians see the robots
by default (``pedestrians_react_to_robots``): both objectives are about them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch
from rsl_rl.models import MLPModel
from torch import nn

from marl_crowd.config import PEDESTRIAN_OBJECTIVES, WorldConfig, world_config
from marl_crowd.pedestrian_env import PedestrianVecEnv, pedestrian_vec_env
from marl_crowd.policies.pedestrians import PedestrianNet
from marl_crowd.policies.pedestrians.learned import ACTIVATIONS
from marl_crowd.training import CrowdRunner, ppo_algorithm_config, ppo_checks, raise_failed_checks


@dataclass
class PedestrianTrainConfig:
    """PPO for pedestrians against robots driven by ``robot_controller`` (a controller name or a
    policy file). ``world`` holds flat world options (``marl_crowd.FLAT_FIELDS``) over
    :attr:`world_options`'s defaults; ``hidden_sizes`` and ``activation`` (one of tanh, relu, elu)
    shape the actor, a :class:`~marl_crowd.policies.pedestrians.PedestrianNet`. The rewards of both objectives
    are dense (progress, closing on a robot), so a short horizon (gamma 0.9, about 1 s) learns
    fastest (measured: 20 iterations of an adversary against ``goal_seeking`` raised the robot's
    collision rate with gamma 0.9, not with 0.99)."""

    objective: str = "social"
    robot_controller: str = "goal_seeking"
    num_worlds: int = 64
    iterations: int = 100
    steps_per_env: int = 32
    seed: int = 0
    device: str = "cpu"
    save_interval: int = 50
    hidden_sizes: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    init_std: float = 0.5
    learning_rate: float = 3e-3
    entropy_coef: float = 0.0
    num_learning_epochs: int = 5
    num_mini_batches: int = 4
    gamma: float = 0.9
    lam: float = 0.95
    clip_param: float = 0.2
    desired_kl: float = 0.01
    world: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        checks = [
            (self.objective in PEDESTRIAN_OBJECTIVES, "objective", f"one of {PEDESTRIAN_OBJECTIVES}"),
            (self.num_worlds >= 1, "num_worlds", ">= 1"),
            *ppo_checks(self),
            (
                len(self.hidden_sizes) >= 1 and all(size >= 1 for size in self.hidden_sizes),
                "hidden_sizes",
                "one or more layer widths >= 1",
            ),
            (self.activation in ACTIVATIONS, "activation", f"one of {sorted(ACTIVATIONS)}"),
            (self.num_mini_batches >= 1, "num_mini_batches", ">= 1"),
            ("pedestrian_objective" not in self.world, "world", "free of 'pedestrian_objective' (set objective)"),
        ]
        raise_failed_checks(self, checks)
        self.hidden_sizes = tuple(self.hidden_sizes)
        self.world_config  # noqa: B018  (validate the world options now, with their own messages)

    @property
    def world_options(self) -> dict[str, Any]:
        """The flat world options of the training world: every pedestrian external and seeing the
        robots, the objective's reward, the discount of PPO, then ``world``."""
        return {
            "pedestrian_policy": "external",
            "pedestrians_react_to_robots": True,
            "discount": self.gamma,
            **self.world,
            "pedestrian_objective": self.objective,
        }

    @property
    def world_config(self) -> WorldConfig:
        return world_config(**self.world_options)


def pedestrian_rsl_rl_config(cfg: PedestrianTrainConfig) -> dict:
    """The train_cfg dict rsl-rl's OnPolicyRunner takes: MLP actor and critic over the
    pedestrian observation, the actor's Gaussian over the commanded velocity."""
    mlp = {
        "class_name": "rsl_rl.models:MLPModel",
        "hidden_dims": list(cfg.hidden_sizes),
        "activation": cfg.activation,
        "obs_normalization": True,
    }
    return {
        "num_steps_per_env": cfg.steps_per_env,
        "save_interval": cfg.save_interval,
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "algorithm": ppo_algorithm_config(cfg),
        "actor": {**mlp, "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": cfg.init_std}},
        "critic": mlp,
        "logger": "tensorboard",
    }


def make_pedestrian_runner(
    cfg: PedestrianTrainConfig, log_dir: str | None = None, env: PedestrianVecEnv | None = None
) -> tuple[CrowdRunner, PedestrianVecEnv]:
    """(CrowdRunner, PedestrianVecEnv) for ``cfg``; torch's global RNG and the worlds seeded
    ``cfg.seed``. ``env``: an existing view to learn over (joint training passes its own)."""
    torch.manual_seed(cfg.seed)
    if env is None:
        env = pedestrian_vec_env(
            cfg.num_worlds, cfg.robot_controller, device=cfg.device, seed=cfg.seed, **cfg.world_options
        )
    if env.num_envs * cfg.steps_per_env < cfg.num_mini_batches:
        raise ValueError(
            f"num_mini_batches ({cfg.num_mini_batches}) must be at most num_envs x steps_per_env = "
            f"{env.num_envs} x {cfg.steps_per_env}"
        )
    return CrowdRunner(env, pedestrian_rsl_rl_config(cfg), log_dir=log_dir, device=cfg.device), env


def pedestrian_net(actor: MLPModel, env: PedestrianVecEnv, cfg: PedestrianTrainConfig) -> PedestrianNet:
    """The deterministic part of ``actor`` (normaliser and MLP; the Gaussian's mean) as a
    :class:`PedestrianNet`: the normaliser ``(x - mean) / (std + eps)`` folded into the first layer."""
    net = PedestrianNet(env.observation_spec, cfg.hidden_sizes, cfg.activation)
    ours = [m for m in net.mlp if isinstance(m, nn.Linear)]
    theirs = [m for m in actor.mlp if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for mine, trained in zip(ours, theirs, strict=True):
            mine.weight.copy_(trained.weight)
            mine.bias.copy_(trained.bias)
        normalizer = actor.obs_normalizer
        scale = 1.0 / (normalizer.std + normalizer.eps)  # (D,)
        first = ours[0]
        first.bias.sub_(first.weight @ (normalizer.mean * scale))
        first.weight.mul_(scale)
    return net.eval()


def save_pedestrian_policy(
    runner: CrowdRunner,
    env: PedestrianVecEnv,
    cfg: PedestrianTrainConfig,
    path: str,
    overwrite: bool = False,
    metadata: dict[str, Any] | None = None,
) -> PedestrianNet:
    """Write the runner's actor as a learned-pedestrian checkpoint (``pedestrian_policy=path``)."""
    net = pedestrian_net(runner.alg.get_policy(), env, cfg)
    net.save(
        path,
        metadata={
            "trained": "ppo",
            "train_config": dataclasses.asdict(cfg),
            "iteration": runner.current_learning_iteration,
            **(metadata or {}),
        },
        overwrite=overwrite,
    )
    return net
