"""Train a robot policy with rsl-rl PPO on the crowd task.

    python scripts/train.py --method cvar_bf --iterations 200                 # the proposed method
    python scripts/train.py --method ppo --robot-model unicycle --run-dir runs/ppo_uni
    python scripts/train.py --resume runs/cvar_bf_single_integrator_s0                  # to its total
    python scripts/train.py --resume runs/cvar_bf_single_integrator_s0 --iterations 100   # 100 more
    python scripts/train.py --export runs/cvar_bf_single_integrator_s0 --checkpoint model_50.pt --output p50.pt

A run directory gets ``config.json``, rsl-rl's ``model_<it>.pt`` checkpoints every
``--save-interval`` iterations, TensorBoard logs, and at the end ``policy.pt`` (the exported
deterministic policy, for ``evaluate.py`` and the viewer). An existing run directory is never
overwritten unless ``--overwrite`` is given; ``--resume`` continues a run after its latest
readable checkpoint, in the same directory, iterations and TensorBoard steps going on, up to the
run's own total (``iterations`` in its ``config.json``) or, with ``--iterations N``, for N more
(which becomes the run's total). While a process trains in a run directory its ``train.lock``
holds the process's pid, and a second ``--resume`` (or ``--overwrite``) of it is refused.

Ctrl-C saves the last finished iteration (``model_<it>.pt`` and ``policy.pt``; the iteration in
progress is lost) and exits with status 130; ``--resume`` continues from there. A ``kill -9`` or
a crash loses the iteration in progress too, no more: every finished iteration is written to the
rolling ``last.pt``, which ``--resume`` takes when it is newer than the last ``model_<it>.pt``
(temporaries a kill left behind are removed). ``--export`` turns a checkpoint of a run (default:
the latest) into a policy file without training. A file that cannot be written (a full or
read-only disk) stops training with one line naming it, status 1.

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
from marl_crowd.distributed import Launch, current_launch, rank_threads
from marl_crowd.locks import FileLock, remove_stale_temporaries
from marl_crowd.policies.files import UnreadableFileError
from marl_crowd.threads import set_thread_budget


def parse(argv: list[str] | None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    parser = make_parser(__doc__, world_options=False)
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--run-dir", help="default runs/<method>_<robot_model>_s<seed>")
    mode.add_argument("--resume", metavar="RUN_DIR", help="continue this run after its latest checkpoint")
    mode.add_argument(
        "--export", metavar="RUN_DIR", help="write a policy file from a checkpoint of this run; no training"
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="delete an existing run directory first; with --export, replace the output file",
    )
    parser.add_argument(
        "--checkpoint",
        metavar="MODEL_PT",
        help="with --export: the checkpoint (a name in RUN_DIR or a path; default the latest)",
    )
    parser.add_argument("--output", metavar="PATH", help="with --export: the policy file (default RUN_DIR/policy.pt)")
    training.add_dataclass_arguments(parser, training.TrainConfig, skip=("world",))
    iterations = next(action for action in parser._actions if action.dest == "iterations")
    iterations.default = None  # with --resume: the run's own total, unless given
    iterations.help = (
        f"default {training.TrainConfig.iterations}; with --resume, N more (default: on to the run's total)"
    )
    add_world_arguments(parser)
    args = parser.parse_args(argv)
    if not args.export and (args.checkpoint or args.output):
        parser.error("--checkpoint and --output go with --export")
    return parser, args


def main(argv: list[str] | None = None) -> str:
    parser, args = parse(argv)
    launch, lock = None, None
    try:
        try:  # what the user typed or pointed to is checked here: one line naming it, no traceback
            launch = current_launch()
            if launch.local_world_size > 1 and args.threads is None:  # ranks on one machine: split, not fight
                set_thread_budget(rank_threads(launch))
            if args.export:
                if launch.distributed:
                    raise ValueError("--export writes one file: run it without torchrun")
                return export(args)
            cfg, run_dir, checkpoint, lock = prepare(args, launch)
        except (*USER_ERRORS, UnreadableFileError, OSError) as error:
            if launch is not None and not launch.is_main:
                sys.exit(2)  # every rank checks the same input; rank 0 says what is wrong
            parser.error(one_line(error))
        try:
            return train(args, cfg, run_dir, checkpoint, launch)
        except OSError as error:  # a full or read-only disk: rsl-rl's C++ writer says only "iostream error"
            print(f"{parser.prog}: error: {one_line(error)}", file=sys.stderr)
            sys.exit(1)
    except KeyboardInterrupt:  # train() saves what it computed itself; before that there is nothing
        if launch is None or launch.is_main:
            print("\ninterrupted: nothing saved", file=sys.stderr)
        sys.exit(130)
    finally:
        if lock is not None:
            lock.release()


def one_line(error: BaseException) -> str:
    """An error as one line: an OS error as its file and the OS's reason (no ``[Errno N]``)."""
    if isinstance(error, OSError) and error.filename and error.strerror:
        return f"{error.filename}: {error.strerror}"
    return str(error)


