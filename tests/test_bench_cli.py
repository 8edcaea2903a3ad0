"""The bench scripts refuse zero sizes, empty lists and unknown names with one ``error:`` line and
exit 2, before any heavy work: each case runs the real script in a subprocess with an empty numba
cache folder, in which a compiled kernel (a world built, a controller or a QP solved) leaves files."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"

# (script, arguments, what the error line must name: the option and the allowed values)
CASES = [
    ("bench_controllers", ["--batch", "0"], ["--batch", ">= 1"]),
    ("bench_controllers", ["--names", "cbf_qp", "bogus"], ["--names", "'bogus'", "goal_seeking", "cvar_bf_qp"]),
    ("bench_cvar", ["--min-time", "inf"], ["--min-time", "> 0"]),
    ("bench_multi_robot", ["--iterations", "0"], ["--iterations", ">= 1"]),
    ("bench_multi_robot", ["--method", "bogus"], ["--method", "'bogus'", "ppo"]),
    ("bench_multi_robot", ["--robot-slots", "-1"], ["--robot-slots", ">= 0"]),
    ("bench_multi_robot", ["--critic", "central"], ["--critic", "'central'", "team"]),
    ("bench_qp", ["--batch-sizes", "256", "0"], ["--batch-sizes", ">= 1", "'0'"]),
    ("bench_qp", ["--batch-sizes"], ["--batch-sizes", "at least one"]),
    ("bench_qp", ["--device", "cuda:99"], ["--device", "'cuda:99'"]),
    ("bench_train", ["--num-envs", "0"], ["--num-envs", ">= 1"]),
    ("bench_train", ["--methods", "ppo", "bogus"], ["--methods", "'bogus'", "cvar_bf"]),
    ("bench_world", ["--min-steps", "0"], ["--min-steps", ">= 1"]),
    ("bench_world", ["--pedestrian-policy", "sfm", "bogus"], ["pedestrian_policy", "'bogus'", "orca"]),
    ("bench_world", ["--robot-model", "bogus"], ["robot_model", "'bogus'", "unicycle"]),
    ("bench_world", ["--against", "no-such-rev"], ["--against", "'no-such-rev'", "not a commit"]),
    ("bench_world", ["--against", "HEAD", "--model-only"], ["--against", "CPU only", "--model-only"]),
]


@pytest.mark.parametrize(("script", "args", "names"), CASES, ids=[f"{c[0]} {' '.join(c[1])}" for c in CASES])
def test_bad_input_is_one_error_line_before_any_work(tmp_path, script, args, names):
    cache = tmp_path / "numba_cache"
    cache.mkdir()
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "MARL_CROWD_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, str(SCRIPTS / f"{script}.py"), *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=120,
    )  # a hang guard, not a timing
    assert proc.returncode == 2, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert errors[0].startswith(f"{script}.py: error: ")
    for name in names:
        assert name in errors[0], (name, errors[0])
    assert proc.stdout == ""  # no header printed: nothing started
    compiled = [p.name for p in cache.rglob("*") if p.is_file()]  # importing makes empty folders only
    assert compiled == []
