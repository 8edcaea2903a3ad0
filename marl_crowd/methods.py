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
    ``actor.controls(actions)`` rather than the actions themselves; ``critic(cfg, world)`` ->
    entries over the default critic's (an MLP, ``PolicyMLP``); ``learns_risk``: the actor has
    the CVaR layer's beta and Delta R heads (``TrainConfig.learned_parameters`` applies)."""

    description: str
    actor: ActorEntries
    num_actions: Callable[[TrainConfig, WorldConfig], int] = lambda cfg, world: 2
    layer_controls: bool = False
    critic: ActorEntries = lambda cfg, world: {}
    learns_risk: bool = False


def safety_layer_entries(cfg: TrainConfig, world: WorldConfig) -> dict[str, Any]:
    """The CVaR-BF-QP settings an actor with the safety layer inside takes: the filter's
    config, the world's GMM and the GMM of the other robots (for the robot slots)."""
    return {
        "filter_cfg": {
            "robot_radius": world.robot.radius,
            "alpha": cfg.alpha,
            "v_max": world.robot.v_max,
            "omega_max": world.robot.omega_max,
            "lookahead": world.robot.lookahead,
            "beta_max": cfg.beta_max,
            "solver": cfg.solver,
            "input_set": cfg.input_set,
            "mode_rows": cfg.mode_rows,
        },
        "gmm_weights": list(world.motion_noise.weights),
        "gmm_stds": list(world.motion_noise.stds),
        "gmm_lateral_ratio": world.motion_noise.lateral_ratio,
        "robot_gmm": [list(world.robot_gmm.weights), list(world.robot_gmm.stds), world.robot_gmm.lateral_ratio],
    }


def _cvar_bf(mode: str, actor: str = "cvar_barrier:CVaRBarrierActor") -> ActorEntries:
    def entries(cfg: TrainConfig, world: WorldConfig) -> dict[str, Any]:
        return {
            "class_name": f"marl_crowd.policies.actors.{actor}",
            "mode": mode,
            **safety_layer_entries(cfg, world),
            "delta_r_scale": cfg.delta_r_scale,
            "learned_parameters": cfg.learned_parameters,
        }

    return entries


def _barriernet(cfg: TrainConfig, world: WorldConfig) -> dict[str, Any]:
    # the filter's fixed alpha is replaced by the learned gains, its beta_max unused (no CVaR)
    return {"class_name": "marl_crowd.policies.actors.barriernet:BarrierNetActor", **safety_layer_entries(cfg, world)}


def _crowdnav(predictor: ActorEntries) -> ActorEntries:
    """Entries of the CrowdNav++-style attention model (actor and critic alike), whose
    ``predictor(cfg, world)`` is a :func:`marl_crowd.policies.prediction.build_predictor` config."""

    def entries(cfg: TrainConfig, world: WorldConfig) -> dict[str, Any]:
        return {
            "class_name": "marl_crowd.policies.actors.crowdnav:CrowdNavModel",
            "predictor": predictor(cfg, world),
            "embed_dim": cfg.attention_dim,
            "num_heads": cfg.attention_heads,
        }

    return entries


def _constant_velocity(cfg: TrainConfig, world: WorldConfig) -> dict[str, Any]:
    return {"kind": "constant_velocity", "horizon": cfg.prediction_horizon, "dt": world.dt}


def _learned_predictor(cfg: TrainConfig, world: WorldConfig) -> dict[str, Any]:
    # the checkpoint's content, weights included, so that a policy file needs no other file
    from marl_crowd.policies.prediction import read_predictor_file

    checkpoint = read_predictor_file(cfg.predictor)
    spec = checkpoint["spec"]
    if (spec["horizon"], spec["dt"]) != (cfg.prediction_horizon, world.dt):
        raise ValueError(
            f"TrainConfig.predictor {cfg.predictor} predicts {spec['horizon']} steps of {spec['dt']} s; "
            f"the run needs prediction_horizon={cfg.prediction_horizon} steps of the world's dt "
            f"{world.dt} s (train one with scripts/train_predictor.py --horizon "
            f"{cfg.prediction_horizon} --dt {world.dt})"
        )
    return {"kind": "learned", "checkpoint": checkpoint}


METHODS: dict[str, Method] = {
    "cvar_bf": Method(
        "the proposed actor, PPO's loss through the CVaR-BF-QP",
        _cvar_bf("through_layer"),
        layer_controls=True,
        learns_risk=True,
    ),
    "cvar_bf_latent": Method(
        "the proposed actor, Gaussian over the layer's inputs (the paper's code)",
        _cvar_bf("latent"),
        num_actions=lambda cfg, world: 2 + 2 * world.observation.num_obstacles,
        layer_controls=True,
        learns_risk=True,
    ),
    "cvar_bf_attn": Method(
        "the proposed actor with an attention encoder over the K obstacle slots, PPO's loss through the CVaR-BF-QP",
        _cvar_bf("through_layer", "attention:CVaRAttentionActor"),
        layer_controls=True,
        learns_risk=True,
    ),
    "cvar_bf_attn_latent": Method(
        "the proposed actor with the attention encoder, Gaussian over the layer's inputs",
        _cvar_bf("latent", "attention:CVaRAttentionActor"),
        num_actions=lambda cfg, world: 2 + 2 * world.observation.num_obstacles,
        layer_controls=True,
        learns_risk=True,
    ),
    "barriernet": Method(
        "BarrierNet: heads u_nom and a class-K gain per obstacle, PPO's loss through the CBF-QP",
        _barriernet,
        layer_controls=True,
    ),
    "crowdnav_cv": Method(
        "CrowdNav++-style attention actor-critic over the K observed agents and their constant-velocity predictions",
        _crowdnav(_constant_velocity),
        critic=_crowdnav(_constant_velocity),
    ),
    "crowdnav_inferred": Method(
        "CrowdNav++-style attention actor-critic with the learned predictor "
        "(TrainConfig.predictor, scripts/train_predictor.py)",
        _crowdnav(_learned_predictor),
        critic=_crowdnav(_learned_predictor),
    ),
    "ppo": Method(
        "vanilla PPO: an MLP whose actions are the controls",
        lambda cfg, world: {"class_name": "marl_crowd.policies.actors.features:PolicyMLP"},
    ),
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