def export(args: argparse.Namespace) -> str:
    run_dir = args.export
    cfg = training.load_config(run_dir)
    if args.checkpoint:
        checkpoint = args.checkpoint if os.path.dirname(args.checkpoint) else os.path.join(run_dir, args.checkpoint)
    else:
        checkpoint = latest_readable_checkpoint(run_dir)
    output = args.output or os.path.join(run_dir, "policy.pt")
    if os.path.isdir(output):
        raise IsADirectoryError(
            f"--output {output} is a folder; name the policy file, e.g. {os.path.join(output, 'policy.pt')}"
        )
    if os.path.exists(output) and not args.overwrite:
        raise FileExistsError(f"{output} exists; pass --overwrite to replace it, or choose another --output")
    runner, env = training.make_runner(cfg, quiet=True)  # no log_dir: nothing is written to the run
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


def prepare(args: argparse.Namespace, launch: Launch) -> tuple[training.TrainConfig, str, str | None, FileLock | None]:
    """The run's config (its ``iterations`` the run's total), its directory (created for a new
    run, by rank 0), the checkpoint to resume (every rank reads the run before any rank trains, so
    all find the same one) and rank 0's lock on the directory."""
    if args.resume:
        run_dir = args.resume
        cfg = training.load_config(run_dir)
        read_method_inputs(cfg)
        if args.iterations is not None and args.iterations < 1:
            raise ValueError(f"--iterations must be >= 1 (iterations to train), got {args.iterations}")
        lock = open_run_dir(run_dir) if launch.is_main else None
        try:
            checkpoint = latest_readable_checkpoint(run_dir, warn=launch.is_main)
            done = training.read_checkpoint(checkpoint)["iter"] + 1
            if args.iterations is None and done >= cfg.iterations:
                raise ValueError(
                    f"{run_dir} has finished its {cfg.iterations} iterations (0..{cfg.iterations - 1}); "
                    f"pass --iterations N to train N more"
                )
            total = cfg.iterations if args.iterations is None else done + args.iterations
            if total != cfg.iterations:
                cfg = dataclasses.replace(cfg, iterations=total)  # checked as any config
                if launch.is_main:
                    training.save_config(cfg, run_dir)  # a resume without --iterations goes on to this total
        except BaseException:
            if lock is not None:
                lock.release()
            raise
        return cfg, run_dir, checkpoint, lock
    fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(training.TrainConfig) if f.name != "world"}
    if fields["iterations"] is None:
        fields["iterations"] = training.TrainConfig.iterations
    cfg = training.TrainConfig(**fields, world=world_kwargs_from_args(args))
    read_method_inputs(cfg)
    model = cfg.world_config.robot.model
    run_dir = args.run_dir or os.path.join("runs", f"{cfg.method}_{model}_s{cfg.seed}")
    if not launch.is_main:  # rank 0 makes the directory; should it refuse, torchrun stops this rank
        return cfg, run_dir, None, None
    if os.path.exists(run_dir):
        if not args.overwrite:
            raise FileExistsError(
                f"run directory {run_dir} exists; pass --overwrite to replace it, --resume "
                f"{run_dir} to continue it, or choose another --run-dir"
            )
        if os.path.isdir(run_dir):
            training.lock_run_dir(run_dir).release()  # nobody trains in it: it may go
        shutil.rmtree(run_dir)
    try:
        os.makedirs(run_dir)
    except OSError as error:  # e.g. under a file, or where this user cannot write
        raise OSError(error.errno, f"cannot create the run directory: {error.strerror}", run_dir) from error
    lock = training.lock_run_dir(run_dir)
    try:
        training.save_config(cfg, run_dir)
    except BaseException:
        lock.release()
        raise
    return cfg, run_dir, None, lock


