"""End-to-end training throughput: environment steps per second including PPO updates.

For each method, builds the rsl-rl runner on ``--num-envs`` robots, runs one warm-up iteration
(numba compilation, allocator) and then ``--iterations`` timed ones.

    python scripts/bench_train.py --num-envs 1024 --iterations 5
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time

import torch

from marl_crowd.training import METHODS, TrainConfig, make_runner


def measure(method: str, num_envs: int, steps_per_env: int, iterations: int) -> dict[str, float]:
    cfg = TrainConfig(method=method, num_envs=num_envs, steps_per_env=steps_per_env)
    with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints the model architectures
        runner, _ = make_runner(cfg)
        runner.learn(1)
    update, learn_time = runner.alg.update, [0.0]

    def timed_update():
        start = time.perf_counter()
        result = update()
        learn_time[0] += time.perf_counter() - start
        return result

    runner.alg.update = timed_update
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        runner.learn(iterations)
    total = time.perf_counter() - start
    steps = iterations * steps_per_env * num_envs
    return {"steps_per_s": steps / total, "collect_s": (total - learn_time[0]) / iterations,
            "learn_s": learn_time[0] / iterations}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--num-envs", type=int, default=1024)
    parser.add_argument("--steps-per-env", type=int, default=32)
    parser.add_argument("--iterations", type=int, default=5)
    args = parser.parse_args(argv)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.num_envs} robots x "
          f"{args.steps_per_env} steps per iteration, 20 SFM pedestrians, single integrator\n")
    print("| method | env steps/s (incl. PPO update) | rollout s/it | update s/it |\n|---|---:|---:|---:|")
    for method in args.methods:
        r = measure(method, args.num_envs, args.steps_per_env, args.iterations)
        print(f"| {method} | {r['steps_per_s']:,.0f} | {r['collect_s']:.2f} | {r['learn_s']:.2f} |")


if __name__ == "__main__":
    main()
