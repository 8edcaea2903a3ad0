"""One rank of tests/test_distributed.py's torchrun launch: tiny trainings, this rank's state to a file.

    torchrun --standalone --nproc_per_node 2 tests/distributed_worker.py OUT_DIR TRAIN_FLAGS...

In order: ``marl-crowd train TRAIN_FLAGS`` makes a run of 3 iterations in ``OUT_DIR/run`` and
resumes it for 2 more; ``make_runner`` trains the run's config for 3 iterations as the run did
(worlds seeded ``seed + rank``), then with every rank seeded ``seed`` (the same worlds and noise
on each rank). ``OUT_DIR/rank<r>.pt`` holds the state after each of these.
"""

import contextlib
import io
import os
import sys

import torch

import marl_crowd.training as training
from marl_crowd.commands import train as script
from marl_crowd.distributed import current_launch


def state(runner: training.CrowdRunner, env: training.CrowdVecEnv) -> dict:
    return {
        **runner.alg.save(),
        "learning_rate": runner.alg.learning_rate,
        "iter": runner.current_learning_iteration,
        "num_envs": env.num_envs,
        "threads": torch.get_num_threads(),
    }


def main() -> None:
    out_dir, flags = sys.argv[1], sys.argv[2:]
    made = []
    make_runner = training.make_runner

    def recording(*args, **kwargs):
        made.append(make_runner(*args, **kwargs))
        return made[-1]

    training.make_runner = recording  # the script's runners, to read their state after main()
    run_dir = os.path.join(out_dir, "run")
    script.main(["--run-dir", run_dir, *flags, "--iterations", "3", "--save-interval", "1"])
    script.main(["--resume", run_dir, "--iterations", "2"])
    results = {"resumed": state(*made[-1]), "pid": os.getpid()}
    training.make_runner = make_runner

    cfg = training.load_config(run_dir)
    with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints the models and each iteration
        runner, env = training.make_runner(cfg)
        first_observations = env.get_observations()["policy"].clone()
        runner.learn(3)
        results["ranks"] = {**state(runner, env), "first_observations": first_observations}
        training.rank_seed = lambda seed, rank: seed
        runner, env = training.make_runner(cfg)
        runner.learn(3)
        results["same_seed"] = state(runner, env)
    torch.save(results, os.path.join(out_dir, f"rank{current_launch().rank}.pt"))


if __name__ == "__main__":
    main()
