"""Train a robot policy with rsl-rl PPO on the crowd task.

    python scripts/train.py --method cvar_bf --iterations 200                 # the proposed method
    python scripts/train.py --method ppo --robot-model unicycle --run-dir runs/ppo_uni
    python scripts/train.py --resume runs/cvar_bf_single_integrator_s0 --iterations 100   # 100 more
    python scripts/train.py --export runs/cvar_bf_single_integrator_s0 --checkpoint model_50.pt --output p50.pt

A run directory gets ``config.json``, rsl-rl's ``model_<it>.pt`` checkpoints every
``--save-interval`` iterations, TensorBoard logs, and at the end ``policy.pt`` (the exported
deterministic policy, for ``evaluate.py`` and the viewer). An existing run directory is never
overwritten unless ``--overwrite`` is given; ``--resume`` continues a run after its latest
readable checkpoint, in the same directory, iterations and TensorBoard steps going on.

Ctrl-C saves the last finished iteration (``model_<it>.pt`` and ``policy.pt``; the iteration in
progress is lost) and exits with status 130; ``--resume`` continues from there. ``--export``
turns a checkpoint of a run (default: the latest) into a policy file without training.

Several processes (rsl-rl's distributed mode, see :mod:`marl_crowd.distributed`)::

    torchrun --standalone --nproc_per_node 2 scripts/train.py --method cvar_bf --num-envs 1024
    torchrun --standalone --nproc_per_node 2 scripts/train.py --resume runs/cvar_bf_single_integrator_s0

``--num-envs`` is the total: each rank steps ``num_envs / N`` robots in worlds seeded ``seed +
rank`` and the gradients are averaged over the ranks, so an N-rank run has the batch of a 1-rank
run of the same options. CPU ranks talk over gloo; ``--device cuda`` gives rank r ``cuda:r``
(NCCL). Only rank 0 writes (run directory, TensorBoard, checkpoints, ``policy.pt``) and prints;
``--resume`` loads the same checkpoint on every rank. ``--threads auto`` (the default) gives each
rank its share of the machine's CPUs, ``--threads N`` is per rank. When a rank fails, torchrun
stops the others; a Ctrl-C saves the last finished iteration as above. ``--export`` runs without
torchrun.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import signal
import sys
import time
from typing import NoReturn

import torch.distributed as dist

import marl_crowd.training as training
from marl_crowd.cli import USER_ERRORS, make_parser
from marl_crowd.config import add_world_arguments, world_kwargs_from_args
from marl_crowd.distributed import Launch, current_launch, end_distributed, rank_threads
from marl_crowd.threads import set_thread_budget
from policies.files import UnreadableFileError


def parse(argv: list[str] | None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    parser = make_parser(__doc__, world_options=False)
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--run-dir", help="default runs/<method>_<robot_model>_s<seed>")
    mode.add_argument("--resume", metavar="RUN_DIR", help="continue this run after its latest checkpoint")
    mode.add_argument("--export", metavar="RUN_DIR", help="write a policy file from a checkpoint of this run; "
                                                          "no training")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete an existing run directory first; with --export, replace the output file")
    parser.add_argument("--checkpoint", metavar="MODEL_PT",
                        help="with --export: the checkpoint (a name in RUN_DIR or a path; default the latest)")
    parser.add_argument("--output", metavar="PATH", help="with --export: the policy file (default RUN_DIR/policy.pt)")
    training.add_dataclass_arguments(parser, training.TrainConfig, skip=("world",))
    add_world_arguments(parser)
    args = parser.parse_args(argv)
    if not args.export and (args.checkpoint or args.output):
        parser.error("--checkpoint and --output go with --export")
    return parser, args


def main(argv: list[str] | None = None) -> str:
    parser, args = parse(argv)
    launch = None
    try:
        try:  # what the user typed or pointed to is checked here: one line naming it, no traceback
            launch = current_launch()
            if launch.local_world_size > 1 and args.threads is None:  # ranks on one machine: split, not fight
                set_thread_budget(rank_threads(launch))
            if args.export:
                if launch.distributed:
                    raise ValueError("--export writes one file: run it without torchrun")
                return export(args)
            cfg, run_dir, checkpoint = prepare(args, launch)
        except (*USER_ERRORS, UnreadableFileError) as error:
            if launch is not None and not launch.is_main:
                sys.exit(2)  # every rank checks the same input; rank 0 says what is wrong
            parser.error(str(error))
        return train(args, cfg, run_dir, checkpoint, launch)
    except KeyboardInterrupt:  # train() saves what it computed itself; before that there is nothing
        if launch is None or launch.is_main:
            print("\ninterrupted: nothing saved", file=sys.stderr)
        sys.exit(130)


def export(args: argparse.Namespace) -> str:
    run_dir = args.export
    cfg = training.load_config(run_dir)
    if args.checkpoint:
        checkpoint = args.checkpoint if os.path.dirname(args.checkpoint) else os.path.join(run_dir, args.checkpoint)
    else:
        checkpoint = latest_readable_checkpoint(run_dir)
    output = args.output or os.path.join(run_dir, "policy.pt")
    if os.path.exists(output) and not args.overwrite:
        raise FileExistsError(f"{output} exists; pass --overwrite to replace it, or choose another --output")
    runner, env = training.make_runner(cfg)  # no log_dir: nothing is written to the run
    training.load_checkpoint(runner, checkpoint)
    training.export_run_policy(runner, env, cfg, output, overwrite=args.overwrite)
    print(f"exported {checkpoint} (iteration {runner.current_learning_iteration}) to {output}")
    return output


def latest_readable_checkpoint(run_dir: str, warn: bool = True) -> str:
    checkpoint, skipped = training.latest_readable_checkpoint(run_dir)
    for reason in skipped if warn else ():
        print(f"warning: {reason}; falling back to an earlier checkpoint", file=sys.stderr)
    return checkpoint


def read_method_inputs(cfg: training.TrainConfig) -> None:
    """Build the method's actor entries, which read the files it needs (``--predictor``): a missing
    or bad one is a user's error here, before a run directory is made, not a traceback in training."""
    training.METHODS[cfg.method].actor(cfg, cfg.world_config)


