"""The process thread budget (marl_crowd.threads) and the numba launch cap (marl_crowd.safety.qp._parallel)."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numba
import numpy as np
import pytest
import torch

from marl_crowd import threads
from marl_crowd.safety.qp import _parallel

CPUS = os.cpu_count() or 1


@numba.njit(parallel=True)
def _threads_seen(out, chunks):
    """Row c: numba's thread count and the id of the thread that ran chunk c."""
    for c in numba.prange(chunks):
        out[c, 0] = numba.get_num_threads()
        out[c, 1] = numba.get_thread_id()


def _launch_seen(batch: int) -> np.ndarray:
    """(chunks, 2) what the chunks of a kernel launched through ``_parallel.launch`` saw."""
    out = np.full((max(batch, 1), 2), -1, dtype=np.int64)
    _parallel.launch(_threads_seen, batch, out)
    return out[out[:, 0] >= 0]


@pytest.fixture(autouse=True)
def restore_budget():
    budget, torch_threads, numba_threads = threads.thread_budget(), torch.get_num_threads(), numba.get_num_threads()
    yield
    threads.apply_threads(budget)
    torch.set_num_threads(torch_threads)
    numba.set_num_threads(numba_threads)


@pytest.mark.parametrize("budget", sorted({1, CPUS}))
def test_budget_sets_torch_and_caps_numba_kernels(budget):
    threads.set_thread_budget(budget)
    assert torch.get_num_threads() == budget
    assert threads.thread_budget() == budget
    assert numba.get_num_threads() <= budget
    seen = _launch_seen(4 * _parallel.PARALLEL_MIN_BATCH)
    assert 1 <= len(seen) <= budget
    assert seen[:, 0].max() <= torch.get_num_threads()
    assert seen[:, 1].max() < budget


def test_numba_kernels_never_exceed_torch_count():
    """The cap lives in safety: torch.set_num_threads alone bounds the kernels, and numba's own
    (thread-local) count comes back after the launch."""
    before = numba.get_num_threads()
    torch.set_num_threads(1)
    seen = _launch_seen(4 * _parallel.PARALLEL_MIN_BATCH)
    assert len(seen) == 1 and seen[0, 0] == 1 and seen[0, 1] == 0
    assert numba.get_num_threads() == before
    assert _parallel.kernel_threads(4 * _parallel.PARALLEL_MIN_BATCH) == 1


def test_small_batches_run_on_the_calling_thread():
    threads.set_thread_budget(CPUS)
    with _parallel.numba_threads(3, min_batch=64) as used:
        assert used == 1 and numba.get_num_threads() == 1
    with _parallel.numba_threads(64, min_batch=64) as used:
        assert used == min(CPUS, numba.config.NUMBA_NUM_THREADS) == numba.get_num_threads()
    assert _parallel.kernel_threads(10) == 1
    assert len(_launch_seen(10)) == 1


def test_pedestrian_kernels_follow_the_budget(monkeypatch):
    """SFM and ORCA launch their parallel kernels under the same cap."""
    from marl_crowd.policies.pedestrians import _orca_kernels, sfm

    used = []
    real = _parallel.numba_threads

    def spy(batch, min_batch=_parallel.PARALLEL_MIN_BATCH):
        used.append(_parallel.kernel_threads(batch, min_batch))
        return real(batch, min_batch)

    monkeypatch.setattr(sfm, "numba_threads", spy)
    monkeypatch.setattr(_orca_kernels, "numba_threads", spy)
    threads.set_thread_budget(1)
    import marl_crowd

    for pedestrians in ("sfm", "orca"):
        world = marl_crowd.make_world(128, seed=0, pedestrian_policy=pedestrians)
        world.reset()
        world.step(torch.zeros(128, world.config.num_robots, 2))
    assert used and max(used) == 1


@pytest.mark.parametrize("bad", [0, -1, CPUS + 1, 1.5, "2", None, True])
def test_bad_budgets_raise(bad):
    with pytest.raises(ValueError, match=rf"threads must be an integer from 1 to {CPUS}"):
        threads.set_thread_budget(bad)


