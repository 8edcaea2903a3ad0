"""scripts/evaluate_checkpoints.py: which checkpoints it scores, that a score is the protocol's on
that checkpoint's policy, and its errors."""

import json
import os
from pathlib import Path

import pytest

from marl_crowd.evaluation import evaluate
from marl_crowd.policies.files import strict_json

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
    "16",
    "--num-learning-epochs",
    "1",
    "--num-mini-batches",
    "1",
    "--threads",
    "1",
]


def refuse_constant(token):
    raise ValueError(f"not strict JSON: {token}")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from marl_crowd.commands import train

    path = str(tmp_path_factory.mktemp("run") / "ppo")
    train.main(["--run-dir", path, *TINY, "--iterations", "5", "--save-interval", "2"])
    return path


def test_checkpoints_at_multiples_and_the_last(command, run_dir):
    script = command("evaluate_checkpoints")
    names = sorted(os.listdir(run_dir))
    assert [n for n in names if n.startswith("model_")] == ["model_0.pt", "model_2.pt", "model_4.pt"]
    assert [it for it, _ in script.chosen_checkpoints(run_dir, 4)] == [0, 4]
    assert [it for it, _ in script.chosen_checkpoints(run_dir, 3)] == [0, 4]  # 4: the last
    assert [it for it, _ in script.chosen_checkpoints(run_dir, 1)] == [0, 2, 4]
    with pytest.raises(ValueError, match="every must be >= 1"):
        script.chosen_checkpoints(run_dir, 0)


def test_the_last_checkpoint_scores_as_the_runs_policy(command, run_dir, tmp_path):
    script = command("evaluate_checkpoints")
    out = str(tmp_path / "scores")
    scores = script.main(
        [run_dir, "--every", "4", "--seeds", "2", "--episodes", "4", "--out-dir", out, "--threads", "1"]
    )
    assert [s["iteration"] for s in scores] == [0, 4] and scores[-1]["env_steps"] == 5 * 16 * 8
    # the run's policy.pt is its last iteration: the same policy, the same episodes
    reference = evaluate(os.path.join(run_dir, "policy.pt"), seeds=2, episodes=4, first_seed=2000)
    assert scores[-1]["summary"] == reference["summary"]
    # strict JSON: a PPO policy's undefined layer metrics are null, not bare NaN tokens
    saved = json.loads(Path(os.path.join(out, "checkpoint_scores.json")).read_text(), parse_constant=refuse_constant)
    assert saved["first_seed"] == 2000 and saved["scores"] == strict_json(scores)
    assert saved["scores"][0]["summary"]["mean_beta"]["mean"] is None
    assert os.path.isfile(os.path.join(out, "checkpoint_scores.png"))
    with pytest.raises(SystemExit):  # the scores of an earlier call are kept
        script.main([run_dir, "--every", "4", "--seeds", "2", "--episodes", "4", "--out-dir", out])


def test_errors_name_the_problem(command, run_dir, tmp_path, capsys):
    script = command("evaluate_checkpoints")
    with pytest.raises(SystemExit):
        script.main([str(tmp_path)])
    assert f"{tmp_path} has no model_<it>.pt checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        script.main([run_dir, "--every", "0"])
    assert "every must be >= 1 iteration, got 0" in capsys.readouterr().err


def test_the_table_bolds_the_best_and_adds_the_layer_columns_where_defined(command):
    script = command("evaluate_checkpoints")

    def score(iteration, sr, beta_runs):
        entry = lambda mean: {"mean": mean, "std": 1.0, "runs": 5}  # noqa: E731
        summary = {m: entry(sr if m == "success_rate" else 10.0) for m in script.COLUMNS}
        summary.update(
            mean_beta={"mean": 0.25, "std": 0.0, "runs": beta_runs},
            mean_delta_r={"mean": 0.125, "std": 0.0, "runs": beta_runs},
        )
        return {
            "iteration": iteration,
            "env_steps": 1_000_000 * (iteration + 1),
            "checkpoint": f"model_{iteration}.pt",
            "summary": summary,
        }

    table = script.format_table([score(0, 20.0, 5), score(1, 60.0, 5)]).splitlines()
    assert table[0] == "| checkpoint | M env steps | SR (%) | CR (%) | TR (%) | Σβ | ΔR (m) |"
    assert table[3] == "| model_1.pt | 2.00 | **60.0 ± 1.0** | 10.0 ± 1.0 | 10.0 ± 1.0 | 0.250 | 0.125 |"
    assert "Σβ" not in script.format_table([score(0, 20.0, 0)])  # no layer: no layer columns