def prepare(args: argparse.Namespace, launch: Launch) -> tuple[training.TrainConfig, str, str | None]:
    """The run's config, its directory (created for a new run, by rank 0) and the checkpoint to
    resume (every rank reads the run before any rank trains, so all find the same one)."""
    if args.resume:
        run_dir = args.resume
        cfg = training.load_config(run_dir)
        read_method_inputs(cfg)
        checkpoint = latest_readable_checkpoint(run_dir, warn=launch.is_main)
    else:
        fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(training.TrainConfig) if f.name != "world"}
        cfg = training.TrainConfig(**fields, world=world_kwargs_from_args(args))
        read_method_inputs(cfg)
        model = cfg.world_config.robot.model
        run_dir = args.run_dir or os.path.join("runs", f"{cfg.method}_{model}_s{cfg.seed}")
        checkpoint = None
        if not launch.is_main:  # rank 0 makes the directory; should it refuse, torchrun stops this rank
            return cfg, run_dir, checkpoint
        if os.path.exists(run_dir):
            if not args.overwrite:
                raise FileExistsError(f"run directory {run_dir} exists; pass --overwrite to replace it, --resume "
                                      f"{run_dir} to continue it, or choose another --run-dir")
            shutil.rmtree(run_dir)
        os.makedirs(run_dir)
        training.save_config(cfg, run_dir)
    return cfg, run_dir, checkpoint


