"""Robot controllers for a world: :func:`make_controller` and what a policy file says of its world.

The controllers themselves, their protocol and their registry live in :mod:`marl_crowd.policies.robots`;
this module supplies what they are built from -- a world's observation layout, robot limits and
GMM (:func:`controller_context`) -- and reads back the world options a trained policy needs
(:func:`policy_world_options`), so scripts can set them for the user.
"""

from __future__ import annotations

from typing import Any

from marl_crowd.config import WorldConfig
from marl_crowd.policies.robots import (
    CONTROLLERS,
    ControllerContext,
    MotionGMM,
    RobotController,
    build_controller,
)
from marl_crowd.policies.robots.registry import is_policy_file, required_obstacles, unfiltered_name

#: World options a trained policy depends on: its observation layout and its robot.
POLICY_WORLD_OPTIONS = (
    "robot_model",
    "robot_radius",
    "v_max",
    "omega_max",
    "lookahead",
    "robot_heading",
    "num_obstacles",
    "sensing_radius",
    "observation_frame",
    "num_robot_obstacles",
)
#: The options a policy file made before they existed was trained with (what the world did then),
#: whatever the default has become since: ``robot_heading`` (issue 25) was the velocity's.
LEGACY_POLICY_OPTIONS = {"robot_heading": "velocity"}
#: Flat option of each observation-layout field.
LAYOUT_OPTIONS = {
    "robot_model": "robot_model",
    "num_obstacles": "num_obstacles",
    "frame": "observation_frame",
    "num_robot_obstacles": "num_robot_obstacles",
}


def controller_context(world: Any) -> ControllerContext:
    """What a controller reads about ``world``: a ``CrowdWorld``, or a view of one (the PettingZoo
    env, the VecEnv), which has it as ``.world``."""
    world = getattr(world, "world", world)
    cfg: WorldConfig = world.config
    robot, noise, robot_gmm = cfg.robot, cfg.motion_noise, cfg.robot_gmm
    return ControllerContext(
        layout=world.layout,
        robot=robot.limits,
        gmm=MotionGMM(tuple(noise.weights), tuple(noise.stds), noise.lateral_ratio),
        dt=cfg.dt,
        robot_gmm=MotionGMM(tuple(robot_gmm.weights), tuple(robot_gmm.stds), robot_gmm.lateral_ratio),
    )


def make_controller(name: str, world: Any, **options: Any) -> RobotController:
    """The controller ``name`` for ``world`` (a ``CrowdWorld`` or a view of one).

    ``name``: a registered controller (:data:`CONTROLLERS`), an exported policy file (``*.pt``) or
    an import path ``"my_pkg.my_module:MyController"``, optionally with ``+sf`` appended for a
    post-hoc safety filter; ``options`` go to its factory or to the filter (e.g.
    ``make_controller("cvar_bf_qp", world, beta=0.2)``, ``make_controller("run/policy.pt+sf", world)``).
    """
    context = controller_context(world)
    if isinstance(name, str):
        wanted = observed_agents(name, getattr(world, "world", world).config)
        if wanted is not None and wanted != context.layout.num_obstacles:
            raise ValueError(
                f"controller {name!r} needs observations of {wanted} agents, this world gives "
                f"{context.layout.num_obstacles}; pass --num-obstacles {wanted} (num_obstacles={wanted})"
            )
        if is_policy_file(unfiltered_name(name)):
            _check_policy_layout(unfiltered_name(name), context)
    return build_controller(name, context, **options)


def observed_agents(name: str, config: WorldConfig) -> int | None:
    """How many observed agents (``num_obstacles``) the controller ``name`` asks for with its
    ``obstacles`` option in a world of ``config`` ("all": every other agent), or None."""
    wanted = required_obstacles(name)
    if wanted == "all":
        return max(config.num_robots + config.pedestrians.num - 1, 1)
    return wanted


def policy_world_options(path: str) -> dict[str, Any]:
    """The flat world options (:data:`POLICY_WORLD_OPTIONS`) the policy file ``path`` was trained
    with, as far as the file records them; an option the file predates is what the world did before
    it existed (:data:`LEGACY_POLICY_OPTIONS`), not today's default."""
    from marl_crowd.policies.actors.export import read_policy_file

    data = read_policy_file(path)
    metadata = data.get("metadata") or {}
    options = {LAYOUT_OPTIONS[key]: value for key, value in data["layout"].items() if key in LAYOUT_OPTIONS}
    trained = {**(metadata.get("train_config") or {}).get("world", {}), **(metadata.get("world_options") or {})}
    options.update({key: value for key, value in trained.items() if key in POLICY_WORLD_OPTIONS})
    return {**LEGACY_POLICY_OPTIONS, **options}


def _check_policy_layout(path: str, context: ControllerContext) -> None:
    # Name the flags that differ rather than print two layout dicts.
    from marl_crowd.policies.actors.export import read_policy_file

    trained = read_policy_file(path)["layout"]
    here = context.layout.to_dict()
    differ = [key for key in LAYOUT_OPTIONS if trained.get(key) != here.get(key)]
    if differ:
        wanted = " ".join(f"--{LAYOUT_OPTIONS[k].replace('_', '-')} {trained.get(k)}" for k in differ)
        found = ", ".join(f"{LAYOUT_OPTIONS[k]}={here.get(k)!r}" for k in differ)
        raise ValueError(
            f"policy {path} was trained with {wanted}; this world has {found} (drop the flag that "
            "sets it, or pass these)"
        )


__all__ = [
    "CONTROLLERS",
    "POLICY_WORLD_OPTIONS",
    "controller_context",
    "make_controller",
    "observed_agents",
    "policy_world_options",
]
