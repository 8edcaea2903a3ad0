"""The reproduction sweep: its grid, the result store's keep-and-skip rules, the report, and
(slow) a train + evaluate + resume round trip through scripts/train.py."""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import pytest

from marl_crowd.reproduction import experiment as ex
from marl_crowd.reproduction.paper import TABLE_I, TABLE_II
from marl_crowd.reproduction.report import _fmt, aggregate, compute_estimate, compute_section, write_report
from marl_crowd.reproduction.run import chosen_options, controller_name, run_cells, spec, status, train_options
from marl_crowd.reproduction.store import ResultStore

SMOKE = ex.BUDGETS["smoke"]


def test_the_grid_holds_every_row_of_both_tables_and_the_density_figure():
    cells = ex.all_cells(ex.BUDGETS["full"], ex.EXPERIMENTS)
    ids = [c.id for c in cells]
    assert len(ids) == len(set(ids))
    learned = [r for r in ex.ROWS if r.learned]
    fixed = [r for r in ex.ROWS if not r.learned]
    # Table I: fixed rows once, learned rows once per training seed, both robots
    table_i = ex.experiment_cells("table1", ex.BUDGETS["full"])
    assert len(table_i) == 2 * (len(fixed) + 3 * len(learned))
    # density: 7 counts, and the 20-pedestrian point is Table I's cell (no duplicate)
    assert "eval/cvar_bf_unicycle_s2_density_20" not in ids and "eval/cvar_bf_unicycle_s2_default" in ids
    assert "eval/orca_single_integrator_density_35" in ids
    # every cell's needs (an eval cell's training, a train cell's tuning trials) come earlier in the
    # list, and there are 5 methods x 2 robots x 3 seeds to train
    trains = [c for c in cells if c.kind == "train"]
    assert len(trains) == len({r.method for r in learned}) * 2 * 3
    position = {c.id: i for i, c in enumerate(cells)}
    assert all(position[n] < position[c.id] for c in cells for n in c.needs)
    assert {c.id for c in ex.experiment_cells("table2", ex.BUDGETS["full"])} >= {
        "eval/ppo+sf_single_integrator_s0_ood_orca",
        "eval/cvar_bf_qp_single_integrator_ood_large",
    }


def test_the_held_radius_diagnostic_evaluates_learned_policies_only_with_the_option(tmp_path):
    full, store = ex.BUDGETS["full"], ResultStore(str(tmp_path))
    held = [c for c in ex.experiment_cells("table2", full) if c.case == "ood_large_held"]
    assert {c.row for c in held} == {name for name in ex.TABLE_II_ROWS if ex.ROW_BY_NAME[name].learned}
    assert len(held) == 3 * len({c.row for c in held})  # every training seed
    filtered = next(c for c in held if c.row == "ppo+sf" and c.seed == 1)
    policy = store.policy_path(ex.train_cell("ppo", "single_integrator", 1))
    assert controller_name(filtered, store) == policy + "[hold_unseen_inputs=True]+sf"  # the option is the policy's
    assert spec(filtered, full)["policy_options"] == {"hold_unseen_inputs": True}
    assert (
        spec(filtered, full)["world"]
        == spec(ex.Cell("eval", "single_integrator", row="ppo+sf", case="ood_large", seed=1), full)["world"]
    )  # the same world as case III
    plain = ex.Cell("eval", "single_integrator", row="ppo+sf", case="ood_large", seed=1)
    assert controller_name(plain, store) == policy + "+sf" and "policy_options" not in spec(plain, full)


def test_the_paper_values_are_the_tables_cells():
    # spot checks against the paper's LaTeX (Tables I and II)
    assert TABLE_I["single_integrator"]["cvar_bf"]["success_rate"] == (72.4, 3.1)
    assert TABLE_I["unicycle"]["crowdnav_cv+sf"]["traj_time"] == (8.84, 0.28)
    assert TABLE_I["unicycle"]["orca"]["min_dist"] == (0.79, 0.09)
    assert TABLE_II["ood_dense"]["cvar_bf"] == {
        "success_rate": (44.2, 4.6),
        "avg_return": (1.06, 0.20),
        "traj_time": (7.11, 0.15),
        "min_dist": (0.29, 0.03),
    }
    for model in ex.ROBOT_MODELS:
        assert set(TABLE_I[model]) == {r.name for r in ex.ROWS if r.family != "bound"}
        for row in TABLE_I[model].values():  # SR + CR never exceeds 100 % (timeouts make up the rest)
            assert row["success_rate"][0] + row["collision_rate"][0] <= 100.0 + 1e-9


def test_aggregate_over_training_seeds_by_hand():
    def result(mean, std):
        return {"summary": {"success_rate": {"mean": mean, "std": std}}}

    entry = aggregate([result(60.0, 3.0), result(70.0, 4.0)], "success_rate")
    assert entry["mean"] == pytest.approx(65.0)
    assert entry["std"] == pytest.approx(math.sqrt((9 + 16) / 2))
    assert entry["train_std"] == pytest.approx(5.0)
    assert entry["seeds"] == 2
    assert aggregate([result(math.nan, math.nan)], "success_rate") is None
    # printed: the training-seed spread from 2 seeds on, a learned row's single seed said as such
    assert _fmt(entry, (72.4, 1.0), 1) == "65.0 ± 3.5 [5.0, 2 seeds] (72.4)"
    one = aggregate([result(60.0, 3.0)], "success_rate")
    assert _fmt(one, None, 1, learned=True) == "60.0 ± 3.0 [1 seed]" and _fmt(one, None, 1) == "60.0 ± 3.0"


