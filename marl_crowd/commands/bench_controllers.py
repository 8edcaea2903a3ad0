"""Cost of each robot controller: microseconds per robot-step at a batch of robots.

For each controller and robot model, a world batch of ``--batch`` robots in the default (paper's)
world walks ``--warmup`` steps under goal seeking, so the observations are real crowd scenes; then
the controller is called on that batch ``--repeats`` times (after one untimed call: numba
compilation) and the median is reported, per robot.

    python scripts/bench_controllers.py
    python scripts/bench_controllers.py --names cbf_qp "cbf_qp[obstacles=all]" --batch 1024
    python scripts/bench_controllers.py --names oracle     # the privileged oracle alone (its world copy included)
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

import torch

import marl_crowd
from marl_crowd.cli import USER_ERRORS, make_parser, positive_int
from marl_crowd.controllers import observed_agents
from marl_crowd.policies.robots import CONTROLLERS, describe_controllers
from marl_crowd.policies.robots.base import bind_worlds
from marl_crowd.policies.robots.registry import is_policy_file, required_obstacles, resolve_import_path, unfiltered_name

DEFAULT_NAMES = (
    "goal_seeking",
    "p_control",
    "cbf_qp",
    "cvar_bf_qp",
    "adaptive_cvar_bf",
    "orca",
    "goal_seeking+sf",
    "cbf_qp[obstacles=all]",
    "cvar_bf_qp[obstacles=all]",
    "orca[obstacles=all]",
    "oracle",
)


def check_name(name: str) -> None:
    """A ValueError when ``name`` names no controller (a typo, a missing policy file, a bad import
    path or ``obstacles`` option), found without building a world: option values are checked when
    the controller is built."""
    required_obstacles(name)
    base, inner = name, unfiltered_name(name)
    while inner != base:  # "cbf_qp[obstacles=all]+sf" -> "cbf_qp[obstacles=all]" -> "cbf_qp"
        base, inner = inner, unfiltered_name(inner)
    if base in CONTROLLERS:
        return
    if is_policy_file(base):
        if not os.path.isfile(base):
            raise FileNotFoundError(f"controller {name!r}: policy file {base} does not exist")
    elif ":" in base:
        resolve_import_path(base)
    else:
        raise ValueError(f"controller must be {describe_controllers()}, got {name!r}")


def measure(name: str, model: str, batch: int, warmup: int, repeats: int) -> float:
    """Median µs per robot of one call of controller ``name`` on ``batch`` robots."""
    config = marl_crowd.world_config(robot_model=model)
    obstacles = observed_agents(name, config)
    overrides: dict[str, Any] = {} if obstacles is None else {"num_obstacles": obstacles}
    world = marl_crowd.make_world(batch, seed=0, robot_model=model, **overrides)
    walker = marl_crowd.make_controller("goal_seeking", world)
    obs = world.reset()
    for _ in range(warmup):
        result = world.step(walker(obs.reshape(batch, -1)).reshape(batch, 1, 2))
        obs = world.reset(result.world_done) if result.world_done.any() else result.observations
    controller = marl_crowd.make_controller(name, world)
    bind_worlds(controller, [world])  # a privileged controller (the oracle) reads the world
    flat = obs.reshape(batch, -1)
    controller(flat)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        controller(flat)
        times.append(time.perf_counter() - start)
    return statistics.median(times) / batch * 1e6


def main(argv: list[str] | None = None) -> None:
    parser = make_parser(__doc__, world_options=False)
    parser.add_argument(
        "--names", nargs="+", default=list(DEFAULT_NAMES), help=f"controllers, each {describe_controllers()}"
    )
    parser.add_argument("--batch", type=positive_int, default=4096)
    parser.add_argument("--warmup", type=int, default=30, help="goal-seeking steps before timing")
    parser.add_argument("--repeats", type=positive_int, default=5)
    args = parser.parse_args(argv)
    if args.warmup < 0:
        parser.error(f"--warmup must be an integer >= 0, got {args.warmup}")
    try:
        for name in args.names:
            check_name(name)
    except USER_ERRORS as error:
        parser.error(f"--names: {error}")
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; batch {args.batch}, median of "
        f"{args.repeats}, paper world, 20 SFM pedestrians\n"
    )
    print("| controller | single integrator µs/robot-step | unicycle µs/robot-step |\n|---|---:|---:|")
    for name in args.names:
        try:  # an option's value, such as cvar_bf_qp[beta=abc], is refused when the controller is built
            cells = [
                measure(name, model, args.batch, args.warmup, args.repeats)
                for model in ("single_integrator", "unicycle")
            ]
        except USER_ERRORS as error:
            parser.error(f"--names {name}: {error}")
        print(f"| {name} | {cells[0]:.2f} | {cells[1]:.2f} |", flush=True)