def test_threads_argument():
    parser = argparse.ArgumentParser()
    threads.add_threads_argument(parser)
    assert parser.parse_args(["--threads", "1"]).threads == 1
    assert parser.parse_args(["--threads", "auto"]).threads is None
    for bad in ("0", str(CPUS + 1), "two"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--threads", bad])
    threads.apply_threads_argument(parser.parse_args(["--threads", "1"]))
    assert torch.get_num_threads() == 1 and threads.thread_budget() == 1
    threads.apply_threads_argument(parser.parse_args(["--threads", "auto"]))
    assert threads.thread_budget() is None


def test_threads_argument_default_is_the_environment(monkeypatch):
    monkeypatch.setenv(threads.ENV_VAR, "1")
    parser = argparse.ArgumentParser()
    threads.add_threads_argument(parser)
    assert parser.parse_args([]).threads == 1
    monkeypatch.delenv(threads.ENV_VAR)
    parser = argparse.ArgumentParser()
    threads.add_threads_argument(parser)
    assert parser.parse_args([]).threads is None


def test_load_following_steps():
    step = threads.next_thread_count
    assert step(2, 2, 2.0) == 2  # idle machine: all cores
    assert step(2, 2, 1.6) == 2  # less than half a core taken
    assert step(2, 2, 1.0) == 1  # another run holds a core
    assert step(2, 2, 0.1) == 1  # never below one
    assert step(1, 2, 1.3) == 1  # not yet three quarters of a core free
    assert step(1, 2, 1.9) == 2
    assert step(1, 1, 2.0) == 1  # never above the ceiling


def test_torch_count_set_by_hand_ends_load_following():
    threads.follow_load()
    if threads.thread_budget() is not None:
        pytest.skip("load following unavailable here (no /proc/stat or a single CPU)")
    torch.set_num_threads(max(1, torch.get_num_threads() - 1) if CPUS > 1 else 1)
    threads._follower._next = 0.0
    threads._follower.tick()
    assert threads.thread_budget() == torch.get_num_threads()
    assert _parallel.before_launch is None


def _run(code: str, value: str | None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop(threads.ENV_VAR, None)
    if value is not None:
        env[threads.ENV_VAR] = value
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)


def test_environment_variable_sets_the_budget_when_applied():
    code = (
        "import marl_crowd, numba, torch; from marl_crowd import threads; threads.apply_environment(); "
        "print(torch.get_num_threads(), threads.thread_budget(), numba.get_num_threads())"
    )
    result = _run(code, "1")
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["1", "1", "1"]
    result = _run(code, "auto")
    assert result.returncode == 0, result.stderr
    assert result.stdout.split()[1] == ("None" if CPUS > 1 else "1")


def test_importing_marl_crowd_has_no_side_effects():
    # a library import leaves the program's thread count, starts no thread (numba's pool, torch's, a
    # load follower) and ignores MARL_CROWD_THREADS, which only commands read
    code = (
        "import json, os, threading, torch\n"
        "torch.set_num_threads(1)\n"
        "tasks = lambda: len(os.listdir('/proc/self/task')) if os.path.isdir('/proc/self/task') else None\n"
        "before = tasks()\n"
        "import marl_crowd, marl_crowd.cli, marl_crowd.policies, marl_crowd.safety, marl_crowd.threads\n"
        "print(json.dumps([torch.get_num_threads(), [t.name for t in threading.enumerate()], before, tasks()]))\n"
    )
    for value in (None, "2", "auto", "bad"):
        result = _run(code, value)
        assert result.returncode == 0, result.stderr
        torch_threads, python_threads, tasks_before, tasks_after = json.loads(result.stdout)
        assert torch_threads == 1 and python_threads == ["MainThread"] and tasks_after == tasks_before, value


def test_bad_environment_variable_is_refused_by_name_when_applied():
    # the import and a world ignore the variable; applying it (as a command does) names it
    code = (
        "import marl_crowd\nmarl_crowd.make_world(1, num_pedestrians=2)\nprint('built')\n"
        "try:\n    marl_crowd.threads.apply_environment()\nexcept ValueError as error:\n    print(error)\n"
    )
    for value in ("0", "many", str(CPUS + 1)):
        result = _run(code, value)
        assert result.returncode == 0, result.stderr
        built, refused = result.stdout.splitlines()
        assert built == "built"
        assert refused == (
            f"{threads.ENV_VAR} must be an integer from 1 to {CPUS} (the CPU count) or 'auto', got {value!r}"
        )


def test_bad_environment_variable_is_one_error_line_of_a_script(monkeypatch):
    env = {**os.environ, threads.ENV_VAR: "abc"}
    script = os.path.join(os.path.dirname(__file__), "..", "scripts", "rollout.py")
    result = subprocess.run(
        [sys.executable, script, "--episodes", "1"], env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 2 and result.stdout == ""
    error, hint = result.stderr.splitlines()
    assert error.startswith("rollout.py: error: ") and f"{threads.ENV_VAR} must be an integer from 1" in error
    assert "or 'auto', got 'abc'" in error and hint.startswith("(see rollout.py --help")
    # --threads on the command line overrides the variable
    monkeypatch.setenv(threads.ENV_VAR, "abc")
    parser = argparse.ArgumentParser()
    threads.add_threads_argument(parser)
    assert parser.parse_args(["--threads", "1"]).threads == 1
