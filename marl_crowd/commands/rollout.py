"""Roll out robots in batched crowd worlds and print the paper's episode metrics.

The framework's smallest end-to-end job: ``--episodes`` worlds with SFM pedestrians stepped
together, one robot episode each, driven by a robot controller (by default the CVaR-BF-QP safety
filter over a goal-seeking nominal control), metrics printed as a table. ``--controller`` takes a
registered name (``marl_crowd.CONTROLLERS``), an exported policy file (its robot and observation
settings are read from the file) or an import path ``package.module:Class``.

    python scripts/rollout.py --episodes 200 --controller goal_seeking --num-pedestrians 30
"""

from __future__ import annotations

import time

import marl_crowd
from marl_crowd.cli import USER_ERRORS, make_parser, world_options
from marl_crowd.config import world_kwargs_from_args
from marl_crowd.evaluation import GEOMETRY_METRICS, LABELS, METRICS, UNITS, controller_world_options, run_protocol
from marl_crowd.kernel_compiles import kernel_compiles
from marl_crowd.policies.robots import describe_controllers


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = make_parser(__doc__)
    parser.add_argument("--episodes", type=int, default=128, help="robot episodes, one per world (default 128)")
    parser.add_argument("--controller", default="cvar_bf_qp", help=f"{describe_controllers()} (default cvar_bf_qp)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    try:
        base = controller_world_options(args.controller, world_kwargs_from_args(args))
    except USER_ERRORS as error:
        parser.error(str(error))
    options = world_options(parser, args, base=base)
    # one episode per world, all stepped together: every episode counts, long ones as much as short ones
    try:  # the seed and the device are checked by the world
        world = marl_crowd.make_world(args.episodes, device=args.device, seed=args.seed, **options)
        controller = marl_crowd.make_controller(args.controller, world)
    except USER_ERRORS as error:
        parser.error(str(error))
    cfg = world.config
    print(
        f"{args.controller} robot ({cfg.robot.model}), {cfg.pedestrians.num} {cfg.pedestrians.policy} pedestrians, "
        f"scenario {cfg.scenario}: {args.episodes} episodes, seed {args.seed} ..."
    )
    start = time.time()
    metrics = run_protocol(controller, [world], name=args.controller)[0]
    end = time.time()
    compiling = kernel_compiles().seconds(start, end)
    elapsed = end - start - compiling
    print("| metric | value |\n|---|---:|")
    for key in (key for key in METRICS if world.num_segments or key not in GEOMETRY_METRICS):
        value, unit = metrics[key], f" {UNITS[key]}" if UNITS[key] else ""
        print(f"| {LABELS[key]} | {'–' if value != value else f'{value:.2f}{unit}'} |")
    steps = int(world.steps.max())
    compiled = f"; {compiling:.1f} s compiling kernels not counted" if compiling >= 0.05 else ""
    print(
        f"\n{steps} batched steps of {args.episodes} worlds in {elapsed:.1f} s "
        f"({steps * args.episodes / elapsed:,.0f} world-steps/s with the controller{compiled})"
    )
    return metrics