def test_a_rows_interval_resamples_training_seeds_then_runs():
    from marl_crowd.reproduction.report import seed_by_run
    from marl_crowd.uncertainty import bootstrap_ci

    def result(values, seeds=(1000, 1001, 1002)):
        runs = [{"seed": seed, "success_rate": value} for seed, value in zip(seeds, values, strict=True)]
        mean = sum(values) / len(values)
        return {"summary": {"success_rate": {"mean": mean, "std": 1.0}}, "runs": runs[::-1]}  # any order

    results = [result([60.0, 62.0, 70.0]), result([50.0, 58.0, 54.0])]
    table = seed_by_run(results, "success_rate")
    assert table.tolist() == [[60.0, 62.0, 70.0], [50.0, 58.0, 54.0]]  # sorted by evaluation seed
    entry = aggregate(results, "success_rate")
    expected = bootstrap_ci(table)
    assert (entry["ci_low"], entry["ci_high"]) == (expected.low, expected.high)
    assert _fmt(entry, None, 1).endswith(f"{{{expected.low:.1f}, {expected.high:.1f}}}")
    # runs on other seeds, or a run without the metric: no full table, no interval
    assert seed_by_run([results[0], result([1.0, 2.0, 3.0], seeds=(1, 2, 3))], "success_rate") is None
    assert seed_by_run([result([1.0, float("nan"), 3.0])], "success_rate") is None


def test_table_i_pairs_the_proposed_method_with_its_best_baseline(tmp_path):
    from marl_crowd.reproduction.report import paired_line

    store = ResultStore(str(tmp_path))

    def write(row, success, seed=None):
        cell = ex.Cell("eval", "unicycle", row=row, case="default", seed=seed)
        runs = [{"seed": 1000 + i, "success_rate": value} for i, value in enumerate(success)]
        summary = {"success_rate": {"mean": sum(success) / len(success), "std": 1.0}}
        store.write(cell, {"row": row, "seed": seed}, {"summary": summary, "runs": runs})

    assert paired_line(store, "unicycle") == ""  # nothing to pair yet
    write("cbf_qp", [50.0, 52.0, 54.0, 56.0])
    write("orca", [60.0, 62.0, 64.0, 66.0])  # the best baseline
    write("oracle", [100.0] * 4)  # the bound is no baseline
    for seed, shift in ((0, 3.0), (1, 1.0)):  # the proposed method: +2 on every run, over two seeds
        write("cvar_bf", [60.0 + shift, 62.0 + shift, 64.0 + shift, 66.0 + shift], seed)
    line = paired_line(store, "unicycle")
    assert "Proposed minus ORCA (the best baseline) = +2.0 pp over the 4 shared evaluation runs" in line
    assert "p = 0.125 (not significant at 5 %)" in line  # 2 of the 16 sign patterns are as extreme


def test_the_store_keeps_results_and_flags_stale_ones(tmp_path):
    store = ResultStore(str(tmp_path))
    cell = ex.Cell("eval", "single_integrator", row="cbf_qp", case="default")
    assert store.read(cell) is None and store.is_current(cell, {"a": 1}) is None
    store.write(cell, {"a": (1, 2)}, {"summary": {}})
    assert store.is_current(cell, {"a": (1, 2)}) is True  # tuples compare as their JSON lists
    assert store.is_current(cell, {"a": (1, 3)}) is False
    with pytest.raises(FileExistsError, match="--redo"):
        store.write(cell, {"a": 2}, {})
    assert list(store.results("eval")) == [cell.id]
    with open(store.cell_path(cell), "w") as f:
        f.write("{cut off")
    with pytest.raises(ValueError, match="not valid JSON"):
        store.read(cell)


def test_eval_cells_run_once_and_a_changed_setting_is_kept_as_stale(tmp_path, capsys):
    store, runs = ResultStore(str(tmp_path / "results")), str(tmp_path / "runs")
    cell = ex.Cell("eval", "single_integrator", row="cbf_qp", case="density_5")
    progress = run_cells([cell], SMOKE, store, runs)
    assert progress.done == 1 and status(cell, SMOKE, store) == "done"
    saved = store.read(cell)
    assert saved["spec"] == json.loads(json.dumps(spec(cell, SMOKE)))
    assert saved["world"]["num_pedestrians"] == 5 and saved["seeds"] == SMOKE.eval_seeds
    assert saved["provenance"]["command"]
    assert "SR" in capsys.readouterr().out
    assert run_cells([cell], SMOKE, store, runs).done == 0  # done: skipped

    other = ex.Budget("smoke", 2, 16, 8, 1, 3, 4, "another protocol")
    assert status(cell, other, store) == "stale"
    assert run_cells([cell], other, store, runs).done == 0  # kept, not overwritten
    assert "--redo" in capsys.readouterr().out
    assert store.read(cell)["seeds"] == SMOKE.eval_seeds
    assert run_cells([cell], other, store, runs, redo=True).done == 1
    assert store.read(cell)["seeds"] == 3

    paths = write_report(store, other)
    text = Path(paths[0]).read_text()
    assert "| Opt. | CBF-QP | – (67.0)" in text  # the default-world cell has not run
    sr = store.read(cell)["summary"]["success_rate"]["mean"]
    assert f"| CBF-QP | {sr:.1f} | – |" in text  # the density table has the 5-pedestrian point
    assert os.path.isfile(os.path.join(store.root, "density.png"))


