"""What evaluate.py leaves on disk when things go wrong: a full disk leaves no file (and a rerun
then works), Ctrl-C leaves files that say they are partial, and metrics.json is strict JSON."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from marl_crowd.evaluation import RESULT_FILES, format_markdown

ROOT = pathlib.Path(__file__).resolve().parents[1]
EVALUATE = [sys.executable, str(ROOT / "scripts" / "evaluate.py")]
SMALL = ["--seeds", "1", "--episodes", "4", "--num-pedestrians", "3", "--max-steps", "20", "--threads", "1"]


def refuse_constant(token):
    raise ValueError(f"not strict JSON: {token}")


def read_strict_json(path):
    return json.loads(pathlib.Path(path).read_text(), parse_constant=refuse_constant)


def run_evaluate(args, cwd):
    env = {**os.environ, "MARL_CROWD_THREADS": "1"}
    return subprocess.run([*EVALUATE, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120)


@pytest.fixture
def small_disk(tmp_path):
    """A 64 KiB tmpfs (we mount it for real; skipped where mounting is not allowed)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount)], capture_output=True, text=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=True)


def fill(folder):
    """Fill the file system of ``folder`` to the last byte; returns the filler file."""
    filler = folder / "filler"
    with open(filler, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError:
            pass
    return filler


def test_a_full_disk_fails_with_one_line_leaves_nothing_and_a_rerun_works(small_disk, tmp_path):
    out = small_disk / "eval"
    filler = fill(small_disk)
    failed = run_evaluate(["goal_seeking", *SMALL, "--out-dir", str(out)], tmp_path)
    assert failed.returncode == 1, failed.stderr
    errors = [line for line in failed.stderr.splitlines() if "error" in line]
    assert "Traceback" not in failed.stderr and len(errors) == 1, failed.stderr
    assert "No space left on device" in errors[0] and str(out) in errors[0]
    assert "| goal_seeking |" in failed.stdout  # the table is still printed
    assert not out.exists() and sorted(os.listdir(small_disk)) == ["filler"]  # no 0-byte, partial or temporary file

    filler.unlink()
    again = run_evaluate(["goal_seeking", *SMALL, "--out-dir", str(out)], tmp_path)  # no --overwrite needed
    assert again.returncode == 0, again.stderr
    assert sorted(os.listdir(out)) == sorted(RESULT_FILES)
    assert read_strict_json(out / "metrics.json")["partial"] is False


def test_ctrl_c_mid_run_writes_files_that_say_they_are_partial(tmp_path):
    out = tmp_path / "eval"
    env = {**os.environ, "MARL_CROWD_THREADS": "1"}
    # long enough that cbf_qp is still running when it gets the SIGINT; goal_seeking finishes first
    # a terminal's foreground process gets SIGINT with its default action, whatever started pytest (a
    # background job of a shell ignores it, and the child would inherit that)
    process = subprocess.Popen(
        [
            *EVALUATE,
            "goal_seeking",
            "cbf_qp",
            "cvar_bf_qp",
            "--seeds",
            "10",
            "--episodes",
            "50",
            "--threads",
            "1",
            "--out-dir",
            str(out),
        ],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    seen, deadline = b"", time.monotonic() + 120
    while b"cbf_qp (10 runs" not in seen:  # its progress bar: goal_seeking is done, cbf_qp has begun
        chunk = os.read(process.stderr.fileno(), 4096)
        assert chunk and time.monotonic() < deadline, seen.decode()
        seen += chunk
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=60)
    stderr = (seen + stderr).decode()
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted by Ctrl-C; finished controllers: goal_seeking" in stderr

    markdown = (out / "metrics.md").read_text().splitlines()
    assert markdown[0].startswith("PARTIAL RESULTS: cbf_qp, cvar_bf_qp did not finish (interrupted by Ctrl-C)")
    rows = [line.split(" |")[0] for line in markdown if line.startswith("| ")]
    assert rows == ["| controller", "| goal_seeking"]
    csv_lines = (out / "metrics.csv").read_text().splitlines()
    assert csv_lines[0] == f"# {markdown[0]}"
    assert len(csv_lines) == 2 + 10 and all(line.startswith("goal_seeking,") for line in csv_lines[2:])
    saved = read_strict_json(out / "metrics.json")
    assert saved["partial"] is True and saved["unfinished"] == ["cbf_qp", "cvar_bf_qp"]
    assert saved["reason"] == "interrupted by Ctrl-C"
    assert [result["controller"] for result in saved["results"]] == ["goal_seeking"]
    assert "(partial)" in stdout.decode()


def test_metrics_json_is_strict_and_reads_back_without_pedestrians(command, tmp_path, capsys):
    out = tmp_path / "eval"
    results = command("evaluate").main(
        ["goal_seeking", "cbf_qp", *SMALL, "--num-pedestrians", "0", "--out-dir", str(out)]
    )
    assert results[0]["summary"]["min_dist"]["runs"] == 0  # undefined without pedestrians
    saved = read_strict_json(out / "metrics.json")  # no bare NaN token
    assert saved["partial"] is False and saved["unfinished"] == [] and saved["reason"] is None
    undefined = {"mean": None, "std": None, "ci_low": None, "ci_high": None, "runs": 0}
    assert saved["results"][0]["summary"]["min_dist"] == undefined
    assert saved["results"][0]["runs"][0]["min_dist"] is None
    # what was written reads back into the same table (null where the run held NaN)
    assert format_markdown(saved["results"]) == format_markdown(results) == (out / "metrics.md").read_text()


def test_the_table_names_the_reward_of_avg_return(command, tmp_path, capsys):
    script = command("evaluate")
    text = script.main(["goal_seeking", *SMALL, "--out-dir", str(tmp_path / "text")])
    code = script.main(["goal_seeking", *SMALL, "--reward-set", "paper_code", "--out-dir", str(tmp_path / "code")])
    assert text[0]["reward"] == "paper_text" and code[0]["reward"] == "paper_code"
    # the same episodes, rewarded on two scales (the code's is about a tenth of the text's)
    assert text[0]["summary"]["success_rate"] == code[0]["summary"]["success_rate"]
    assert text[0]["summary"]["avg_return"]["mean"] != code[0]["summary"]["avg_return"]["mean"]
    assert "Avg. Ret. (reward paper_text)" in (tmp_path / "text" / "metrics.md").read_text()
    assert "Avg. Ret. (reward paper_code)" in (tmp_path / "code" / "metrics.md").read_text()
    assert "Avg. Ret. (reward per row)" in format_markdown([*text, *code])
    assert (tmp_path / "code" / "metrics.csv").read_text().splitlines()[1].endswith(",paper_code")


def test_a_controller_failing_midway_leaves_the_finished_ones_marked_partial(command, tmp_path, capsys, monkeypatch):
    script = command("evaluate")
    real = script.evaluate

    def evaluate(name, **kwargs):
        if name == "cbf_qp":
            raise RuntimeError("solver gave up\non step 3")  # a message of two lines
        return real(name, **kwargs)

    monkeypatch.setattr(script, "evaluate", evaluate)
    out = tmp_path / "eval"
    with pytest.raises(RuntimeError, match="solver gave up"):  # a bug keeps its traceback
        script.main(["goal_seeking", "cbf_qp", *SMALL, "--out-dir", str(out)])
    saved = read_strict_json(out / "metrics.json")
    assert saved["partial"] is True and saved["unfinished"] == ["cbf_qp"]
    assert saved["reason"] == "cbf_qp failed: RuntimeError: solver gave up on step 3"
    first = (out / "metrics.md").read_text().splitlines()[0]
    assert (
        first == "PARTIAL RESULTS: cbf_qp did not finish (cbf_qp failed: RuntimeError: solver gave up on step 3); "
        "only the controllers listed are complete"
    )
    assert (out / "metrics.csv").read_text().splitlines()[0] == f"# {first}"
    assert "evaluation stopped, cbf_qp failed" in capsys.readouterr().err
