"""Training methods by name (``scripts/train.py --method``): how each builds its rsl-rl actor.

A method is a :class:`Method`: the actor's config entries (rsl-rl's ``class_name`` import path
and its keyword arguments, on top of the shared MLP settings), the number of actions the VecEnv
takes, and whether those actions go through the actor's ``controls`` (a safety layer that maps a
sampled action to the executed control). A new method is an actor module plus one entry here
(:func:`register_method`), as rsl-rl resolves its models by ``class_name``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from marl_crowd.config import WorldConfig

if TYPE_CHECKING:
    from marl_crowd.training import TrainConfig

ActorEntries = Callable[["TrainConfig", WorldConfig], dict[str, Any]]


@dataclass(frozen=True)
class Method:
    """``actor(cfg, world)`` -> actor config entries (``class_name`` included);
    ``num_actions(cfg, world)`` -> the env's action size; ``layer_controls``: the env executes
    ``actor.controls(actions)`` rather than the actions themselves."""

    description: str
    actor: ActorEntries
    num_actions: Callable[["TrainConfig", WorldConfig], int] = lambda cfg, world: 2
    layer_controls: bool = False


def safety_layer_entries(cfg: "TrainConfig", world: WorldConfig) -> dict[str, Any]:
    """The CVaR-BF-QP settings an actor with the safety layer inside takes: the filter's
    config and the world's GMM."""
    return {
        "filter_cfg": {"robot_radius": world.robot.radius, "alpha": cfg.alpha, "v_max": world.robot.v_max,
                       "omega_max": world.robot.omega_max, "lookahead": world.robot.lookahead,
                       "beta_max": cfg.beta_max, "solver": cfg.solver, "input_set": cfg.input_set},
        "gmm_weights": list(world.motion_noise.weights),
        "gmm_stds": list(world.motion_noise.stds),
        "gmm_lateral_ratio": world.motion_noise.lateral_ratio,
    }


def _cvar_bf(mode: str) -> ActorEntries:
    def entries(cfg: "TrainConfig", world: WorldConfig) -> dict[str, Any]:
        return {"class_name": "policies.actors.cvar_barrier:CVaRBarrierActor", "mode": mode,
                **safety_layer_entries(cfg, world), "delta_r_scale": cfg.delta_r_scale}
    return entries


METHODS: dict[str, Method] = {
    "cvar_bf": Method("the proposed actor, PPO's loss through the CVaR-BF-QP", _cvar_bf("through_layer"),
                      layer_controls=True),
    "cvar_bf_latent": Method("the proposed actor, Gaussian over the layer's inputs (the paper's code)",
                             _cvar_bf("latent"),
                             num_actions=lambda cfg, world: 2 + 2 * world.observation.num_obstacles,
                             layer_controls=True),
    "ppo": Method("vanilla PPO: an MLP whose actions are the controls",
                  lambda cfg, world: {"class_name": "policies.actors.features:PolicyMLP"}),
}


def register_method(name: str, method: Method, overwrite: bool = False) -> None:
    """Make ``scripts/train.py --method name`` train ``method``."""
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"a method name must be an identifier, got {name!r}")
    if name in METHODS and not overwrite:
        raise ValueError(f"method {name!r} is already registered; pass overwrite=True to replace it")
    if not isinstance(method, Method):
        raise TypeError(f"method {name!r} must be a marl_crowd.methods.Method, got {type(method).__name__}")
    METHODS[name] = method
