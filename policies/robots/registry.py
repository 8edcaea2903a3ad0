"""Robot controllers by name: the registry, and how a name becomes a controller.

A name is one of

* a registered name (:data:`CONTROLLERS`; add one with :func:`register_controller`, or install a
  plug-in with an entry point in the group ``marl_crowd.controllers``);
* an exported policy file (``*.pt``, written by ``scripts/train.py``; its one option
  ``hold_unseen_inputs``: :func:`marl_crowd.policies.actors.export.hold_unseen_inputs`);
* an import path ``"my_pkg.my_module:MyController"`` (the way rsl-rl resolves ``class_name``) of a
  class or function called as ``factory(context, **options)``;
* any of these followed by ``+sf`` (:data:`SAFETY_FILTER_SUFFIX`): that controller with a post-hoc
  safety filter (:class:`~marl_crowd.policies.robots.filtered.SafetyFiltered`; the options go to the filter,
  e.g. ``risk="deterministic"`` for a CBF-QP instead of the CVaR-BF-QP);
* any of these with options in brackets, ``"cvar_bf_qp[beta=0.2,alpha=1]"`` (:func:`split_spec`),
  so that a command line, a result table or the viewer can name a configured controller. The
  option ``obstacles`` (an integer K >= 1 or ``"all"``) belongs to every controller: how many
  observed agents its observation must hold -- the world supplies them (``num_obstacles``), the
  controller does not see it.

Every factory takes a :class:`~marl_crowd.policies.robots.base.ControllerContext` and keyword options and
returns a :class:`~marl_crowd.policies.robots.base.RobotController`.

A registered controller computes a velocity-level control (``[v_x, v_y]`` or ``[v, omega]``). For a
robot model with another control (``unicycle_dynamic``) it is built for the model's velocity-level
twin and tracked (:mod:`marl_crowd.policies.robots.tracking`), unless its factory says
``velocity_level = False`` (the oracle, which plans in the world's own model); policy files and
import paths get the robot's own context.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
from collections.abc import Callable
from typing import Any, Literal

from marl_crowd.policies.registry import Registry, split_options
from marl_crowd.policies.robot_models import robot_model
from marl_crowd.policies.robots.adaptive_cvar import adaptive_cvar_bf
from marl_crowd.policies.robots.base import ControllerContext, RobotController
from marl_crowd.policies.robots.filtered import SafetyFiltered, cbf_qp, cvar_bf_qp
from marl_crowd.policies.robots.goal_seeking import GoalSeeking
from marl_crowd.policies.robots.oracle import Oracle
from marl_crowd.policies.robots.orca_robot import ORCARobot
from marl_crowd.policies.robots.p_control import PControl
from marl_crowd.policies.robots.tracking import VelocityTracking, velocity_level_context

ControllerFactory = Callable[..., RobotController]

#: A controller name ending in this gets a post-hoc safety filter ("+ SF" in the paper's Table I).
SAFETY_FILTER_SUFFIX = "+sf"


def _check_factory(name: str, factory: Any) -> None:
    if not callable(factory):
        raise TypeError(f"the factory of controller {name!r} must be callable, got {factory!r}")


#: Registered controllers, name -> factory(context, **options); installed plug-ins add theirs
#: through the entry-point group ``marl_crowd.controllers`` (:mod:`marl_crowd.policies.registry`).
CONTROLLERS: Registry[ControllerFactory] = Registry(
    "controller",
    _check_factory,
    name_rule=(
        lambda name: not name.endswith((".pt", SAFETY_FILTER_SUFFIX)),
        f"a non-empty string without ':' and not ending in .pt or {SAFETY_FILTER_SUFFIX}",
    ),
    imports=True,
    entries={
        "goal_seeking": GoalSeeking,
        "p_control": PControl,
        "cbf_qp": cbf_qp,
        "cvar_bf_qp": cvar_bf_qp,
        "orca": ORCARobot,
        "adaptive_cvar_bf": adaptive_cvar_bf,
        "oracle": Oracle,  # privileged: needs bind_worlds (marl_crowd.policies.robots.base)
    },
)


def register_controller(name: str, factory: ControllerFactory, overwrite: bool = False) -> None:
    """Make ``name`` build controllers with ``factory(context, **options)``."""
    CONTROLLERS.register(name, factory, overwrite)


def split_spec(name: str) -> tuple[str, dict[str, Any]]:
    """``"cvar_bf_qp[beta=0.2,obstacles=all]"`` -> ``("cvar_bf_qp", {"beta": 0.2, "obstacles": "all"})``
    (:func:`marl_crowd.policies.registry.split_options`)."""
    return split_options(name, "controller")


def required_obstacles(name: str) -> int | Literal["all"] | None:
    """The ``obstacles`` option of ``name`` or of the controller a ``+sf`` filter wraps (the outer
    one wins): an integer >= 1, ``"all"``, or None when the name sets none."""
    while True:
        base, options = split_spec(name)
        if "obstacles" in options:
            value = options["obstacles"]
            if value != "all" and not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"controller {name!r}: obstacles must be an integer >= 1 or 'all', got {value!r}")
            return value
        if not base.endswith(SAFETY_FILTER_SUFFIX):
            return None
        name = unfiltered_name(base)


def unfiltered_name(name: str) -> str:
    """``name`` without its bracketed options and the safety-filter suffix (the controller the
    filter wraps, with its own options)."""
    name = split_spec(name)[0]
    return name[: -len(SAFETY_FILTER_SUFFIX)] if name.endswith(SAFETY_FILTER_SUFFIX) else name


def is_policy_file(name: str) -> bool:
    """True when ``name`` names an exported policy file rather than a registered controller."""
    return name.endswith(".pt") or (os.path.isfile(name) and ":" not in name)


def describe_controllers() -> str:
    """One line naming the forms a controller name may take (for help texts and errors)."""
    return (
        f"one of {', '.join(CONTROLLERS.names())}, an exported policy file (*.pt) or an import path "
        f"'package.module:Class', each optionally with a safety filter ('{SAFETY_FILTER_SUFFIX}' appended) and "
        "options in brackets ('cvar_bf_qp[beta=0.2,obstacles=all]')"
    )


def build_controller(name: str, context: ControllerContext, **options: Any) -> RobotController:
    """The controller ``name`` (see the module docstring) for a world described by ``context``."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"controller must be {describe_controllers()}, got {name!r}")
    required_obstacles(name)  # validated here; the world supplies them (marl_crowd.make_controller checks)
    if _tracked(name, context):
        return VelocityTracking(build_controller(name, velocity_level_context(context), **options), context)
    name, spec_options = split_spec(name)
    options = {key: value for key, value in {**spec_options, **options}.items() if key != "obstacles"}
    if name.endswith(SAFETY_FILTER_SUFFIX) and len(name) > len(SAFETY_FILTER_SUFFIX):
        inner = build_controller(unfiltered_name(name), context)
        return _built(name, lambda **given: SafetyFiltered(inner, context, **given), options)
    if name in CONTROLLERS:
        factory = CONTROLLERS.resolve(name)
    elif is_policy_file(name):
        from marl_crowd.policies.actors.export import load_policy  # needs rsl-rl: only for learned policies

        unknown = sorted(set(options) - set(POLICY_FILE_OPTIONS))
        if unknown:
            raise ValueError(
                f"policy file {name}: the options are "
                + "; ".join(f"{key} ({allowed})" for key, allowed in POLICY_FILE_OPTIONS.items())
                + f"; got {unknown}"
            )
        hold, gmm = options.get("hold_unseen_inputs", False), options.get("gmm", "policy")
        if not isinstance(hold, bool):
            raise ValueError(f"policy file {name}: hold_unseen_inputs must be True or False, got {hold!r}")
        if gmm not in ("policy", "world"):
            raise ValueError(f"policy file {name}: gmm must be 'policy' or 'world', got {gmm!r}")
        policy = load_policy(name, hold_unseen=hold)
        if policy.layout != context.layout.to_dict():
            raise ValueError(
                f"policy {name} was trained on observations {policy.layout}, this world gives "
                f"{context.layout.to_dict()}"
            )
        if gmm == "world":
            _use_world_gmm(name, policy, context)
        if "deadlock_turn" in options:
            _set_deadlock_turn(name, policy, options["deadlock_turn"])
        noise_seed = options.get("noise_seed")
        if noise_seed is not None:
            if isinstance(noise_seed, bool) or not (isinstance(noise_seed, int) and noise_seed >= 0):
                raise ValueError(f"policy file {name}: noise_seed must be an integer >= 0, got {noise_seed!r}")
            policy.sample_with(noise_seed)
        return policy
    elif ":" in name:
        try:
            factory = CONTROLLERS.resolve(name)
        except TypeError:
            raise ValueError(f"controller {name!r} is not a class or function") from None
    else:
        raise ValueError(f"controller must be {describe_controllers()}, got {name!r}")
    _check_options(name, factory, options)
    controller = _built(name, lambda **given: factory(context, **given), options)
    missing = [member for member in ("__call__", "reset", "safety_pass") if not hasattr(controller, member)]
    if missing:
        raise TypeError(
            f"controller {name!r} built a {type(controller).__name__} without {', '.join(missing)}; a "
            "controller is callable and has reset(mask) and safety_pass (subclass "
            "marl_crowd.policies.robots.Controller for the defaults)"
        )
    return controller


