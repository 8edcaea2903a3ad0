"""scripts/cross_check.py: how a controller meets the authors' observation, its errors, its table,
and (with ``MARL_CROWD_PEER_REPO`` naming a clone of the authors' repository and their dependencies
installed) a short run in their simulator."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PEER_REPO = os.environ.get("MARL_CROWD_PEER_REPO")


@pytest.fixture
def cross_check(monkeypatch, load_script):
    monkeypatch.syspath_prepend(str(ROOT / "scripts"))  # its sibling peer_sim.py
    return load_script("cross_check")


def test_a_folder_that_is_not_their_clone_is_named(cross_check, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        cross_check.main(["--peer-repo", str(tmp_path), "--out", str(tmp_path / "out.json")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"--peer-repo {tmp_path} is not a clone of" in err and "crowd_sim/env/social_nav_var_num.py" in err
    assert not (tmp_path / "out.json").exists()


def test_more_seeds_than_theirs_is_refused(cross_check, tmp_path, capsys):
    with pytest.raises(SystemExit):
        cross_check.main(["--peer-repo", str(tmp_path), "--seeds", "11"])
    assert "--seeds must be at most 10" in capsys.readouterr().err


def test_the_controller_reads_as_many_of_their_entries_as_it_observes(cross_check):
    # their observation: robot (8) + 20 pedestrian slots of 6, nearest first; ours has K slots
    _, width = cross_check.controller_for_peer("cbf_qp", "single_integrator")
    assert width == 8 + 6 * 1
    _, width = cross_check.controller_for_peer("cbf_qp[obstacles=all]", "single_integrator")
    assert width == 8 + 6 * 20
    with pytest.raises(ValueError, match="trained with --robot-model unicycle"):
        cross_check.controller_for_peer("docs/reproduction/policies/ppo_unicycle_s0.pt", "single_integrator")


def test_the_defaults_are_the_optimisation_rows_and_the_shipped_policies_of_the_robot(cross_check):
    names = cross_check.default_controllers("unicycle")
    assert names[:5] == list(cross_check.OPTIMISATION_CONTROLLERS)
    assert len(names) == 5 + 15 and all(n.endswith(".pt") and "_unicycle_s" in n for n in names[5:])


def test_the_table_by_hand(cross_check):
    entry = {
        "controller": "docs/reproduction/policies/ppo_unicycle_s0.pt",
        "robot_model": "unicycle",
        "seeds": 10,
        "episodes": 50,
        "ours": {"success_rate": 68.4, "collision_rate": 30.0},
        "theirs": {"success_rate": 64.0, "collision_rate": 35.0},
    }
    # the difference's standard error: sqrt(p1 q1 / n1 + p2 q2 / n2) over 500 episodes each, in points
    se = 100 * ((0.684 * 0.316 + 0.64 * 0.36) / 500) ** 0.5
    assert (
        f"| ppo_unicycle_s0 | unicycle | 68.4 | 64.0 | -4.4 ± {se:.1f} | 30.0 | 35.0 | 10 x 50 |"
        in cross_check.table({"k": entry})
    )


@pytest.mark.skipif(not PEER_REPO, reason="MARL_CROWD_PEER_REPO names no clone of the authors' repository")
@pytest.mark.skipif(importlib.util.find_spec("hydra") is None, reason="their dependencies are not installed")
def test_a_short_run_in_both_simulators_is_kept_and_not_repeated(cross_check, tmp_path, capsys):
    out = tmp_path / "cross.json"
    argv = [
        "--peer-repo",
        PEER_REPO,
        "--controllers",
        "goal_seeking",
        "--robot-models",
        "single_integrator",
        "--seeds",
        "1",
        "--episodes",
        "3",
        "--out",
        str(out),
    ]
    assert cross_check.main(argv) == 0
    saved = json.loads(out.read_text())
    entry = saved["entries"]["goal_seeking | single_integrator | 1x3"]
    assert entry["theirs"]["episodes"] == entry["ours"]["episodes"] == 3
    rates = [entry["theirs"][f"{k}_rate"] for k in ("success", "collision", "timeout")]
    assert sum(rates) == pytest.approx(100.0) and all(r * 3 / 100 == round(r * 3 / 100) for r in rates)
    capsys.readouterr()
    assert cross_check.main(argv) == 0
    assert "kept from" in capsys.readouterr().out


def test_our_conventions_rewrap_the_heading_and_report_the_velocity_it_moved_with(cross_check):
    import numpy as np

    reset = np.zeros(14, np.float32)
    reset[6] = 4.0  # theirs: drawn in [0, 2 pi) at reset
    seen = cross_check.with_our_conventions(reset, None)
    assert seen[6] == pytest.approx(4.0 - 2 * np.pi) and (seen[4:6] == 0).all()
    step = np.zeros(14, np.float32)
    step[6], step[8:14] = 0.5, [1.0, 2.0, 0.1, 0.2, 0.4, 1.0]
    step[4:6] = -1.0 * np.cos(0.5), -1.0 * np.sin(0.5)  # reversing at 1 m/s, along the heading after the step
    seen = cross_check.with_our_conventions(step, 0.2)
    np.testing.assert_allclose(seen[4:6], [-np.cos(0.2), -np.sin(0.2)], atol=1e-6)
    np.testing.assert_array_equal(seen[[0, 1, 2, 3, 6, 7]], step[[0, 1, 2, 3, 6, 7]])
    np.testing.assert_array_equal(seen[8:], step[8:])
