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

import statistics
import time

import torch

import marl_crowd
from marl_crowd.cli import make_parser
from marl_crowd.controllers import observed_agents
from policies.robots.base import bind_worlds

DEFAULT_NAMES = ("goal_seeking", "p_control", "cbf_qp", "cvar_bf_qp", "adaptive_cvar_bf", "orca", "goal_seeking+sf",
                 "cbf_qp[obstacles=all]", "cvar_bf_qp[obstacles=all]", "orca[obstacles=all]", "oracle")


def measure(name: str, model: str, batch: int, warmup: int, repeats: int) -> float:
    """Median µs per robot of one call of controller ``name`` on ``batch`` robots."""
    config = marl_crowd.world_config(robot_model=model)
    obstacles = observed_agents(name, config)
    world = marl_crowd.make_world(batch, seed=0, robot_model=model,
                                  **({} if obstacles is None else {"num_obstacles": obstacles}))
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
    parser.add_argument("--names", nargs="+", default=list(DEFAULT_NAMES), help="controller names")
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--warmup", type=int, default=30, help="goal-seeking steps before timing")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    if args.batch < 1 or args.repeats < 1 or args.warmup < 0:
        parser.error("--batch and --repeats must be >= 1, --warmup >= 0")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; batch {args.batch}, median of "
          f"{args.repeats}, paper world, 20 SFM pedestrians\n")
    print("| controller | single integrator µs/robot-step | unicycle µs/robot-step |\n|---|---:|---:|")
    for name in args.names:
        cells = [measure(name, model, args.batch, args.warmup, args.repeats)
                 for model in ("single_integrator", "unicycle")]
        print(f"| {name} | {cells[0]:.2f} | {cells[1]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
