"""A run folder in use, killed, or on a full disk: scripts/train.py loses nothing and clobbers nothing.

Real ``scripts/train.py`` processes on tiny configs (seconds each): a second process refused while
one trains in the folder, a ``kill -9`` at a random moment, a disk that fills up; and each mistake
on the command line as one ``error:`` line.
"""

import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numba
import pytest
import torch
from rsl_rl.utils import resolve_nn_activation

from marl_crowd.kernel_compiles import kernel_compiles
from marl_crowd.locks import FileLock
from marl_crowd.training import (
    ACTIVATIONS,
    LAST_CHECKPOINT,
    RUN_LOCK,
    TrainConfig,
    latest_readable_checkpoint,
    make_runner,
    read_checkpoint,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRAIN = os.path.join(ROOT, "scripts", "train.py")
TINY = [
    "--method",
    "ppo",
    "--num-envs",
    "16",
    "--steps-per-env",
    "8",
    "--num-pedestrians",
    "4",
    "--hidden-dims",
    "32",
    "--num-learning-epochs",
    "2",
    "--num-mini-batches",
    "2",
    "--threads",
    "1",
]
ITERATION = re.compile(r"Learning iteration (\d+)/")


def start_training(run_dir: str, *flags: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, TRAIN, "--run-dir", run_dir, *TINY, *flags],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def read_until_iteration(process: subprocess.Popen, iteration: int) -> list[int]:
    """The iterations ``process`` has reported, once it reports ``iteration``."""
    seen = []
    for line in process.stdout:
        match = ITERATION.search(line)
        if match:
            seen.append(int(match.group(1)))
            if seen[-1] >= iteration:
                return seen
    raise AssertionError(f"training ended before iteration {iteration}: {process.stderr.read()}")


def error_lines(err: str) -> list[str]:
    """The ``prog: error: message`` lines of ``err``, as their messages (prog is ``__main__.py`` in pytest)."""
    assert "Traceback" not in err, err
    return [line.split("error: ", 1)[1] for line in err.splitlines() if "error:" in line]


def test_a_second_process_is_refused_while_one_trains_in_the_run_folder(tmp_path, command, capsys):
    run_dir = str(tmp_path / "run")
    first = start_training(run_dir, "--iterations", "100000", "--save-interval", "100000")
    try:
        read_until_iteration(first, 1)
        assert Path(os.path.join(run_dir, RUN_LOCK)).read_text() == str(first.pid)
        files = {name: os.path.getmtime(os.path.join(run_dir, name)) for name in ("config.json", "model_0.pt")}
        script = command("train")
        for argv in (["--resume", run_dir, "--iterations", "1"], ["--run-dir", run_dir, *TINY, "--overwrite"]):
            with pytest.raises(SystemExit) as exit_info:
                script.main(argv)
            lines = error_lines(capsys.readouterr().err)
            assert exit_info.value.code == 2 and lines == [
                f"process {first.pid} is training in {run_dir} (lock {run_dir}/{RUN_LOCK}); wait "
                "for it to end or stop it"
            ], lines
        assert first.poll() is None  # still training, its folder untouched
        assert {name: os.path.getmtime(os.path.join(run_dir, name)) for name in files} == files
    finally:
        first.kill()
        first.communicate()


def test_kill_9_at_a_random_moment_loses_at_most_the_iteration_in_progress(tmp_path, command, capsys):
    run_dir = str(tmp_path / "run")
    train = start_training(run_dir, "--iterations", "100000", "--save-interval", "100000")
    try:
        printed = read_until_iteration(train, random.randint(2, 6))
        time.sleep(random.uniform(0.0, 0.1))  # anywhere in the next iterations: rollout, update, a save
        train.send_signal(signal.SIGKILL)
        rest, _ = train.communicate(timeout=60)
        # the reader lags the process (the sleep, the scheduler): what it printed before it died counts
        printed += [int(match.group(1)) for match in ITERATION.finditer(rest)]
    finally:
        train.kill()
    assert train.returncode == -signal.SIGKILL
    assert [name for name in os.listdir(run_dir) if name.startswith("model_")] == ["model_0.pt"]  # the only save
    # what the killed process left: its lock file (free: the kernel dropped the lock) and, had it been
    # writing a checkpoint, its temporary; a live process's temporary is not touched
    stale, live = (os.path.join(run_dir, f"model_99999.pt.tmp{pid}") for pid in (train.pid, os.getppid()))
    for path in (stale, live):
        open(path, "wb").close()
    leftovers = sorted(name for name in os.listdir(run_dir) if name.endswith(f".tmp{train.pid}"))  # ours, and its own
    checkpoint, _ = latest_readable_checkpoint(run_dir)
    kept = read_checkpoint(checkpoint)
    assert checkpoint == os.path.join(run_dir, LAST_CHECKPOINT)
    # last.pt is written before the iteration's line is printed: reported means kept, and the
    # iteration after the last line may be kept too (killed between its save and its print)
    assert printed[-1] <= kept["iter"] <= printed[-1] + 1

    # the same run, not killed, after that iteration: last.pt is its state exactly
    reference = str(tmp_path / "reference")
    script = command("train")
    script.main(["--run-dir", reference, *TINY, "--iterations", str(kept["iter"] + 1), "--save-interval", "100000"])
    expected = read_checkpoint(os.path.join(reference, f"model_{kept['iter']}.pt"))
    for key in ("actor_state_dict", "critic_state_dict"):
        torch.testing.assert_close(kept[key], expected[key], rtol=0, atol=0)
    torch.testing.assert_close(
        kept["optimizer_state_dict"]["state"], expected["optimizer_state_dict"]["state"], rtol=0, atol=0
    )

    capsys.readouterr()
    script.main(["--resume", run_dir, "--iterations", "1"])
    out, err = capsys.readouterr()
    assert f"resuming from {checkpoint} (iteration {kept['iter']}) for 1 more iteration;" in out
    assert f"removed {len(leftovers)} temporary file(s) a killed process left: {', '.join(leftovers)}" in err
    assert not os.path.exists(stale) and os.path.exists(live)
    assert read_checkpoint(os.path.join(run_dir, f"model_{kept['iter'] + 1}.pt"))["iter"] == kept["iter"] + 1
    assert not os.path.exists(os.path.join(run_dir, RUN_LOCK))  # released at the end
    assert (
        json.loads(Path(os.path.join(run_dir, "config.json")).read_text())["iterations"] == kept["iter"] + 2
    )  # the new total


@pytest.fixture
def small_disk(tmp_path):
    """A 64 KiB tmpfs: room for a run's config and one checkpoint, not two."""
    folder = tmp_path / "disk"
    folder.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(folder)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs to fill up (needs root): {mounted.stderr.decode().strip()}")
    try:
        yield str(folder)
    finally:
        subprocess.run(["umount", str(folder)], check=True)


def test_a_full_disk_stops_training_with_one_line(small_disk):
    run_dir = os.path.join(small_disk, "run")
    train = start_training(run_dir, "--iterations", "50", "--save-interval", "1")
    _, err = train.communicate(timeout=120)
    assert train.returncode == 1
    lines = error_lines(err)
    assert len(lines) == 1 and re.fullmatch(
        rf"could not write {re.escape(run_dir)}/\S+\.pt: No space left on device", lines[0]
    ), err
    assert not [name for name in os.listdir(run_dir) if ".tmp" in name or name == RUN_LOCK]  # nothing half-written
    for name in os.listdir(run_dir):
        if name.endswith(".pt"):
            read_checkpoint(os.path.join(run_dir, name))  # what was written reads


def test_resume_goes_on_to_the_runs_own_total_unless_told(tmp_path, command, capsys):
    run_dir = str(tmp_path / "run")
    script = command("train")
    script.main(["--run-dir", run_dir, *TINY, "--iterations", "4", "--save-interval", "1"])
    for name in ("model_3.pt", "model_2.pt", LAST_CHECKPOINT):  # as if stopped after iteration 1
        os.remove(os.path.join(run_dir, name))
    capsys.readouterr()
    script.main(["--resume", run_dir])
    out = capsys.readouterr().out
    assert (
        f"resuming from {run_dir}/model_1.pt (iteration 1) on to the run's total of 4 iterations "
        "(--iterations N trains N more instead)"
    ) in out
    assert "iterations 2..3" in out and read_checkpoint(os.path.join(run_dir, LAST_CHECKPOINT))["iter"] == 3

    with pytest.raises(SystemExit) as exit_info:
        script.main(["--resume", run_dir])
    assert exit_info.value.code == 2 and error_lines(capsys.readouterr().err) == [
        f"{run_dir} has finished its 4 iterations (0..3); pass --iterations N to train N more"
    ]


@pytest.mark.parametrize(
    "case",
    [
        "activation",
        "hidden_dims",
        "run_dir_under_a_file",
        "output_a_folder",
        "corrupt_config",
        "foreign_config",
        "resume_missing",
    ],
)
def test_each_command_line_mistake_is_one_error_line(case, tmp_path, command, capsys):
    a_file, bad_run, run_dir = tmp_path / "a_file", tmp_path / "bad_run", str(tmp_path / "run")
    a_file.write_text("not a folder")
    bad_run.mkdir()
    bad_config = re.escape(str(bad_run / "config.json"))
    argv, expected = {
        "activation": (
            ["--run-dir", run_dir, "--activation", "bogus"],
            r"argument --activation: invalid choice: 'bogus' \(choose from 'elu', ",
        ),
        "hidden_dims": (
            ["--run-dir", run_dir, "--hidden-dims", "64", "0"],
            r"TrainConfig.hidden_dims must be one or more layer widths >= 1 .*, got \(64, 0\)",
        ),
        "run_dir_under_a_file": (
            ["--run-dir", str(a_file / "run")],
            f"{re.escape(str(a_file / 'run'))}: cannot create the run directory: Not a directory",
        ),
        "output_a_folder": (
            ["--export", str(tmp_path / "real"), "--output", str(tmp_path)],
            f"--output {re.escape(str(tmp_path))} is a folder; name the policy file",
        ),
        "corrupt_config": (["--resume", str(bad_run)], f"{bad_config} is not a readable run config: Expecting"),
        "foreign_config": (
            ["--resume", str(bad_run)],
            f"{bad_config} is not a readable run config: .*unexpected keyword argument 'methods'",
        ),
        "resume_missing": (["--resume", str(tmp_path / "nowhere")], f"no run directory {re.escape(str(tmp_path))}"),
    }[case]
    (bad_run / "config.json").write_text('{"methods": "ppo"}' if case == "foreign_config" else '{"method": "ppo", ')
    if case == "output_a_folder":  # a real run, so that only --output is wrong
        command("train").main(["--run-dir", str(tmp_path / "real"), *TINY, "--iterations", "1"])
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        command("train").main([*argv, "--threads", "1"])
    out, err = capsys.readouterr()
    lines = error_lines(err)
    assert exit_info.value.code == 2 and len(lines) == 1 and re.match(expected, lines[0]), lines
    assert "Learning iteration" not in out and "Actor Model" not in out  # refused before building anything
    assert not os.path.exists(run_dir) and not os.path.exists(tmp_path / "policy.pt")


def test_plot_training_on_a_missing_run_is_one_line(tmp_path, command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        command("plot_training").main([str(tmp_path / "nowhere"), "--out", str(tmp_path / "curves.png")])
    assert exit_info.value.code == 2
    assert error_lines(capsys.readouterr().err) == [f"no run directory {tmp_path}/nowhere"]
    assert not os.path.exists(tmp_path / "curves.png")


@pytest.mark.parametrize(
    "field, value, allowed",
    [
        ("hidden_dims", (0,), "one or more layer widths >= 1"),
        ("hidden_dims", (), "one or more layer widths >= 1"),
        ("hidden_dims", (64, -1), "one or more layer widths >= 1"),
        ("activation", "bogus", "one of ('elu', "),
        ("activation", "ELU", "one of ('elu', "),
    ],
)
def test_train_config_refuses_impossible_networks(field, value, allowed):
    with pytest.raises(ValueError, match=re.escape(f"TrainConfig.{field} must be {allowed}")):
        TrainConfig(**{field: value})


def test_every_allowed_activation_is_one_rsl_rl_builds():
    for name in ACTIVATIONS:
        assert isinstance(resolve_nn_activation(name), torch.nn.Module)
    with pytest.raises(ValueError):
        resolve_nn_activation("bogus")


def test_compiling_kernels_is_announced_and_kept_out_of_the_iteration_times(tmp_path, monkeypatch, capsys):
    from rsl_rl.utils.logger import Logger

    runner, _ = make_runner(
        TrainConfig(method="ppo", num_envs=16, steps_per_env=4, num_mini_batches=1, hidden_dims=(16,)),
        log_dir=str(tmp_path),
    )
    compiles = kernel_compiles()
    monkeypatch.setattr(compiles, "announce", True)
    update = runner.alg.update
    fresh_kernel = numba.njit(lambda x: x * 2.0 + 1.0)  # not cached anywhere: compiles on its first call

    def update_compiling_once():
        if not fresh_kernel.signatures:
            fresh_kernel(1.0)
        return update()

    monkeypatch.setattr(runner.alg, "update", update_compiling_once)
    given, reported = [], []
    run_log, base_log = type(runner.logger).log, Logger.log
    monkeypatch.setattr(type(runner.logger), "log", lambda self, **kw: given.append(kw) or run_log(self, **kw))
    monkeypatch.setattr(Logger, "log", lambda self, **kw: reported.append(kw) or base_log(self, **kw))
    started = time.time()
    runner.learn(2)
    out = capsys.readouterr().out
    compiled = compiles.seconds(started, time.time())
    assert compiled > 0
    assert out.count("compiling kernels (first run only: numba caches them) ...") == 1
    assert re.search(r"compiled kernels for \d+\.\d s in iteration 0 \(not counted", out)
    # the compilation happened in iteration 0's update: its learning time is what is left without it
    assert reported[0]["learn_time"] == pytest.approx(given[0]["learn_time"] - compiled, abs=1e-3)
    assert reported[0]["collect_time"] == given[0]["collect_time"]
    assert reported[1]["learn_time"] == given[1]["learn_time"]
    assert runner.logger.tot_time == pytest.approx(sum(r["collect_time"] + r["learn_time"] for r in reported))


def test_a_lock_left_by_a_killed_process_is_taken_over(tmp_path):
    path = str(tmp_path / "some.lock")
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from marl_crowd.locks import FileLock; "
            f"FileLock({path!r}).acquire(); print('locked', flush=True); time.sleep(600)",
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert holder.stdout.readline() == "locked\n"
        assert FileLock(path).acquire() == holder.pid
    finally:
        holder.kill()
        holder.wait()
    lock = FileLock(path)
    assert os.path.exists(path) and lock.acquire() is None  # the file is left, the lock went with the process
    assert Path(path).read_text() == str(os.getpid()) and FileLock(path).acquire() == os.getpid()
    lock.release()
    assert not os.path.exists(path)