def test_cells_of_unregistered_methods_are_unavailable(tmp_path):
    store = ResultStore(str(tmp_path))
    cell = ex.Cell("train", "unicycle", method="no_such_method", seed=0)
    assert status(cell, SMOKE, store) == "unavailable"
    needing = ex.Cell("eval", "unicycle", row="ppo", case="default", seed=0, needs=("train/ppo_unicycle_s0",))
    assert status(needing, SMOKE, store) == "blocked"


@pytest.mark.slow
def test_tune_train_evaluate_and_resume_a_learned_row(tmp_path):
    store, runs = ResultStore(str(tmp_path / "results")), str(tmp_path / "runs")
    wanted = (
        "tune/ppo_single_integrator_t",
        "train/ppo_single_integrator_s0",
        "eval/ppo+sf_single_integrator_s0_default",
    )
    cells = [c for c in ex.all_cells(SMOKE, ("tuning", "table1")) if c.id.startswith(wanted)]
    assert [c.kind for c in cells] == ["tune"] * 3 + ["train", "eval"]
    assert status(cells[3], SMOKE, store) == status(cells[4], SMOKE, store) == "blocked"  # the tuning first
    assert run_cells(cells, SMOKE, store, runs).done == 5
    # the tuning trials: short runs with their options, judged on the validation seeds; the
    # training run took the options of the one with the best validation SR
    trials = [store.read(c) for c in cells[:3]]
    assert trials[2]["trial"] == {"hidden_dims": [256, 256]}
    assert trials[2]["runs"][0]["seed"] == ex.VALIDATION_FIRST_SEED
    best = max(range(3), key=lambda k: trials[k]["summary"]["success_rate"]["mean"])
    train = store.read(cells[3])
    assert train["spec"]["train"] == json.loads(json.dumps({**train_options(cells[3], SMOKE, store=store)}))
    for key, value in ex.trials("ppo")[best].items():
        assert train["spec"]["train"][key] == json.loads(json.dumps(value))
    assert "| ppo | 2 | hidden_dims=(256, 256) |" in Path(write_report(store, SMOKE)[0]).read_text()
    assert os.path.isfile(os.path.join(store.root, train["policy"]))
    assert train["env_steps"] == SMOKE.env_steps and train["resumed_from_iteration"] == 0
    assert store.read(cells[4])["controller"].endswith("ppo_single_integrator_s0.pt+sf")
    # the budget experiment scores the same policy on the tuning trials' validation seeds
    validation = next(
        c for c in ex.experiment_cells("budget", SMOKE) if c.id.startswith(wanted[1].replace("train/", "eval/"))
    )
    assert run_cells([validation], SMOKE, store, runs).done == 1
    assert [r["seed"] for r in store.read(validation)["runs"]] == list(
        range(ex.VALIDATION_FIRST_SEED, ex.VALIDATION_FIRST_SEED + SMOKE.validation_seeds)
    )

    # a cell whose run finished but whose result was lost resumes from the run's checkpoint
    os.remove(store.cell_path(cells[3]))
    assert run_cells(cells[3:4], SMOKE, store, runs).done == 1
    assert store.read(cells[3])["resumed_from_iteration"] == SMOKE.iterations

    # an ablation: after the proposed method's tuning, a short run with its options, judged on the
    # protocol's seeds and reported in its table
    ablate = next(c for c in ex.experiment_cells("ablations", SMOKE) if c.id == "ablate/beta_only_single_integrator")
    tunes = [c for c in ex.experiment_cells("tuning", SMOKE) if c.id in ablate.needs]
    assert run_cells([*tunes, ablate], SMOKE, store, runs).done == 4
    result = store.read(ablate)
    assert result["options"] == {"learned_parameters": "beta"} and result["runs"][0]["seed"] == ex.EVAL_FIRST_SEED
    assert result["summary"]["mean_delta_r"]["mean"] in (0.0, None)  # Delta R fixed at 0
    assert "| beta_only | cvar_bf, learned_parameters=beta |" in Path(write_report(store, SMOKE)[0]).read_text()


def test_a_redone_train_cell_makes_its_evaluations_run_after_it_in_the_same_call(tmp_path, monkeypatch):
    """--redo of a training re-runs, in that call, the evaluations of the policy it replaces; an
    evaluation of an unchanged policy stays done. Training and evaluation are stood in for (they
    take minutes); what runs is the planner of run_cells and the result store."""
    from marl_crowd.reproduction import run

    store, runs = ResultStore(str(tmp_path / "results")), str(tmp_path / "runs")
    train = ex.train_cell("ppo", "single_integrator", 0)
    evaluation = ex.Cell("eval", "single_integrator", row="ppo", case="density_5", seed=0, needs=(train.id,))
    for trial in ex.experiment_cells("tuning", SMOKE):
        if trial.id in train.needs:
            store.write(trial, spec(trial, SMOKE), {"summary": {"success_rate": {"mean": 50.0, "std": 1.0}}})
    ran, weights = [], [b"first policy"]

    def fake_train(cell, budget, store, runs_root, threads):
        ran.append(cell.id)
        os.makedirs(os.path.dirname(store.policy_path(cell)), exist_ok=True)
        Path(store.policy_path(cell)).write_bytes(weights[0])
        return {"policy": os.path.relpath(store.policy_path(cell), store.root)}

    def fake_eval(cell, budget, store):
        ran.append(cell.id)
        return {"summary": {"success_rate": {"mean": 60.0, "std": 1.0}}}

    monkeypatch.setattr(run, "run_train", fake_train)
    monkeypatch.setattr(run, "run_eval", fake_eval)
    assert run_cells([train, evaluation], SMOKE, store, runs).done == 2 and ran == [train.id, evaluation.id]
    first = store.read(evaluation)["spec"]["policy_sha256"]

    store.write(train, {"made with": "other settings"}, {}, overwrite=True)  # the training is stale now
    ran.clear()
    assert run_cells([train, evaluation], SMOKE, store, runs, redo=True).done == 1  # the same policy again
    assert ran == [train.id] and status(evaluation, SMOKE, store) == "done"

    store.write(train, {"made with": "other settings"}, {}, overwrite=True)
    weights[0], ran[:] = b"a re-trained policy", []
    assert run_cells([train, evaluation], SMOKE, store, runs, redo=True).done == 2
    assert ran == [train.id, evaluation.id] and store.read(evaluation)["spec"]["policy_sha256"] != first
    assert status(evaluation, SMOKE, store) == "done"