def train(args: argparse.Namespace, cfg: training.TrainConfig, run_dir: str, checkpoint: str | None,
          launch: Launch) -> str:
    say = print if launch.is_main else lambda *_, **__: None
    runner, env = training.make_runner(cfg, log_dir=run_dir)
    first = training.resume(runner, checkpoint) if checkpoint else 0
    if checkpoint:
        say(f"resuming from {checkpoint} (iteration {first - 1})")
    iterations, ranks = args.iterations, f" in {launch.world_size} ranks" if launch.distributed else ""
    say(f"training {cfg.method} on {cfg.num_envs} robots{ranks} ({cfg.world_config.robot.model}, "
        f"{cfg.world_config.pedestrians.num} pedestrians), iterations {first}..{first + iterations - 1}, "
        f"run directory {run_dir}")
    policy_path = os.path.join(run_dir, "policy.pt")
    start = time.perf_counter()
    try:
        runner.learn(iterations)
        if launch.is_main:
            training.export_run_policy(runner, env, cfg, policy_path, overwrite=True)  # the run's own latest export
        if launch.distributed and dist.is_initialized():
            # Only rank 0 writes the last checkpoint and the policy, after the other ranks have left
            # rsl-rl's loop: without this wait a rank could return (and, in a caller that trains
            # again, e.g. resumes) while the run's files are still being written.
            dist.barrier()
    except KeyboardInterrupt:
        if launch.is_main:  # rank 0 saves and says so
            save_interrupted(runner, env, cfg, run_dir, launch)
        sys.exit(130)
    except RuntimeError as error:
        if not (launch.distributed and peer_stopped(error)):
            raise
        print(f"rank {launch.rank}: stopped because another rank of the run did (its output says why): "
              f"{str(error).splitlines()[0]}", file=sys.stderr)
        if launch.is_main:  # e.g. a rank that left first on a Ctrl-C: what rank 0 has is still saved
            save_interrupted(runner, env, cfg, run_dir, launch, status=1)
        sys.exit(1)
    elapsed = time.perf_counter() - start
    steps = iterations * cfg.steps_per_env * cfg.num_envs
    say(f"done: {steps:,} environment steps in {elapsed:.0f} s ({steps / elapsed:,.0f} steps/s); "
        f"policy exported to {policy_path}")
    return run_dir


def peer_stopped(error: RuntimeError) -> bool:
    """Whether ``error`` is a collective's report that another rank has gone (gloo raises a plain
    RuntimeError from its transport, NCCL a ``DistError``)."""
    return isinstance(error, dist.DistError) or "gloo/transport" in str(error)


def save_interrupted(runner: training.CrowdRunner, env: training.CrowdVecEnv, cfg: training.TrainConfig,
                     run_dir: str, launch: Launch, status: int = 130) -> NoReturn:
    """After a Ctrl-C (or, under torchrun, another rank's end): save the last finished iteration
    (the one cut off is lost), say what was saved and how to go on, exit with ``status`` (130:
    the shell's status for SIGINT)."""
    it = runner.rollback()
    if it is None:
        print(f"\ninterrupted before iteration {runner.current_learning_iteration} finished: nothing new to save in "
              f"{run_dir}", file=sys.stderr)
        sys.exit(status)
    checkpoint, policy = os.path.join(run_dir, f"model_{it}.pt"), os.path.join(run_dir, "policy.pt")
    saved = []
    try:
        runner.save(checkpoint)
        saved.append(checkpoint)
        training.export_run_policy(runner, env, cfg, policy, overwrite=True)
        saved.append(policy)
    except KeyboardInterrupt:  # a second Ctrl-C: the atomic writes leave the file it cut off as it was
        pass
    what = f"saved iteration {it} to {' and '.join(saved)}" if saved else f"iteration {it} not saved (second Ctrl-C)"
    launcher = f"torchrun --nproc_per_node {launch.local_world_size}" if launch.distributed else "python"
    print(f"\ninterrupted: {what}; continue with: {launcher} scripts/train.py --resume {run_dir}", file=sys.stderr)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # all saved: a further Ctrl-C would only cut the exit short
    sys.exit(status)


if __name__ == "__main__":
    try:
        main()
    finally:
        end_distributed()
