"""Roll out robots in batched crowd worlds and print the paper's episode metrics.

The framework's smallest end-to-end job: B worlds with SFM pedestrians, a built-in robot
controller, episodes collected until ``--episodes`` have ended, metrics printed as a table.

    python scripts/rollout.py --num-worlds 64 --episodes 200 --num-pedestrians 20
"""

from __future__ import annotations

import argparse
import time

import torch
from tqdm import tqdm

import marl_crowd
from marl_crowd.config import add_world_arguments, world_kwargs_from_args
from policies.robots import GoalSeeking

CONTROLLERS = {"goal_seeking": GoalSeeking}


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-worlds", type=int, default=64, help="worlds stepped together (default 64)")
    parser.add_argument("--episodes", type=int, default=128, help="robot episodes to collect (default 128)")
    parser.add_argument("--controller", choices=sorted(CONTROLLERS), default="goal_seeking")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    add_world_arguments(parser)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")

    world = marl_crowd.make_world(args.num_worlds, device=args.device, seed=args.seed, **world_kwargs_from_args(args))
    robot = world.config.robot
    controller = CONTROLLERS[args.controller](world.layout.to_dict(), v_max=robot.v_max, omega_max=robot.omega_max)
    log = marl_crowd.EpisodeLog()
    observations = world.reset()
    steps, start = 0, time.perf_counter()
    with tqdm(total=args.episodes, desc="episodes", unit="ep") as bar:
        while len(log) < args.episodes:
            result = world.step(controller(observations))
            log.add(result.episodes)
            bar.update(min(len(result.episodes), args.episodes - bar.n))
            observations = world.reset(result.world_done) if bool(result.world_done.any()) else result.observations
            steps += 1
    elapsed = time.perf_counter() - start

    metrics = marl_crowd.summarize(log.records())
    cfg = world.config
    print(f"\n{args.controller} robot ({cfg.robot.model}), {cfg.pedestrians.num} {cfg.pedestrians.policy} pedestrians, "
          f"scenario {cfg.scenario}, {metrics['episodes']} episodes, seed {args.seed}")
    print("| metric | value |\n|---|---|")
    for name, label in [("success_rate", "SR"), ("collision_rate", "CR"), ("timeout_rate", "timeout rate"),
                        ("avg_return", "Avg. Ret."), ("traj_time", "Traj. Time (s)"), ("min_dist", "Min. Dist. (m)")]:
        print(f"| {label} | {metrics[name]:.3f} |")
    print(f"\n{steps * args.num_worlds / elapsed:,.0f} world-steps/s ({steps} batched steps of {args.num_worlds} worlds)")
    return metrics


if __name__ == "__main__":
    main()