def test_train_cells_take_the_best_tuning_trial_once_all_have_run(tmp_path):
    store, full = ResultStore(str(tmp_path)), ex.BUDGETS["full"]
    train = ex.train_cell("cvar_bf", "single_integrator", 0)
    tunes = [c for c in ex.experiment_cells("tuning", full) if c.id in train.needs]
    assert [c.trial for c in tunes] == [0, 1, 2] and status(train, full, store) == "blocked"
    with pytest.raises(LookupError, match="tune/cvar_bf_single_integrator_t0"):
        spec(train, full, store)
    for cell, sr in zip(tunes, (60.0, 70.0, 65.0), strict=True):
        assert chosen_options("cvar_bf", "single_integrator", full, store) is None  # not all trials yet
        store.write(cell, spec(cell, full), {"summary": {"success_rate": {"mean": sr, "std": 1.0}}})
    assert chosen_options("cvar_bf", "single_integrator", full, store) == ex.trials("cvar_bf")[1]
    options = spec(train, full, store)["train"]
    assert options["iterations"] == full.iterations and options["learning_rate"] == ex.AUTHORS_PPO["learning_rate"]
    assert status(train, full, store) == "todo"
    # an eval cell of that method waits for the train cell, not for the tuning any more
    needing = ex.Cell("eval", "single_integrator", row="cvar_bf", case="default", seed=0, needs=(train.id,))
    assert status(needing, full, store) == "blocked"


def test_a_cell_reads_what_its_kind_sets_and_names_what_it_lacks():
    tune = ex.Cell("tune", "unicycle", method="cvar_bf", seed=0, trial=1)
    assert tune.trial_options == ex.trials("cvar_bf")[1]
    variant = next(iter(ex.ABLATIONS))
    assert ex.Cell("ablate", "unicycle", method="cvar_bf", variant=variant).ablation == ex.ABLATIONS[variant]
    assert ex.Cell("eval", "unicycle", row="ppo", case="default", seed=0).table_row is ex.ROW_BY_NAME["ppo"]
    with pytest.raises(LookupError, match="the row of tune/cvar_bf_unicycle_t1 is missing"):
        _ = tune.table_row
    with pytest.raises(LookupError, match="the variant of tune/cvar_bf_unicycle_t1 is missing"):
        _ = tune.ablation


def test_tuning_gives_every_method_the_same_number_of_trials_on_validation_seeds():
    cells = ex.experiment_cells("tuning", ex.BUDGETS["full"])
    per_method = {}
    for cell in cells:
        per_method.setdefault((cell.method, cell.robot_model), []).append(cell.trial)
    counts = {len(t) for t in per_method.values()}
    assert counts == {len(ex.COMMON_TRIALS) + 1}
    assert {m for m, _ in per_method} == {r.method for r in ex.ROWS if r.learned}
    tune = cells[0]
    assert tune.id == "tune/ppo_single_integrator_t0"
    options = spec(tune, ex.BUDGETS["full"])
    assert options["first_seed"] == ex.VALIDATION_FIRST_SEED != ex.EVAL_FIRST_SEED
    assert options["train"]["iterations"] == ex.BUDGETS["full"].tune_iterations


def test_ablations_are_the_tuned_proposed_method_in_a_tuning_budget_on_the_reported_seeds(command, tmp_path):
    from marl_crowd.reproduction.run import _flags

    full, store = ex.BUDGETS["full"], ResultStore(str(tmp_path))
    cells = ex.experiment_cells("ablations", full)
    assert {c.variant for c in cells} == set(ex.ABLATIONS) and {c.robot_model for c in cells} == set(ex.ROBOT_MODELS)
    assert cells[0].id == "ablate/through_layer_single_integrator"
    assert {c.method for c in cells} == {"cvar_bf", "cvar_bf_latent"}
    assert all(status(c, full, store) == "blocked" for c in cells)  # the proposed method's tuning first
    for tune in ex.experiment_cells("tuning", full):
        if tune.method == ex.ABLATED_METHOD:  # trial 2 (alpha 1) best
            store.write(tune, spec(tune, full), {"summary": {"success_rate": {"mean": 50.0 + tune.trial, "std": 1}}})
    parse = command("train").parse
    for cell in cells:
        assert status(cell, full, store) == "todo"
        options = spec(cell, full, store)
        assert options["first_seed"] == ex.EVAL_FIRST_SEED and options["seeds"] == full.eval_seeds
        assert options["train"]["iterations"] == full.tune_iterations and options["train"]["alpha"] == 1.0
        # every option is a train.py flag, and reaches its TrainConfig field
        _, args = parse(["--run-dir", "unused", *_flags(train_options(cell, full, store=store))])
        for key, value in {**ex.trials(ex.ABLATED_METHOD)[2], **ex.ABLATIONS[cell.variant][1]}.items():
            assert getattr(args, key) == value
    assert {c.id for c in ex.all_cells(full, ("ablations",))} == {c.id for c in cells}