#: A policy file's options (``"policy.pt[gmm=world,noise_seed=3]"``) and what each takes.
POLICY_FILE_OPTIONS = {
    "hold_unseen_inputs": "True or False",
    "gmm": "'policy' or 'world' (the world's gmm_* in the actor's layer)",
    "deadlock_turn": "rad in [0, pi/2), the layer's deadlock turn",
    "noise_seed": "an integer >= 0: act with the policy's exploration noise, from this seed",
}


def _use_world_gmm(name: str, policy: Any, context: ControllerContext) -> None:
    """``policy``'s safety layer predicts the pedestrians with the world's GMM (``gmm_*``, e.g. one
    fitted to real people) instead of the one it was trained with; the network is unchanged."""
    if not hasattr(policy.actor, "gmm_params"):
        raise ValueError(
            f"policy file {name}: gmm='world' needs an actor with a CVaR safety layer ({policy.method} has none)"
        )
    gmm = context.gmm
    policy.actor.gmm_params = (tuple(gmm.weights), tuple(gmm.stds), float(gmm.lateral_ratio))


def _set_deadlock_turn(name: str, policy: Any, turn: Any) -> None:
    """``policy``'s safety layer turns a robot it holds still (``FilterConfig.deadlock_turn``, which
    checks the angle); the network is unchanged."""
    layer = getattr(policy.actor, "filter", None)
    if layer is None:
        raise ValueError(
            f"policy file {name}: deadlock_turn needs an actor with a safety layer ({policy.method} has none)"
        )
    if isinstance(turn, bool) or not isinstance(turn, (int, float)):
        raise ValueError(f"policy file {name}: deadlock_turn must be a number of radians in [0, pi/2), got {turn!r}")
    policy.actor.filter = type(layer)(dataclasses.replace(layer.config, deadlock_turn=float(turn)))


