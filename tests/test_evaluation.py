"""The evaluation protocol: per-run metrics, aggregation, files, built-in baselines."""

import json
import math
from pathlib import Path

import pytest

import marl_crowd
from marl_crowd.evaluation import evaluate, format_markdown, write_results


def test_protocol_matches_a_plain_rollout_per_seed():
    result = evaluate("goal_seeking", seeds=2, episodes=8, first_seed=5, num_pedestrians=10)
    for run in result["runs"]:
        world = marl_crowd.make_world(8, seed=run["seed"], num_pedestrians=10)
        controller, log = marl_crowd.make_controller("goal_seeking", world), marl_crowd.EpisodeLog()
        obs = world.reset()
        while world.present[:, 0].any():
            step = world.step(controller(obs.reshape(-1, obs.shape[-1])).reshape(8, 1, 2))
            log.add(step.episodes)
            obs = step.observations
        expected = marl_crowd.summarize(log.records())
        assert expected["episodes"] == 8
        for key in ("success_rate", "collision_rate", "avg_return"):
            assert run[key] == pytest.approx(expected[key])
    rates = [run["success_rate"] for run in result["runs"]]
    assert result["summary"]["success_rate"]["mean"] == pytest.approx(sum(rates) / 2)
    assert result["summary"]["success_rate"]["std"] == pytest.approx(abs(rates[0] - rates[1]) / 2)
    assert math.isnan(result["summary"]["infeasible_rate"]["mean"])  # no safety layer


def test_safety_baselines_report_layer_statistics():
    cvar = evaluate("cvar_bf_qp", seeds=1, episodes=8, num_pedestrians=10)["summary"]
    assert cvar["mean_beta"]["mean"] == pytest.approx(0.1)
    assert 0 <= cvar["infeasible_rate"]["mean"] <= 100
    cbf = evaluate("cbf_qp", seeds=1, episodes=8, num_pedestrians=10)["summary"]
    assert math.isnan(cbf["mean_beta"]["mean"])  # a CBF-QP has no risk level


def test_results_files_and_no_overwrite(tmp_path):
    results = [evaluate("goal_seeking", seeds=2, episodes=4, num_pedestrians=5, preset="ood_large")]
    paths = write_results(results, str(tmp_path))
    assert [p.split("/")[-1] for p in paths] == ["metrics.md", "metrics.csv", "metrics.json"]
    assert json.loads(Path(paths[2]).read_text())["results"][0]["preset"] == "ood_large"
    assert len(Path(paths[1]).read_text().strip().splitlines()) == 3  # header + one row per run
    assert "| goal_seeking |" in Path(paths[0]).read_text() and "| goal_seeking |" in format_markdown(results)
    with pytest.raises(FileExistsError, match="exist"):
        write_results(results, str(tmp_path))


def test_bad_arguments():
    with pytest.raises(ValueError, match="controller must be one of"):
        marl_crowd.make_controller("teleport", marl_crowd.make_world(1))
    with pytest.raises(ValueError, match="seeds and episodes must be >= 1"):
        evaluate("goal_seeking", seeds=0)
    with pytest.raises(ValueError, match="multiple of num_robots"):
        evaluate("goal_seeking", seeds=1, episodes=5, num_robots=2)


def test_evaluate_script(tmp_path, command, capsys):
    script = command("evaluate")
    out = str(tmp_path / "eval")
    script.main(["goal_seeking", "--seeds", "1", "--episodes", "4", "--num-pedestrians", "3", "--out-dir", out])
    assert "| goal_seeking |" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        script.main(["goal_seeking", "--seeds", "1", "--episodes", "4", "--out-dir", out])
    assert exit_info.value.code == 2 and "--overwrite" in capsys.readouterr().err  # one error line, before any work


def test_rollout_script_prints_every_episode(command, capsys):
    metrics = command("rollout").main(["--episodes", "6", "--num-pedestrians", "3", "--controller", "cbf_qp"])
    assert metrics["episodes"] == 6
    assert metrics["success_rate"] + metrics["collision_rate"] + metrics["timeout_rate"] == pytest.approx(100.0)
    assert "| SR |" in capsys.readouterr().out


def test_the_progress_bar_leaves_kernel_compilation_out(monkeypatch):
    """A first run compiles numba's kernels inside its first steps (10-20 s): the bar's elapsed
    time, and so its rate and ETA, must not count that. The compilation here is announced through
    numba's own event API, as numba's compiler does, around a 1 s stall."""
    import time

    import numba.core.event

    from marl_crowd import evaluation

    bars, real_tqdm = [], evaluation.tqdm
    monkeypatch.setattr(evaluation, "tqdm", lambda *a, **k: bars.append(real_tqdm(*a, **k)) or bars[-1])
    world = marl_crowd.make_world(4, num_pedestrians=2, seed=0)
    inner = marl_crowd.make_controller("goal_seeking", world)

    class CompilesOnFirstCall:
        safety_pass = None

        def __init__(self) -> None:
            self.calls = 0

        def reset(self, mask):
            inner.reset(mask)

        def __call__(self, observations):
            self.calls += 1
            if self.calls == 1:
                numba.core.event.start_event("numba:compile")
                time.sleep(1.0)
                numba.core.event.end_event("numba:compile")
            return inner(observations)

    start = time.time()
    evaluation.run_protocol(CompilesOnFirstCall(), [world], progress="test")
    wall = time.time() - start
    elapsed = bars[0].format_dict["elapsed"]
    assert bars[0].n > 1 and 0 < elapsed <= wall - 0.95, (elapsed, wall)
