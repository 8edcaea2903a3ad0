"""Ctrl-C during scripts/train.py saves the last finished iteration; --resume and --export go on from checkpoints."""

import glob
import math
import os
import random
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from marl_crowd.policies.actors import load_policy
from marl_crowd.training import checkpoints, read_checkpoint

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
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
]


def event_steps(run_dir: str, tag: str) -> list[list[int]]:
    """The steps logged under ``tag``, one list per TensorBoard event file (one per session), in order."""
    sessions = []
    for path in sorted(glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))):
        events = EventAccumulator(path, purge_orphaned_data=False)  # keep repeated steps visible
        events.Reload()
        sessions.append([event.step for event in events.Scalars(tag)])
    return sessions


def all_scalars_finite(run_dir: str) -> bool:
    events = EventAccumulator(run_dir, purge_orphaned_data=False)
    events.Reload()
    return all(math.isfinite(e.value) for tag in events.Tags()["scalars"] for e in events.Scalars(tag))


def test_ctrl_c_saves_the_last_iteration_and_resume_goes_on(tmp_path, command, capsys):
    run_dir = str(tmp_path / "run")
    wait_for = random.randint(2, 5)
    argv = [
        sys.executable,
        os.path.join(ROOT, "scripts", "train.py"),
        "--run-dir",
        run_dir,
        *TINY,
        "--iterations",
        "1000",
        "--save-interval",
        "1000",
    ]
    # a terminal's foreground process gets SIGINT with its default action, whatever started pytest
    train = subprocess.Popen(
        argv,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        seen = []
        for line in train.stdout:
            seen.append(line)
            if f"Learning iteration {wait_for}/" in line:
                break
        train.send_signal(signal.SIGINT)
        rest, stderr = train.communicate(timeout=60)
    finally:
        train.kill()
    stdout = "".join(seen) + rest
    assert train.returncode == 130, stderr
    assert "Traceback" not in stderr, stderr
    printed = [int(it) for it in re.findall(r"Learning iteration (\d+)/", stdout)]
    last = int(re.search(r"model_(\d+)\.pt", checkpoints(run_dir)[-1]).group(1))
    # the last iteration printed is saved, or the next one, interrupted between its update and its print
    assert printed[-1] <= last <= printed[-1] + 1 and last >= wait_for, (wait_for, printed[-1], last)
    assert read_checkpoint(os.path.join(run_dir, f"model_{last}.pt"))["iter"] == last
    assert load_policy(os.path.join(run_dir, "policy.pt")).metadata["iteration"] == last
    assert stderr.strip().splitlines()[-1] == (
        f"interrupted: saved iteration {last} to {run_dir}/model_{last}.pt and {run_dir}/policy.pt; "
        f"continue with: python scripts/train.py --resume {run_dir}"
    )

    capsys.readouterr()
    command("train").main(["--resume", run_dir, "--iterations", "2"])
    assert f"resuming from {run_dir}/model_{last}.pt (iteration {last})" in capsys.readouterr().out
    assert read_checkpoint(checkpoints(run_dir)[-1])["iter"] == last + 2
    first, resumed = event_steps(run_dir, "Loss/learning_rate")
    assert first == sorted(set(first)) and first[-1] <= last  # what the interrupted session logged, in order
    assert resumed == [last + 1, last + 2]  # the curve goes on, no step logged twice or going back
    assert all_scalars_finite(run_dir)


def test_resume_falls_back_when_the_latest_checkpoint_is_unreadable(tmp_path, command, capsys):
    run_dir = str(tmp_path / "run")
    script = command("train")
    script.main(["--run-dir", run_dir, *TINY, "--iterations", "3", "--save-interval", "1"])
    latest, last = os.path.join(run_dir, "model_2.pt"), os.path.join(run_dir, "last.pt")
    assert read_checkpoint(last)["iter"] == 2
    for path in (latest, last):  # both of iteration 2 cut off, as by a disk failing while they were written
        with open(path, "r+b") as f:
            f.truncate(os.path.getsize(path) // 3)
    capsys.readouterr()
    script.main(["--resume", run_dir, "--iterations", "1"])
    out, err = capsys.readouterr()
    for path in (latest, last):
        assert f"warning: {path} is not a readable training checkpoint: the file is truncated" in err
    assert f"resuming from {run_dir}/model_1.pt (iteration 1)" in out
    assert read_checkpoint(latest)["iter"] == read_checkpoint(last)["iter"] == 2  # redone, the cut-off files replaced

    for path in [*checkpoints(run_dir), last]:
        open(path, "wb").close()
    with pytest.raises(SystemExit) as exit_info:
        script.main(["--resume", run_dir, "--iterations", "1"])
    expected = (
        f"no readable checkpoint in {re.escape(run_dir)}: .*model_2.pt is not a readable training "
        "checkpoint: the file is empty"
    )
    assert exit_info.value.code == 2 and re.search(expected, capsys.readouterr().err)


def test_export_any_checkpoint_without_training(tmp_path, command, capsys):
    run_dir = str(tmp_path / "run")
    script = command("train")
    script.main(["--run-dir", run_dir, *TINY, "--iterations", "2", "--save-interval", "1"])
    default = os.path.join(run_dir, "policy.pt")
    trained = Path(default).read_bytes()
    with pytest.raises(SystemExit) as exit_info:
        script.main(["--export", run_dir])
    expected = f"{re.escape(default)} exists; pass --overwrite"
    assert exit_info.value.code == 2 and re.search(expected, capsys.readouterr().err)
    assert Path(default).read_bytes() == trained  # untouched

    output = str(tmp_path / "first.pt")
    run_files = sorted(os.listdir(run_dir))
    capsys.readouterr()
    assert script.main(["--export", run_dir, "--checkpoint", "model_0.pt", "--output", output]) == output
    assert capsys.readouterr().out == f"exported {run_dir}/model_0.pt (iteration 0) to {output}\n"  # that alone
    policy = load_policy(output)
    assert policy.metadata["iteration"] == 0
    actor = read_checkpoint(os.path.join(run_dir, "model_0.pt"))["actor_state_dict"]
    for name, value in policy.actor.state_dict().items():
        torch.testing.assert_close(value, actor[name])
    assert sorted(os.listdir(run_dir)) == run_files  # nothing written to the run

    script.main(["--export", run_dir, "--overwrite"])  # the latest checkpoint, over the run's policy.pt
    assert load_policy(default).metadata["iteration"] == 1
    with pytest.raises(SystemExit) as exit_info:
        script.main(["--export", run_dir, "--checkpoint", "model_7.pt", "--output", str(tmp_path / "seventh.pt")])
    assert exit_info.value.code == 2 and re.search("no training checkpoint at .*model_7.pt", capsys.readouterr().err)
    with pytest.raises(SystemExit):  # argparse: --checkpoint only goes with --export
        script.main(["--run-dir", str(tmp_path / "other"), "--checkpoint", "model_0.pt"])