def _tracked(name: str, context: ControllerContext) -> bool:
    """Whether ``name`` drives ``context``'s robot through its velocity-level twin: the robot's
    model has another control, and every controller of the ``+sf`` chain is a registered one
    that computes a velocity-level control."""
    if robot_model(context.robot).velocity_model == context.robot.model:
        return False
    while True:
        base = split_spec(name)[0]
        if not base.endswith(SAFETY_FILTER_SUFFIX) or len(base) == len(SAFETY_FILTER_SUFFIX):
            factory = CONTROLLERS.get(base)
            return factory is not None and getattr(factory, "velocity_level", True)
        name = unfiltered_name(base)


def _built(name: str, make: Callable[..., Any], options: dict[str, Any]) -> Any:
    """``make(**options)``, a TypeError of its options (text where a number is compared) named: the
    option is found by building with it alone."""
    try:
        return make(**options)
    except TypeError as error:
        for key, value in options.items():
            try:
                make(**{key: value})
            except TypeError as alone:
                if not _is_number(value) and "not supported between instances" in str(alone):
                    raise ValueError(f"controller {name!r}: option {key} must be a number, got {value!r}") from error
                raise ValueError(f"controller {name!r}: option {key}={value!r} was refused: {alone}") from error
            except ValueError:
                continue  # a bad value of its own, reported once the TypeError's option is found
        raise


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_options(name: str, factory: ControllerFactory, options: dict[str, Any]) -> None:
    # A factory that forwards **options checks them itself; otherwise name the allowed ones here.
    try:
        parameters = list(inspect.signature(factory).parameters.values())[1:]  # after the context
    except (TypeError, ValueError):
        return
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        return
    allowed = [p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(f"controller {name!r} has no option(s) {unknown}; its options: {allowed or 'none'}")