def test_train_options_become_train_py_flags():
    from marl_crowd.reproduction.run import _flags

    assert _flags({"hidden_dims": (256, 256), "relative_features": False, "learning_rate": 3e-4}) == [
        "--hidden-dims",
        "256",
        "256",
        "--relative-features",
        "false",
        "--learning-rate",
        "0.0003",
    ]


def test_a_cell_that_cannot_run_is_recorded_and_not_retried(tmp_path, monkeypatch, capsys):
    # 60 pedestrians do not fit on the paper world's ring: the world refuses to place them
    monkeypatch.setitem(ex.CASES, "crammed", {"num_pedestrians": 60})
    store, runs = ResultStore(str(tmp_path / "results")), str(tmp_path / "runs")
    cell = ex.Cell("eval", "single_integrator", row="cbf_qp", case="crammed")
    fine = ex.Cell("eval", "single_integrator", row="cbf_qp", case="density_5")
    progress = run_cells([cell, fine], SMOKE, store, runs)
    assert progress.failed == [cell.id] and progress.done == 1  # the sweep went on
    assert status(cell, SMOKE, store) == "failed" and "could not place" in store.failure(cell, spec(cell, SMOKE))
    assert run_cells([cell], SMOKE, store, runs).done == 0  # not retried
    assert "--redo retries it" in capsys.readouterr().out
    assert run_cells([cell], SMOKE, store, runs, redo=True).failed == [cell.id]
    assert f"`{cell.id}`: RuntimeError: could not place" in Path(write_report(store, SMOKE)[0]).read_text()
    # once the cell runs (say, the world learnt to place its crowd), its result supersedes the failure
    store.write(cell, spec(cell, SMOKE), {"summary": {}}, overwrite=True)
    assert store.failures() == {} and store.failure(cell, spec(cell, SMOKE)) is None


def test_the_report_shows_the_runtime_table_when_it_has_run(tmp_path):
    store = ResultStore(str(tmp_path))
    assert "Not run yet" in Path(write_report(store, SMOKE)[0]).read_text()
    with open(tmp_path / "runtime.json", "w") as f:
        json.dump(
            {
                "batch": 8,
                "threads": 1,
                "obstacles": [1, 5],
                "us_per_robot_step": {"closed form": [1.5, 2.25], "sampled N=100": [10.0, 50.0]},
            },
            f,
        )
    text = Path(write_report(store, SMOKE)[0]).read_text()
    assert "| obstacles | closed form | sampled N=100 |" in text and "| 5 | 2.25 | 50.00 |" in text


def test_the_compute_estimate_scales_finished_cells_by_hand(tmp_path):
    store = ResultStore(str(tmp_path))
    tune = ex.tuning_cells("ppo", "single_integrator")[0]
    store.write(
        tune,
        spec(tune, SMOKE),
        {
            "env_steps_per_second": 1000.0,
            "wall_seconds_this_call": 30.0,
            "eval_wall_seconds": 4.0,
            "resumed_from_iteration": 0,
        },
    )
    done_eval = ex.Cell("eval", "single_integrator", row="cbf_qp", case="default")
    store.write(done_eval, spec(done_eval, SMOKE), {"wall_seconds": 10.0})
    failed = ex.Cell("eval", "unicycle", row="orca", case="density_35")
    store.write_failure(failed, spec(failed, SMOKE), "RuntimeError: could not place pedestrian 34")
    table = compute_estimate(store, SMOKE)
    cells = ex.all_cells(SMOKE, ex.EXPERIMENTS)

    steps_per_run = SMOKE.iterations * SMOKE.num_envs * SMOKE.steps_per_env  # the same iterations as a trial
    episode = 4.0 / (SMOKE.validation_seeds * SMOKE.eval_episodes)  # the trial's evaluation, per episode
    assert table["tune"]["done"] == 1 and table["tune"]["hours_done"] == pytest.approx(34.0 / 3600)
    ppo_trials_left = len(ex.trials("ppo")) - 1
    assert table["tune"]["hours_left"] == pytest.approx(
        ppo_trials_left * (steps_per_run / 1000.0 + episode * SMOKE.validation_seeds * SMOKE.eval_episodes) / 3600
    )
    trains = [c for c in cells if c.kind == "train"]
    assert table["train"]["left"] == len(trains)
    assert table["train"]["hours_left"] == pytest.approx(steps_per_run / 1000.0 / 3600)  # only PPO's is known
    assert table["train"]["unknown"] == len(trains) - 1

    evals = [c for c in cells if c.kind == "eval" and c.id not in (done_eval.id, failed.id)]
    expected = 0.0
    for c in evals:
        if c.robot_model == "single_integrator":  # unicycle ones: nothing measured to go by
            learned_ppo = ex.ROW_BY_NAME[c.row].learned and ex.ROW_BY_NAME[c.row].method == "ppo"
            expected += episode * SMOKE.eval_seeds * SMOKE.eval_episodes if learned_ppo else 10.0
    assert table["eval"]["done"] == 1 and table["eval"]["left"] == len(evals)  # the failed cell is neither
    assert table["eval"]["hours_left"] == pytest.approx(expected / 3600)
    assert table["eval"]["unknown"] == sum(c.robot_model == "unicycle" for c in evals)
    text = "\n".join(compute_section(store, SMOKE))
    assert f"| train | 0 | 0.0 | {len(trains)} | 0.0 (+{len(trains) - 1} not estimable yet) |" in text


