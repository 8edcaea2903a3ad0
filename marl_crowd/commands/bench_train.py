"""End-to-end training throughput: environment steps per second including PPO updates, for a run
alone and for ``--concurrent`` runs at once on the same machine.

For each method, each measurement is a worker process (this command with ``--worker``) that builds
the rsl-rl runner on ``--num-envs`` robots, runs one warm-up iteration (numba compilation,
allocator), reports ready and waits; once every worker of the measurement is ready they all start
``--iterations`` timed iterations at the same moment. A worker that finishes first keeps training
(untimed) until the last one is done, so that each timed window is fully concurrent. The workers
use the framework's thread budget (``--threads``, default ``$MARL_CROWD_THREADS`` or ``auto``, see
:mod:`marl_crowd.threads`).

The table gives the solo throughput, each concurrent process's throughput and its ratio to solo,
and the load of other processes on the machine during each measurement (``/proc/stat`` less the
workers' CPU time), which says when a figure is disturbed by someone else's job.

    python scripts/bench_train.py                       # solo and 2 concurrent, all methods
    python scripts/bench_train.py --concurrent 1        # solo only
    python scripts/bench_train.py --methods ppo cvar_bf --num-envs 1024 --iterations 5 --repeats 2
    python scripts/bench_train.py --device cuda --methods cvar_bf --num-envs 65536 --concurrent 1
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import select
import shutil
import subprocess
import sys
import tempfile
import time

import torch

from marl_crowd.cli import available_device, make_parser, positive_int
from marl_crowd.methods import METHODS
from marl_crowd.threads import add_threads_argument, apply_threads_argument
from marl_crowd.training import TrainConfig, make_runner

_TAG = "@@bench "  # protocol lines between worker and parent; anything else on stdout is ignored


def measure(
    method: str, num_envs: int, steps_per_env: int, iterations: int, ready=None, keep_running=None, device: str = "cpu"
) -> dict[str, float]:
    """Env steps/s (incl. PPO update), rollout and update s per iteration of one run in this process.

    ``ready()``, if given, is called after the warm-up and should return when timing may start;
    ``keep_running()``, if given, is polled after the timed iterations: the run goes on (untimed)
    while it returns True.
    """
    cfg = TrainConfig(method=method, num_envs=num_envs, steps_per_env=steps_per_env, device=device)
    # a run folder, so that the timed iterations write what a real run writes (TensorBoard, last.pt)
    run_dir = tempfile.mkdtemp(prefix="bench_train_")
    try:
        return _measure(cfg, run_dir, iterations, ready, keep_running)
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def _measure(cfg: TrainConfig, run_dir: str, iterations: int, ready, keep_running) -> dict[str, float]:
    with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints the model architectures
        runner, _ = make_runner(cfg, log_dir=run_dir)
        runner.learn(1)
    update, learn_time = runner.alg.update, [0.0]

    def timed_update():
        start = time.perf_counter()
        result = update()
        learn_time[0] += time.perf_counter() - start
        return result

    if ready is not None:
        ready()
    runner.alg.update = timed_update
    synchronize = torch.cuda.synchronize if torch.device(cfg.device).type == "cuda" else lambda: None
    synchronize()
    start, cpu = time.perf_counter(), time.process_time()
    with contextlib.redirect_stdout(io.StringIO()):
        runner.learn(iterations)
    synchronize()
    total, cpu = time.perf_counter() - start, time.process_time() - cpu
    steps = iterations * cfg.steps_per_env * cfg.num_envs
    saves = []
    for _ in range(5):  # the rolling last.pt that every iteration writes (included in the times above)
        start = time.perf_counter()
        runner.save_last()
        saves.append(time.perf_counter() - start)
    result = {
        "steps_per_s": steps / total,
        "collect_s": (total - learn_time[0]) / iterations,
        "learn_s": learn_time[0] / iterations,
        "wall_s": total,
        "cpu_s": cpu,
        "threads": torch.get_num_threads(),
        "last_save_ms": 1e3 * sorted(saves)[len(saves) // 2],
    }
    if keep_running is not None:
        runner.alg.update = update
        with contextlib.redirect_stdout(io.StringIO()):
            while keep_running(result):
                runner.learn(1)
    return result


def _send(message: dict) -> None:
    out = sys.__stdout__  # not sys.stdout, which measure() redirects around rsl-rl's prints
    if out is None:
        raise RuntimeError("the benchmark worker has no standard output to report on")
    out.write(_TAG + json.dumps(message) + "\n")
    out.flush()


def _worker(args: argparse.Namespace) -> None:
    """One measurement in this process, synchronised with the parent over stdin/stdout."""
    apply_threads_argument(args)

    def ready() -> None:
        _send({"ready": True})
        if sys.stdin.readline().strip() != "go":
            sys.exit(0)

    sent = [False]

    def keep_running(result: dict) -> bool:
        if not sent[0]:
            _send({"result": result})
            sent[0] = True
        readable, _, _ = select.select([sys.stdin], [], [], 0)
        return not readable  # "stop", or end of input when the parent has gone

    measure(args.worker, args.num_envs, args.steps_per_env, args.iterations, ready, keep_running, args.device)


def _busy_cpu_s() -> float | None:
    """CPU seconds spent busy on this machine's CPUs so far (``/proc/stat``), None if unknown."""
    try:
        with open("/proc/stat") as f:
            ticks = [int(x) for x in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
    return (sum(ticks) - ticks[3] - ticks[4]) / os.sysconf("SC_CLK_TCK")


def _process_cpu_s(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _tell(proc: subprocess.Popen[str], line: str) -> None:
    assert proc.stdin is not None  # run_processes opens every worker with stdin=PIPE
    proc.stdin.write(line + "\n")
    proc.stdin.flush()


def _read_message(proc: subprocess.Popen[str]) -> dict:
    assert proc.stdout is not None  # run_processes opens every worker with stdout=PIPE
    for line in proc.stdout:
        if line.startswith(_TAG):
            return json.loads(line[len(_TAG) :])
    raise RuntimeError(f"benchmark worker {proc.pid} exited with {proc.wait()} before reporting")


def run_processes(args: argparse.Namespace, method: str, processes: int) -> tuple[list[dict], float | None]:
    """``processes`` workers measuring ``method`` at the same time: their results, and the mean
    number of cores that other processes kept busy meanwhile (None where it cannot be read)."""
    command = [
        sys.executable,
        "-m",
        "marl_crowd",
        "bench",
        "train",
        "--worker",
        method,
        "--num-envs",
        str(args.num_envs),
        "--steps-per-env",
        str(args.steps_per_env),
        "--iterations",
        str(args.iterations),
        "--threads",
        "auto" if args.threads is None else str(args.threads),
        "--device",
        args.device,
    ]
    procs = [
        subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        for _ in range(processes)
    ]
    try:
        for proc in procs:
            if not _read_message(proc).get("ready"):
                raise RuntimeError(f"benchmark worker {proc.pid} did not report ready")
        busy, own = _busy_cpu_s(), [_process_cpu_s(p.pid) for p in procs]
        start, parent = time.perf_counter(), time.process_time()
        for proc in procs:
            _tell(proc, "go")
        results = [_read_message(proc)["result"] for proc in procs]
        wall = time.perf_counter() - start
        busy_end, own_end = _busy_cpu_s(), [_process_cpu_s(p.pid) for p in procs]
        others = None
        spent = [b - a for a, b in zip(own, own_end, strict=True) if a is not None and b is not None]
        if busy is not None and busy_end is not None and len(spent) == len(procs):
            ours = sum(spent) + time.process_time() - parent
            others = max(0.0, (busy_end - busy) - ours) / wall
        for proc in procs:
            _tell(proc, "stop")
        for proc in procs:
            proc.wait(timeout=120)
        return results, others
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def best_of(args: argparse.Namespace, method: str, processes: int) -> tuple[list[dict], float | None]:
    """:func:`run_processes` ``args.repeats`` times; the run whose slowest process was fastest."""
    best: tuple[float, list[dict], float | None] | None = None
    for _ in range(args.repeats):
        results, others = run_processes(args, method, processes)
        score = min(r["steps_per_s"] for r in results)
        if best is None or score > best[0]:
            best = (score, results, others)
    if best is None:
        raise ValueError(f"--repeats must be >= 1, got {args.repeats}")
    return best[1], best[2]


def main(argv: list[str] | None = None) -> None:
    parser = make_parser(__doc__, world_options=False, threads=False)  # workers apply --threads themselves
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--num-envs", type=positive_int, default=512)
    parser.add_argument("--steps-per-env", type=positive_int, default=32)
    parser.add_argument("--iterations", type=positive_int, default=3)
    parser.add_argument(
        "--concurrent",
        type=positive_int,
        default=2,
        metavar="N",
        help="also measure N processes at once (default 2; 1: solo only)",
    )
    parser.add_argument(
        "--repeats",
        type=positive_int,
        default=1,
        help="run each measurement this many times and keep the best (default 1)",
    )
    add_threads_argument(parser)
    parser.add_argument(
        "--device",
        type=available_device,
        default="cpu",
        help="torch device of the worlds and the networks (cpu, cuda...)",
    )
    parser.add_argument("--worker", choices=METHODS, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        _worker(args)
        return

    n = args.concurrent
    budget = "auto (follows the load)" if args.threads is None else f"{args.threads} thread(s)"
    device = torch.cuda.get_device_name(args.device) if torch.device(args.device).type == "cuda" else "CPU"
    print(
        f"torch {torch.__version__}, device {args.device} ({device}), {os.cpu_count()} CPUs, thread budget {budget}; "
        f"{args.num_envs} robots x "
        f"{args.steps_per_env} steps per iteration, {args.iterations} timed iterations (best of {args.repeats}), "
        f"20 SFM pedestrians, single integrator\n"
    )
    rows = []
    for method in args.methods:
        (solo,), solo_others = best_of(args, method, 1)
        row = {"method": method, "solo": solo, "solo_others": solo_others}
        if n > 1:
            row["concurrent"], row["concurrent_others"] = best_of(args, method, n)
        rows.append(row)
        print(f"  {method}: done", file=sys.stderr, flush=True)

    load = lambda x: "?" if x is None else f"{x:.2f}"  # noqa: E731
    if n == 1:
        print(
            "| method | env steps/s (incl. PPO update) | rollout s/it | update s/it | last.pt ms | threads | "
            "other load (cores) |\n|---|---:|---:|---:|---:|---:|---:|"
        )
        for row in rows:
            r = row["solo"]
            print(
                f"| {row['method']} | {r['steps_per_s']:,.0f} | {r['collect_s']:.2f} | {r['learn_s']:.2f} | "
                f"{r['last_save_ms']:.1f} | {r['threads']} | {load(row['solo_others'])} |"
            )
        return
    print(
        f"| method | solo env steps/s | {n} concurrent: env steps/s per process | per process / solo | "
        f"rollout s/it solo, concurrent | update s/it solo, concurrent | threads at end | "
        f"other load (cores) solo, concurrent |\n|---|---:|---:|---:|---:|---:|---:|---:|"
    )
    worst = []
    for row in rows:
        s, cs = row["solo"], row["concurrent"]
        ratios = [c["steps_per_s"] / s["steps_per_s"] for c in cs]
        worst.append(min(ratios))
        mean = lambda key, cs=cs: sum(c[key] for c in cs) / len(cs)  # noqa: E731
        each = " / ".join(f"{c['steps_per_s']:,.0f}" for c in cs)
        shares = " / ".join(f"{r:.0%}" for r in ratios)
        threads = " / ".join(str(c["threads"]) for c in cs)
        print(
            f"| {row['method']} | {s['steps_per_s']:,.0f} | {each} | {shares} | "
            f"{s['collect_s']:.2f}, {mean('collect_s'):.2f} | {s['learn_s']:.2f}, {mean('learn_s'):.2f} | "
            f"{s['threads']}, {threads} | {load(row['solo_others'])}, {load(row['concurrent_others'])} |"
        )
    print(f"\nworst process / solo: {min(worst):.0%} (target >= 40 %)")
