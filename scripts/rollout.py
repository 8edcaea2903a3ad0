"""Roll out robots in batched crowd worlds and print the paper's episode metrics.

The framework's smallest end-to-end job: ``--episodes`` worlds with SFM pedestrians stepped
together, one robot episode each, driven by a robot controller (by default the CVaR-BF-QP safety
filter over a goal-seeking nominal control; any built-in controller or an exported policy file),
metrics printed as a table.

    python scripts/rollout.py --episodes 200 --controller goal_seeking --num-pedestrians 30
"""

from __future__ import annotations

import argparse
import time

import marl_crowd
from marl_crowd.config import add_world_arguments, world_kwargs_from_args
from marl_crowd.evaluation import BUILTIN, make_controller, run_protocol


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=128, help="robot episodes, one per world (default 128)")
    parser.add_argument("--controller", default="cvar_bf_qp",
                        help=f"one of {', '.join(BUILTIN)} or an exported policy file (default cvar_bf_qp)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    add_world_arguments(parser)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")

    # one episode per world, all stepped together: every episode counts, long ones as much as short ones
    world = marl_crowd.make_world(args.episodes, device=args.device, seed=args.seed, **world_kwargs_from_args(args))
    controller = make_controller(args.controller, world.layout.to_dict(), world.config)
    cfg = world.config
    print(f"{args.controller} robot ({cfg.robot.model}), {cfg.pedestrians.num} {cfg.pedestrians.policy} pedestrians, "
          f"scenario {cfg.scenario}: {args.episodes} episodes, seed {args.seed} ...")
    start = time.perf_counter()
    metrics = run_protocol(controller, [world])[0]
    elapsed = time.perf_counter() - start
    print("| metric | value |\n|---|---|")
    for name, label in [("success_rate", "SR"), ("collision_rate", "CR"), ("timeout_rate", "timeout rate"),
                        ("avg_return", "Avg. Ret."), ("traj_time", "Traj. Time (s)"), ("min_dist", "Min. Dist. (m)"),
                        ("infeasible_rate", "QP infeasibility rate"), ("mean_beta", "mean β")]:
        value = metrics[name]
        print(f"| {label} | {'n/a' if value != value else f'{value:.3f}'} |")
    steps = int(world.steps.max())
    print(f"\n{steps} batched steps of {args.episodes} worlds in {elapsed:.1f} s "
          f"({steps * args.episodes / elapsed:,.0f} world-steps/s with the controller)")
    return metrics


if __name__ == "__main__":
    main()