def test_the_budget_section_reads_the_training_curves_by_hand(tmp_path):
    from marl_crowd.reproduction.report import CURVE_SMOOTHING, budget_section

    store, full = ResultStore(str(tmp_path)), ex.BUDGETS["full"]
    options = {"method": "ppo", "robot_model": "unicycle", "seed": 0, "learning_rate": 1e-4}
    tune = ex.tuning_cells("ppo", "unicycle")[1]
    train = ex.train_cell("ppo", "unicycle", 0)
    evaluation = ex.Cell("eval", "unicycle", row="ppo", case="default", seed=0)
    # a run that climbs to 80 % by iteration 100, where its trial stops, and falls to 50 % by 200
    curve = [[(i + 1) * 1000, 80.0 * min(i, 100) / 100 - 0.3 * max(i - 100, 0)] for i in range(200)]
    store.write(
        tune,
        {"train": {**options, "iterations": 100}},
        {"curves": {"/episode/success_rate": curve[:100]}, "summary": {"success_rate": {"mean": 77.0}}},
    )
    store.write(train, {"train": {**options, "iterations": 200}}, {"curves": {"/episode/success_rate": curve}})
    store.write(evaluation, {}, {"summary": {"success_rate": {"mean": 55.5, "std": 1.0}}})
    validation = ex.Cell("eval", "unicycle", row="ppo", case=ex.VALIDATION_CASE, seed=0)
    store.write(validation, {}, {"summary": {"success_rate": {"mean": 51.0, "std": 1.0}}})
    smoothed = lambda end: sum(v for _, v in curve[end - CURVE_SMOOTHING : end]) / CURVE_SMOOTHING  # noqa: E731
    peak = max(range(CURVE_SMOOTHING, 201), key=smoothed)
    figure = str(tmp_path / "curves.png")
    text = "\n".join(budget_section(store, full, figure))
    assert (
        f"| train/ppo_unicycle_s0 | 77.0 | 51.0 | {smoothed(100):.1f} | {smoothed(peak):.1f} ({peak / 1000:.1f}) | "
        f"{smoothed(200):.1f} | 55.5 |"
    ) in text
    assert os.path.isfile(figure)
    # a curve with a differently tuned run has no trial to compare with
    store.write(
        train,
        {"train": {**options, "iterations": 200, "learning_rate": 3e-4}},
        {"curves": {"/episode/success_rate": curve}},
        overwrite=True,
    )
    assert "| train/ppo_unicycle_s0 | – | 51.0 | – |" in "\n".join(budget_section(store, full, figure))


def test_the_budget_experiment_scores_every_learned_policy_on_the_validation_seeds():
    full = ex.BUDGETS["full"]
    cells = ex.experiment_cells("budget", full)
    learned = [row for row in ex.ROWS if row.learned and not row.filtered]
    assert len(cells) == len(ex.ROBOT_MODELS) * len(learned) * full.train_seeds
    assert {c.case for c in cells} == {ex.VALIDATION_CASE} and all(c.needs for c in cells)
    cell = ex.Cell("eval", "unicycle", row="cvar_bf", case=ex.VALIDATION_CASE, seed=1)
    assert cell.id == "eval/cvar_bf_unicycle_s1_validation" and cell in cells
    protocol = spec(ex.Cell("eval", "unicycle", row="cvar_bf", case="default", seed=1), full)
    validation = spec(cell, full)
    assert (validation["seeds"], validation["first_seed"]) == (full.validation_seeds, ex.VALIDATION_FIRST_SEED)
    assert (protocol["seeds"], protocol["first_seed"]) == (full.eval_seeds, ex.EVAL_FIRST_SEED)
    assert validation["world"] == protocol["world"]  # the paper's world, only the seeds differ


def test_recorded_commands_name_paths_from_the_checkout_root(tmp_path):
    from marl_crowd.reproduction.run import portable_path

    (tmp_path / "repo" / ".git").mkdir(parents=True)
    inside = str(tmp_path / "repo" / "docs" / "reproduction")
    assert portable_path(inside) == os.path.join("docs", "reproduction")
    assert portable_path("train/ppo_*_s0") == "train/ppo_*_s0" and portable_path("--root") == "--root"
    assert portable_path(str(tmp_path / "elsewhere")) == str(tmp_path / "elsewhere")  # in no checkout: kept


