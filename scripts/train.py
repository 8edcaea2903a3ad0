"""Train a robot policy with rsl-rl PPO on the crowd task.

    python scripts/train.py --method cvar_bf --iterations 200                 # the proposed method
    python scripts/train.py --method ppo --robot-model unicycle --run-dir runs/ppo_uni
    python scripts/train.py --resume runs/cvar_bf_single_integrator_s0 --iterations 100   # 100 more

A run directory gets ``config.json``, rsl-rl's ``model_<it>.pt`` checkpoints every
``--save-interval`` iterations, TensorBoard logs, and at the end ``policy.pt`` (the exported
deterministic policy, for ``evaluate.py`` and the viewer). An existing run directory is never
overwritten unless ``--overwrite`` is given; ``--resume`` continues a run after its latest
checkpoint, in the same directory.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import time

import marl_crowd.training as training
from marl_crowd.config import add_world_arguments, world_kwargs_from_args


def parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run-dir", help="default runs/<method>_<robot_model>_s<seed>")
    parser.add_argument("--overwrite", action="store_true", help="delete an existing run directory first")
    parser.add_argument("--resume", metavar="RUN_DIR", help="continue this run after its latest checkpoint")
    training.add_dataclass_arguments(parser, training.TrainConfig, skip=("world",))
    add_world_arguments(parser)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> str:
    args = parse(argv)
    if args.resume:
        run_dir = args.resume
        cfg = training.load_config(run_dir)
        checkpoint = training.latest_checkpoint(run_dir)
    else:
        fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(training.TrainConfig) if f.name != "world"}
        cfg = training.TrainConfig(**fields, world=world_kwargs_from_args(args))
        model = cfg.world_config.robot.model
        run_dir = args.run_dir or os.path.join("runs", f"{cfg.method}_{model}_s{cfg.seed}")
        if os.path.exists(run_dir):
            if not args.overwrite:
                sys.exit(f"error: run directory {run_dir} exists; pass --overwrite to replace it, --resume {run_dir} "
                         "to continue it, or choose another --run-dir")
            shutil.rmtree(run_dir)
        os.makedirs(run_dir)
        training.save_config(cfg, run_dir)
        checkpoint = None

    runner, env = training.make_runner(cfg, log_dir=run_dir)
    first = training.resume(runner, checkpoint) if checkpoint else 0
    iterations = args.iterations
    print(f"training {cfg.method} on {env.num_envs} robots ({cfg.world_config.robot.model}, "
          f"{cfg.world_config.pedestrians.num} pedestrians), iterations {first}..{first + iterations - 1}, "
          f"run directory {run_dir}")
    start = time.perf_counter()
    runner.learn(iterations)
    elapsed = time.perf_counter() - start
    steps = iterations * cfg.steps_per_env * env.num_envs
    policy_path = os.path.join(run_dir, "policy.pt")
    training.export_run_policy(runner, env, cfg, policy_path, overwrite=True)  # the run's own latest export
    print(f"done: {steps:,} environment steps in {elapsed:.0f} s ({steps / elapsed:,.0f} steps/s); "
          f"policy exported to {policy_path}")
    return run_dir


if __name__ == "__main__":
    main()