def open_run_dir(run_dir: str) -> FileLock:
    """Lock ``run_dir`` to train in it and remove the temporaries a killed process left there."""
    lock = training.lock_run_dir(run_dir)
    removed = remove_stale_temporaries(run_dir)
    if removed:
        print(
            f"removed {len(removed)} temporary file(s) a killed process left: "
            f"{', '.join(os.path.basename(path) for path in removed)}",
            file=sys.stderr,
        )
    return lock


def train(
    args: argparse.Namespace, cfg: training.TrainConfig, run_dir: str, checkpoint: str | None, launch: Launch
) -> str:
    say = print if launch.is_main else lambda *_, **__: None
    runner, env = training.make_runner(cfg, log_dir=run_dir)
    first = training.resume(runner, checkpoint) if checkpoint else 0
    iterations = cfg.iterations - first
    if checkpoint:
        more = f"{iterations} more iteration{'s' if iterations > 1 else ''}"
        how = (
            f"for {more}; the run's total is now {cfg.iterations}"
            if args.iterations
            else f"on to the run's total of {cfg.iterations} iterations (--iterations N trains N more instead)"
        )
        say(f"resuming from {checkpoint} (iteration {first - 1}) {how}")
    ranks = f" in {launch.world_size} ranks" if launch.distributed else ""
    say(
        f"training {cfg.method} on {cfg.num_envs} robots{ranks} ({cfg.world_config.robot.model}, "
        f"{cfg.world_config.pedestrians.num} pedestrians), iterations {first}..{first + iterations - 1}, "
        f"run directory {run_dir}"
    )
    policy_path = os.path.join(run_dir, "policy.pt")
    start, wall_start = time.perf_counter(), time.time()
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
        print(
            f"rank {launch.rank}: stopped because another rank of the run did (its output says why): "
            f"{str(error).splitlines()[0]}",
            file=sys.stderr,
        )
        if launch.is_main:  # e.g. a rank that left first on a Ctrl-C: what rank 0 has is still saved
            save_interrupted(runner, env, cfg, run_dir, launch, status=1)
        sys.exit(1)
    compiling = training.kernel_compiles().seconds(wall_start, time.time())
    elapsed = time.perf_counter() - start - compiling
    steps = iterations * cfg.steps_per_env * cfg.num_envs
    compiled = f", not counting {compiling:.0f} s compiling kernels" if compiling >= 0.5 else ""
    say(
        f"done: {steps:,} environment steps in {elapsed:.0f} s ({steps / elapsed:,.0f} steps/s{compiled}); "
        f"policy exported to {policy_path}"
    )
    return run_dir


def peer_stopped(error: RuntimeError) -> bool:
    """Whether ``error`` is a collective's report that another rank has gone (gloo raises a plain
    RuntimeError from its transport, NCCL a ``DistError``)."""
    return isinstance(error, dist.DistError) or "gloo/transport" in str(error)


def save_interrupted(
    runner: training.CrowdRunner,
    env: training.CrowdVecEnv,
    cfg: training.TrainConfig,
    run_dir: str,
    launch: Launch,
    status: int = 130,
) -> NoReturn:
    """After a Ctrl-C (or, under torchrun, another rank's end): save the last finished iteration
    (the one cut off is lost), say what was saved and how to go on, exit with ``status`` (130:
    the shell's status for SIGINT)."""
    it = runner.rollback()
    if it is None:
        print(
            f"\ninterrupted before iteration {runner.current_learning_iteration} finished: nothing new to save in "
            f"{run_dir}",
            file=sys.stderr,
        )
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