def test_a_shipped_policy_names_its_training_paths_from_the_checkout_root(tmp_path):
    import torch

    from marl_crowd.policies.actors.export import FORMAT_NAME
    from marl_crowd.policies.files import read_torch_file, save_torch_file
    from marl_crowd.reproduction.run import ship_policy

    (tmp_path / "scratch" / ".git").mkdir(parents=True)
    predictor = str(tmp_path / "scratch" / "runs" / "predictor.pt")
    weights = {"layer.weight": torch.randn(3, 2)}
    save_torch_file(
        {
            "format": FORMAT_NAME,
            "version": 1,
            "method": "ppo",
            "layout": {},
            "actor_cfg": {},
            "obs_dim": 2,
            "num_actions": 2,
            "state_dict": weights,
            "metadata": {"train_config": {"predictor": predictor, "activation": "elu", "seed": 2}, "iteration": 7},
        },
        tmp_path / "policy.pt",
    )
    ship_policy(str(tmp_path / "policy.pt"), str(tmp_path / "shipped.pt"))
    shipped = read_torch_file(tmp_path / "shipped.pt", "robot policy")
    assert shipped["metadata"]["train_config"] == {
        "predictor": os.path.join("runs", "predictor.pt"),
        "activation": "elu",
        "seed": 2,
    }
    assert shipped["metadata"]["iteration"] == 7 and shipped["format"] == FORMAT_NAME
    torch.testing.assert_close(shipped["state_dict"], weights, rtol=0, atol=0)
    save_torch_file({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a robot policy"):  # another kind of file is not shipped
        ship_policy(str(tmp_path / "other.pt"), str(tmp_path / "shipped_other.pt"))
    assert not (tmp_path / "shipped_other.pt").exists()


def test_single_integrator_cells_train_with_the_codes_heading_and_unicycle_cells_as_before():
    full = ex.BUDGETS["full"]
    for model, heading in (("single_integrator", "code"), ("unicycle", None)):
        tune = ex.tuning_cells("ppo", model)[0]
        assert spec(tune, full)["train"].get("robot_heading") == heading
    # a tuning result recorded before the option was part of the spec is stale
    tune = ex.tuning_cells("ppo", "single_integrator")[0]
    old = {k: v for k, v in spec(tune, full)["train"].items() if k != "robot_heading"}
    assert old != spec(tune, full)["train"]


def test_retraining_a_policy_makes_its_evaluations_stale_and_nothing_else(tmp_path):
    from marl_crowd.reproduction.run import policy_digest

    store, full = ResultStore(str(tmp_path)), ex.BUDGETS["full"]
    train = ex.train_cell("ppo", "single_integrator", 0)
    cell = ex.Cell("eval", "single_integrator", row="ppo", case="default", seed=0, needs=(train.id,))
    assert policy_digest(cell, store) is None and spec(cell, full, store)["policy_sha256"] is None
    os.makedirs(os.path.dirname(store.policy_path(train)))
    with open(store.policy_path(train), "wb") as f:
        f.write(b"first policy")
    store.write(cell, spec(cell, full, store), {"summary": {}})
    # done by its digest even though the policy's train cell has no current result (its tuning has not run)
    assert status(train, full, store) == "blocked" and status(cell, full, store) == "done"
    assert spec(cell, full, store)["policy_sha256"] == hashlib.sha256(b"first policy").hexdigest()
    for tune in ex.tuning_cells("ppo", "single_integrator"):
        store.write(tune, spec(tune, full), {"summary": {"success_rate": {"mean": 50.0, "std": 1.0}}})
    with open(store.policy_path(train), "wb") as f:
        f.write(b"re-trained policy")
    assert status(cell, full, store) == "stale" and status(train, full, store) == "todo"
    other = ex.Cell("eval", "single_integrator", row="cbf_qp", case="default")  # a controller row: no digest
    assert "policy_sha256" not in spec(other, full, store)


def test_a_run_made_with_other_settings_is_not_resumed_into_a_cell(tmp_path):
    import dataclasses

    from marl_crowd.reproduction.run import check_resumable
    from marl_crowd.training import TrainConfig

    cell = ex.tuning_cells("ppo", "single_integrator")[0]
    options = train_options(cell, SMOKE)
    config = TrainConfig(
        method="ppo",
        num_envs=options["num_envs"],
        steps_per_env=options["steps_per_env"],
        iterations=options["iterations"],
        seed=0,
        save_interval=options["save_interval"],
        world={"robot_model": "single_integrator", "robot_heading": "code"},
    )
    (tmp_path / "config.json").write_text(json.dumps(dataclasses.asdict(config)))
    check_resumable(str(tmp_path), {**options, "iterations": 999})  # the total may differ: it is the cell's
    with pytest.raises(ValueError, match="learning_rate 0.001 there, 0.0001 here"):
        check_resumable(str(tmp_path), {**options, "learning_rate": 1e-4})
    config.world.pop("robot_heading")  # made before the sweep set it: whatever the default was that day
    (tmp_path / "config.json").write_text(json.dumps(dataclasses.asdict(config)))
    with pytest.raises(ValueError, match="robot_heading not given there, 'code' here"):
        check_resumable(str(tmp_path), options)


def test_the_report_lists_training_results_made_with_other_settings(tmp_path):
    from marl_crowd.reproduction.report import not_current_section

    store, full = ResultStore(str(tmp_path)), ex.BUDGETS["full"]
    tune = ex.tuning_cells("cvar_bf", "single_integrator")[0]
    stale = dict(spec(tune, full))
    stale["train"] = {k: v for k, v in stale["train"].items() if k != "robot_heading"}
    store.write(tune, stale, {"summary": {}})
    assert f"* `{tune.id}` (stale)" in not_current_section(store, full)
    store.write(tune, spec(tune, full), {"summary": {}}, overwrite=True)
    assert not_current_section(store, full)[0].startswith("None")


def test_the_selection_rule_takes_the_highest_validation_sr_and_the_earliest_of_equals():
    from marl_crowd.checkpoint_scores import best_score

    def scores(*rates):
        return [{"iteration": 25 * k, "summary": {"success_rate": {"mean": sr}}} for k, sr in enumerate(rates)]

    assert best_score(scores(50.0, 70.0, 60.0)) == 1
    assert best_score(scores(70.0, 60.0, 70.0)) == 0  # equals: the earliest
    assert best_score(scores(10.0, 20.0, 30.0)) == 2  # the last when it is best: the fixed budget's policy
    with pytest.raises(ValueError, match="no checkpoint scores"):
        best_score([])


def test_a_select_cell_ships_its_runs_best_checkpoint_and_scores_it_with_the_protocol(tmp_path):
    """A smoke training run (real training, the tuning results stood in for), then its select cell:
    every checkpoint scored on the validation seeds, the best shipped apart from the run's policy,
    evaluated on the reported seeds; the run's last checkpoint scores as its final policy does."""
    import numpy as np

    from marl_crowd.checkpoint_scores import best_score
    from marl_crowd.evaluation import evaluate
    from marl_crowd.reproduction.report import selection_table

    store, runs = ResultStore(str(tmp_path / "results")), str(tmp_path / "runs")
    train = ex.train_cell("ppo", "single_integrator", 0, SMOKE)
    for trial in ex.experiment_cells("tuning", SMOKE):
        if trial.id in train.needs:
            store.write(
                trial, spec(trial, SMOKE), {"summary": {"success_rate": {"mean": 50.0 - trial.trial, "std": 1}}}
            )
    select = next(c for c in ex.experiment_cells("selection", SMOKE) if c.id == "select/ppo_single_integrator_s0")
    assert select.needs == (train.id,) and status(select, SMOKE, store) == "blocked"
    fixed = ex.Cell("eval", "single_integrator", row="ppo", case="default", seed=0, needs=(train.id,))
    validation = ex.Cell("eval", "single_integrator", row="ppo", case=ex.VALIDATION_CASE, seed=0, needs=(train.id,))
    assert run_cells([train, fixed, validation, select], SMOKE, store, runs).done == 4
    result = store.read(select)
    scores = result["checkpoints"]
    assert [s["iteration"] for s in scores] == [0, SMOKE.iterations - 1]  # every saved checkpoint
    as_ranked = [{"summary": {"success_rate": s["validation"]["success_rate"]}} for s in scores]
    assert result["chosen"]["iteration"] == scores[best_score(as_ranked)]["iteration"]
    # the last checkpoint is the run's final policy: its validation score is the budget experiment's
    last = scores[-1]["validation"]["success_rate"]
    assert last == {k: store.read(validation)["summary"]["success_rate"][k] for k in last}
    # the chosen checkpoint is shipped beside, not over, the run's policy, and scores as recorded
    shipped = os.path.join(store.root, result["policy"])
    assert shipped != store.policy_path(train) and os.path.isfile(store.policy_path(train))
    again = evaluate(
        shipped,
        seeds=SMOKE.eval_seeds,
        episodes=SMOKE.eval_episodes,
        first_seed=ex.EVAL_FIRST_SEED,
        robot_model="single_integrator",
        reward_set="paper_code",
    )
    assert again["summary"]["success_rate"]["mean"] == result["summary"]["success_rate"]["mean"]
    assert [r["seed"] for r in result["runs"]] == [r["seed"] for r in store.read(fixed)["runs"]]
    assert status(select, SMOKE, store) == "done"
    # a run folder whose last checkpoint is not the shipped policy (another run) is refused
    from marl_crowd.policies.actors.export import read_policy_content
    from marl_crowd.policies.files import save_torch_file
    from marl_crowd.reproduction.run import check_same_run

    check_same_run(store.policy_path(train), store.policy_path(train), "the run")
    other = read_policy_content(store.policy_path(train))
    name = next(iter(other["state_dict"]))
    other["state_dict"][name] = other["state_dict"][name] + 1e-3
    save_torch_file(other, str(tmp_path / "other.pt"))
    with pytest.raises(ValueError, match="the folder holds another run"):
        check_same_run(str(tmp_path / "other.pt"), store.policy_path(train), "the run")
    text, data = selection_table(store, SMOKE)
    assert "| Vanilla RL |" in text and data["single_integrator/ppo"]["seeds"] == [0]
    expected = np.mean([r["success_rate"] for r in result["runs"]]) - np.mean(
        [r["success_rate"] for r in store.read(fixed)["runs"]]
    )
    assert data["single_integrator/ppo"]["paired"]["difference"] == pytest.approx(expected)


def test_a_select_cell_without_its_runs_folder_fails_naming_it(tmp_path):
    store, runs = ResultStore(str(tmp_path / "results")), str(tmp_path / "runs")
    train = ex.train_cell("ppo", "single_integrator", 0, SMOKE)
    for trial in ex.experiment_cells("tuning", SMOKE):
        if trial.id in train.needs:
            store.write(trial, spec(trial, SMOKE), {"summary": {"success_rate": {"mean": 50.0, "std": 1}}})
    store.write(train, spec(train, SMOKE, store), {"policy": "policies/ppo_single_integrator_s0.pt"})
    select = next(c for c in ex.experiment_cells("selection", SMOKE) if c.id == "select/ppo_single_integrator_s0")
    assert status(select, SMOKE, store) == "todo"
    assert run_cells([select], SMOKE, store, runs).failed == [select.id]
    error = store.failures()[select.id]
    assert os.path.join(runs, train.id) in error and "holds none" in error
    assert "selection" not in ex.DEFAULT_EXPERIMENTS  # a fresh checkout's sweep does not try them
