"""The reproduction's report: Tables I and II and the density figure from the finished cells, each
beside the paper's values, as Markdown, JSON and PNG.

A learned row is aggregated over its training seeds: the mean of the per-seed means, ``±`` the
evaluation spread (the root-mean-square of the per-seed standard deviations over evaluation
runs, comparable to the paper's ±), and the spread over training seeds in brackets. Every cell
carries the 95 % bootstrap interval of its mean in braces, resampling training seeds and then
evaluation runs (:func:`marl_crowd.uncertainty.bootstrap_ci`), and each table of Table I ends with
the paired test of the proposed method against its best baseline (:func:`paired_line`). Cells not
run yet are ``–``; the report says how many cells each table holds.
"""

from __future__ import annotations

import json
import math
import os
from typing import TYPE_CHECKING, Any

import numpy as np

from marl_crowd.evaluation import format_interval, label
from marl_crowd.metrics import SOCIAL_METRICS
from marl_crowd.policies.files import write_json_file, write_text_file
from marl_crowd.reproduction.experiment import (
    ABLATED_METHOD,
    CELL_KINDS,
    DENSITIES,
    DIAGNOSTIC_CASES,
    EXPERIMENTS,
    ROBOT_MODELS,
    ROW_BY_NAME,
    ROWS,
    TABLE_II_CASES,
    VALIDATION_CASE,
    Budget,
    Cell,
    all_cells,
    experiment_cells,
    required,
    table_ii_rows,
)
from marl_crowd.reproduction.paper import (
    DENSITY_FIGURE_CLAIM,
    RUNTIME_FIGURE_CLAIM,
    TABLE_I,
    TABLE_I_METRICS,
    TABLE_II,
    TABLE_II_METRICS,
)
from marl_crowd.reproduction.store import ResultStore
from marl_crowd.uncertainty import bootstrap_ci, paired_test

if TYPE_CHECKING:  # matplotlib is imported where a figure is drawn
    from matplotlib.artist import Artist

CASE_LABELS = {
    "ood_orca": "I (ORCA pedestrians)",
    "ood_dense": "II (30 pedestrians)",
    "ood_large": "III (radius 0.5 m)",
    "ood_large_held": "III, unseen inputs held*",
}
FAMILY_COLOURS = {"Opt.": "tab:green", "RL": "goldenrod", "RL+Opt.": "tab:red", "bound": "black"}


def aggregate(results: list[dict[str, Any]], metric: str) -> dict[str, Any] | None:
    """Mean, evaluation std and training-seed std of ``metric`` over the results of one row
    (one result per training seed; one result for a controller) that define it (a result saved
    before a requested metric existed has none). None without such results."""
    values = [
        (r["summary"][metric]["mean"], r["summary"][metric]["std"])
        for r in results
        if metric in r["summary"] and not math.isnan(r["summary"][metric]["mean"])
    ]
    if not values:
        return None
    means = [m for m, _ in values]
    mean = sum(means) / len(means)
    runs = seed_by_run(results, metric)
    interval = bootstrap_ci(runs) if runs is not None and runs.size > 1 else None
    return {
        "mean": mean,
        "std": math.sqrt(sum(s * s for _, s in values) / len(values)),
        "train_std": math.sqrt(sum((m - mean) ** 2 for m in means) / len(means)),
        "seeds": len(values),
        "ci_low": interval.low if interval else None,
        "ci_high": interval.high if interval else None,
    }


def seed_by_run(results: list[dict[str, Any]], metric: str) -> np.ndarray | None:
    """(S, R) ``metric`` of each training seed's (result's) R evaluation runs, in seed order of the
    runs; None unless every result has the same runs and each defines the metric (a bootstrap and a
    paired test need a full table)."""
    tables = []
    for result in results:
        runs = sorted(result.get("runs", ()), key=lambda run: run["seed"])
        values = [run.get(metric) for run in runs]
        if not values or any(v is None or math.isnan(v) for v in values):
            return None
        tables.append(([run["seed"] for run in runs], values))
    if not tables or any(seeds != tables[0][0] for seeds, _ in tables):
        return None
    return np.array([values for _, values in tables], dtype=np.float64)


def row_results(store: ResultStore, row: str, robot_model: str, case: str) -> list[dict[str, Any]]:
    """The saved eval results of one row in one case (one per training seed)."""
    prefix, suffix = f"eval/{row}_{robot_model}", f"_{case}"
    return [
        r
        for cell, r in store.results("eval").items()
        if cell.startswith(prefix) and cell.endswith(suffix) and _row_of(cell, robot_model) == row
    ]


def _row_of(cell_id: str, robot_model: str) -> str:
    return cell_id.split("/", 1)[1].split(f"_{robot_model}", 1)[0]


def _fmt(entry: dict[str, Any] | None, paper: tuple[float, float] | None, digits: int, learned: bool = False) -> str:
    ours = "–" if entry is None else f"{entry['mean']:.{digits}f} ± {entry['std']:.{digits}f}"
    if entry is not None and entry["seeds"] > 1:
        ours += f" [{entry['train_std']:.{digits}f}, {entry['seeds']} seeds]"
    elif entry is not None and learned:  # (on its first metric) a learned row with one training seed so far
        ours += " [1 seed]"
    if entry is not None:
        ours += format_interval(entry, digits)
    return ours if paper is None else f"{ours} ({paper[0]:.{digits}f})"


def paired_line(store: ResultStore, robot_model: str, case: str = "default") -> str:
    """The paired test of the proposed method's SR against the best baseline's (the highest mean SR
    of the other rows, the privileged bound left out) on the shared evaluation runs, learned rows
    averaged over their training seeds (:func:`marl_crowd.uncertainty.paired_test`); a sentence,
    empty until both have run on the same seeds."""
    proposed = seed_by_run(row_results(store, ABLATED_METHOD, robot_model, case), "success_rate")
    if proposed is None:
        return ""
    baselines = {}
    for row in ROWS:
        if row.name == ABLATED_METHOD or row.family == "bound":
            continue
        runs = seed_by_run(row_results(store, row.name, robot_model, case), "success_rate")
        if runs is not None and runs.shape[1] == proposed.shape[1]:
            baselines[row] = runs
    if not baselines:
        return ""
    best, runs = max(baselines.items(), key=lambda item: item[1].mean())
    test = paired_test(proposed, runs)
    verdict = "significant at 5 %" if test.p_value < 0.05 else "not significant at 5 %"
    return (
        f"Paired test, SR: {ROW_BY_NAME[ABLATED_METHOD].label} minus {best.label} (the best baseline) = "
        f"{test.difference:+.1f} pp over the {test.runs} shared evaluation runs, two-sided sign-flip "
        f"p = {test.p_value:.3g} ({verdict})."
    )


def _digits(metric: str) -> int:
    return 1 if metric in ("success_rate", "collision_rate") else 2


def table_i(store: ResultStore) -> tuple[str, dict[str, Any]]:
    """Markdown and data of Table I (default world, both robots, every row)."""
    lines, data = [], {}
    for model in ROBOT_MODELS:
        lines += [
            f"### {model.replace('_', ' ')}",
            "",
            "| family | method | " + " | ".join(label(m) for m in TABLE_I_METRICS) + " |",
            "|---|---|" + "---:|" * len(TABLE_I_METRICS),
        ]
        for row in ROWS:
            results = row_results(store, row.name, model, "default")
            paper = TABLE_I[model].get(row.name, {})
            entries = {m: aggregate(results, m) for m in TABLE_I_METRICS} if results else {}
            data[f"{model}/{row.name}"] = {"ours": entries, "paper": paper}
            cells = [
                _fmt(entries.get(m), paper.get(m), _digits(m), row.learned and m == TABLE_I_METRICS[0])
                for m in TABLE_I_METRICS
            ]
            lines.append(f"| {row.family} | {row.label} | " + " | ".join(cells) + " |")
        lines.append("")
        paired = paired_line(store, model)
        if paired:
            lines += [paired, ""]
    return "\n".join(lines), data


def social_table(store: ResultStore) -> tuple[str, dict[str, Any]]:
    """Markdown and data of the social-navigation metrics (``docs/metrics.md``) of Table I's cells
    (default world, both robots, every row), from the cells that recorded them."""
    units = {name: metric.unit for name, metric in SOCIAL_METRICS.items()}
    headers = [f"{m.label} ({units[name]})" if units[name] else str(m.label) for name, m in SOCIAL_METRICS.items()]
    lines, data = [], {}
    for model in ROBOT_MODELS:
        rows = []
        for row in ROWS:
            results = [r for r in row_results(store, row.name, model, "default") if "path_length" in r["summary"]]
            if not results:
                continue
            entries = {m: aggregate(results, m) for m in SOCIAL_METRICS}
            data[f"{model}/{row.name}"] = entries
            cells = [_fmt(entries[m], None, 2, row.learned and m == "path_length") for m in SOCIAL_METRICS]
            rows.append(f"| {row.family} | {row.label} | " + " | ".join(cells) + " |")
        if rows:
            header = "| family | method | " + " | ".join(headers) + " |"
            lines += [f"### {model.replace('_', ' ')}", "", header, "|---|---|" + "---:|" * len(headers), *rows, ""]
    if not lines:
        lines = [
            "No evaluation cell has recorded the social metrics yet: cells evaluated from this version on do "
            "(the cells made before keep their results).",
            "",
        ]
    return "\n".join(lines), data


def table_ii(store: ResultStore) -> tuple[str, dict[str, Any]]:
    """Markdown and data of Table II (single integrator, OOD cases I-III)."""
    lines = [
        "| case | method | " + " | ".join(label(m) for m in TABLE_II_METRICS) + " |",
        "|---|---|" + "---:|" * len(TABLE_II_METRICS),
    ]
    data = {}
    for case in TABLE_II_CASES:
        for name in table_ii_rows(case):
            results = row_results(store, name, "single_integrator", case)
            paper = TABLE_II[DIAGNOSTIC_CASES.get(case, (case,))[0]][name]
            entries = {m: aggregate(results, m) for m in TABLE_II_METRICS} if results else {}
            data[f"{case}/{name}"] = {"ours": entries, "paper": paper}
            cells = [
                _fmt(entries.get(m), paper.get(m), _digits(m), ROW_BY_NAME[name].learned and m == TABLE_II_METRICS[0])
                for m in TABLE_II_METRICS
            ]
            lines.append(f"| {CASE_LABELS[case]} | {ROW_BY_NAME[name].label} | " + " | ".join(cells) + " |")
    note = (
        "\n\\* A diagnostic of case III, not a case of the paper (its values repeated): the learned policies' "
        "observation normaliser holds the pedestrian radius, which never varied in training, at its training "
        "value (`hold_unseen_inputs`), so the network meets the larger pedestrians without a 10-sigma input "
        "(rsl-rl divides by std + 0.01); the safety layers and filters read the true radius.\n"
    )
    return "\n".join(lines) + "\n" + note, data


def density(store: ResultStore) -> dict[str, dict[str, list[float | None]]]:
    """SR (%) per row for each pedestrian count of :data:`DENSITIES`, per robot model (None where
    the cell has not run)."""
    curves: dict[str, dict[str, list[float | None]]] = {}
    for model in ROBOT_MODELS:
        curves[model] = {}
        for row in ROWS:
            values = []
            for n in DENSITIES:
                entry = aggregate(
                    row_results(store, row.name, model, "default" if n == 20 else f"density_{n}"), "success_rate"
                )
                values.append(None if entry is None else entry["mean"])
            if any(v is not None for v in values):
                curves[model][row.name] = values
    return curves


def plot_density(curves: dict[str, dict[str, list[float | None]]], path: str) -> None:
    """SR versus pedestrians, one panel per robot model, coloured by family as the paper's figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(ROBOT_MODELS), figsize=(12, 4.2), sharey=True)
    styles = ["-", "--", ":", "-."]
    for ax, model in zip(axes, ROBOT_MODELS, strict=True):
        seen: dict[str, int] = {}
        for name, values in curves[model].items():
            row = ROW_BY_NAME[name]
            k = seen.get(row.family, 0)
            seen[row.family] = k + 1
            points = [(n, v) for n, v in zip(DENSITIES, values, strict=True) if v is not None]
            ax.plot(
                *zip(*points, strict=True),
                marker="o",
                ms=3,
                color=FAMILY_COLOURS[row.family],
                ls=styles[k % len(styles)],
                lw=2.2 if name == "cvar_bf" else 1.2,
                label=row.label,
            )
        ax.set(title=model.replace("_", " "), xlabel="pedestrians", xticks=DENSITIES)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("SR (%)")
    handles: dict[str, Artist] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="center right", fontsize=7)
    fig.tight_layout(rect=(0, 0, 0.8, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def tuning_table(store: ResultStore, budget: Budget) -> str:
    """Markdown of the tuning trials: validation SR and CR per trial, the best of each method in bold."""
    results = store.results("tune")
    if not results:
        return "No tuning trial has run yet.\n"
    lines = [
        f"{budget.tune_iterations} iterations x {budget.num_envs} x {budget.steps_per_env} steps per trial, "
        f"validation seeds 2000..{2000 + budget.validation_seeds - 1} x {budget.eval_episodes} episodes. "
        "In bold the best trial of each method: once all of a method's trials have run, its training "
        "cells train with that trial's options."
        + (
            f" After the hand-listed trials, {budget.search_trials} per method whose options Optuna's TPE "
            "sampled from the trials before (docs/cluster.md)."
            if budget.search_trials
            else ""
        ),
        "",
    ]
    for model in ROBOT_MODELS:
        cells = [c for c in experiment_cells("tuning", budget) if c.robot_model == model and c.id in results]
        if not cells:
            continue
        lines += [
            f"{model.replace('_', ' ')}:",
            "",
            "| method | trial | options | SR (%) | CR (%) | env-steps/s |",
            "|---|---:|---|---:|---:|---:|",
        ]
        for method in dict.fromkeys(c.method for c in cells):
            mine = [c for c in cells if c.method == method]
            best = max(mine, key=lambda c: results[c.id]["summary"]["success_rate"]["mean"])
            for c in sorted(mine, key=lambda c: required(c.trial, f"the trial of {c.id}")):
                r = results[c.id]
                cr = r["summary"]["collision_rate"]
                speed = r.get("env_steps_per_second")
                # a search trial's options are what it recorded (sampled from the trials before it)
                trial = r["trial"] if c.sampled else c.trial_options
                options = ", ".join(f"{k}={_option(v)}" for k, v in trial.items()) or "defaults"
                text = _fmt(aggregate([r], "success_rate"), None, 1)
                lines.append(
                    f"| {method} | {c.trial} | {options} | {f'**{text}**' if c is best else text} | "
                    f"{cr['mean']:.1f} | {'–' if speed is None else f'{speed:,.0f}'} |"
                )
        lines.append("")
    return "\n".join(lines)


def _option(value: Any) -> str:
    """A trial's option as the tuning table prints it: a list (a JSON round trip's tuple) as a tuple."""
    return str(tuple(value)) if isinstance(value, list) else str(value)


def ablation_table(store: ResultStore, budget: Budget) -> str:
    """Markdown of the ablations of the proposed method, one short run each, on the protocol's seeds."""
    results = store.results("ablate")
    if not results:
        return "No ablation has run yet (`python scripts/reproduce.py --experiments ablations`).\n"
    lines = [
        f"One training run each (seed 0, {budget.tune_iterations} iterations x {budget.num_envs} x "
        f"{budget.steps_per_env} steps, a tuning trial's budget), evaluated with the protocol "
        f"({budget.eval_seeds} x {budget.eval_episodes} episodes from seed 1000). Every variant trains with "
        f"the options of {ABLATED_METHOD}'s best tuning trial of its robot model, then its own.",
        "",
    ]
    metrics = (
        "success_rate",
        "collision_rate",
        "timeout_rate",
        "traj_time",
        "infeasible_rate",
        "mean_beta",
        "mean_delta_r",
    )
    for model in ROBOT_MODELS:
        cells = [c for c in experiment_cells("ablations", budget) if c.robot_model == model and c.id in results]
        if not cells:
            continue
        lines += [
            f"{model.replace('_', ' ')}:",
            "",
            "| variant | method, options | SR (%) | CR (%) | TR (%) | Traj. Time (s) | QP infeas. (%) | Σβ | ΔR (m) |",
            "|---|---|" + "---:|" * len(metrics),
        ]
        for c in cells:
            summary = results[c.id]["summary"]
            method, options = c.ablation
            described = ", ".join([method, *(f"{k}={v}" for k, v in options.items())])
            values = []
            for metric in metrics:
                entry = summary.get(metric)
                values.append(
                    "–"
                    if not entry or entry["mean"] is None
                    else _fmt(aggregate([results[c.id]], metric), None, _digits(metric))
                )
            lines.append(f"| {c.variant} | {described} | " + " | ".join(values) + " |")
        lines.append("")
    return "\n".join(lines)


def selection_table(store: ResultStore, budget: Budget) -> tuple[str, dict[str, Any]]:
    """Markdown and data of the checkpoint-selection protocol beside the fixed budget: per learned
    row, Table I's SR (each run's last policy) and the SR of each run's checkpoint chosen on the
    validation seeds, both on the reported seeds, with the paired test of their difference on the
    training seeds both have, and where along the runs the chosen checkpoints lie."""
    results = store.results("select")
    if not results:
        return "No checkpoint selection has run yet (`python scripts/reproduce.py --experiments selection`).\n", {}
    lines = [
        f"Every checkpoint a training run saved (every 25 of its {budget.iterations} iterations) scored on the "
        f"validation seeds (2000..{2000 + budget.validation_seeds - 1} x {budget.eval_episodes} episodes); the best "
        "(highest SR, the earliest of equals; the same rule for every method) is evaluated with the protocol "
        "in Table I's world. *Fixed* is Table I's entry (each run's last policy) over the same training seeds, "
        "*selected − fixed* its paired sign-flip test on the shared evaluation runs; *chosen at* lists each "
        "seed's chosen checkpoint (M env steps of the run's total), *last → best val.* each seed's validation "
        "SR of the last checkpoint and of the chosen one.",
        "",
    ]
    data: dict[str, Any] = {}
    cells = [c for c in experiment_cells("selection", budget) if c.id in results]
    for model in ROBOT_MODELS:
        mine = [c for c in cells if c.robot_model == model]
        if not mine:
            continue
        lines += [
            f"{model.replace('_', ' ')}:",
            "",
            "| method | fixed SR (%) | selected SR (%) | selected − fixed | chosen at (M steps) "
            "| last → best val. SR (%) |",
            "|---|---:|---:|---:|---|---|",
        ]
        for row_name in dict.fromkeys(required(c.row, f"the row of {c.id}") for c in mine):
            selected = {required(c.seed, f"the seed of {c.id}"): results[c.id] for c in mine if c.row == row_name}
            fixed_by_seed = {
                seed: found
                for seed in sorted(selected)
                if (found := store.read(Cell("eval", model, row=row_name, case="default", seed=seed))) is not None
            }
            seeds = list(fixed_by_seed)
            fixed = list(fixed_by_seed.values())
            chosen = [selected[seed] for seed in seeds]
            entries = {
                "fixed": aggregate(fixed, "success_rate") if fixed else None,
                "selected": aggregate(chosen, "success_rate") if chosen else None,
            }
            a, b = seed_by_run(chosen, "success_rate"), seed_by_run(fixed, "success_rate")
            test = paired_test(a, b) if a is not None and b is not None and a.shape == b.shape else None
            where, val = [], []
            for seed in seeds:
                result, scores = selected[seed], selected[seed]["checkpoints"]
                where.append(f"{result['chosen']['env_steps'] / 1e6:.1f} / {scores[-1]['env_steps'] / 1e6:.1f}")
                best = next(s for s in scores if s["iteration"] == result["chosen"]["iteration"])
                last_sr, best_sr = (s["validation"]["success_rate"]["mean"] for s in (scores[-1], best))
                val.append(f"{last_sr:.1f} → {best_sr:.1f}")
            paired = "–" if test is None else f"{test.difference:+.1f} pp, p = {test.p_value:.3g}"
            lines.append(
                f"| {ROW_BY_NAME[row_name].label} | {_fmt(entries['fixed'], None, 1, True)} | "
                f"{_fmt(entries['selected'], None, 1, True)} | {paired} | {'; '.join(where) or '–'} | "
                f"{'; '.join(val) or '–'} |"
            )
            data[f"{model}/{row_name}"] = {
                **entries,
                "seeds": seeds,
                "paired": None if test is None else test._asdict(),
                "chosen_env_steps": [selected[seed]["chosen"]["env_steps"] for seed in seeds],
            }
        lines.append("")
    return "\n".join(lines), data


#: Iterations the training curves are averaged over in the budget section (a training iteration's
#: SR counts only the few episodes that ended in it).
CURVE_SMOOTHING = 25

SUCCESS_CURVE = "/episode/success_rate"


def _smoothed(points: list[list[float]]) -> list[tuple[float, float]]:
    """(M steps, trailing mean over :data:`CURVE_SMOOTHING` iterations) of a curve [[step, value]]."""
    values = [v for _, v in points]
    return [
        (step / 1e6, sum(values[max(0, i + 1 - CURVE_SMOOTHING) : i + 1]) / min(i + 1, CURVE_SMOOTHING))
        for i, (step, _) in enumerate(points)
    ]


def _options(train_spec: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in train_spec.items() if k not in ("iterations", "seed")}


def budget_runs(store: ResultStore, budget: Budget) -> list[dict[str, Any]]:
    """Per training cell (by robot model, method, seed): its smoothed training SR curve and, where a tuning trial ran
    the same options for fewer iterations, that trial's curve and validation SR. With seed 0 the
    trial is the first part of the same run (the curves are the same to the bit)."""
    trains, tunes, evals = store.results("train"), store.results("tune"), store.results("eval")
    runs = []
    methods = [row.method for row in ROWS if row.learned]
    cells = sorted(
        (c for c in all_cells(budget, EXPERIMENTS) if c.kind == "train"),
        key=lambda c: (ROBOT_MODELS.index(c.robot_model), methods.index(c.method), c.seed),
    )
    for cell in cells:
        result = trains.get(cell.id)
        if result is None or SUCCESS_CURVE not in (result.get("curves") or {}):
            continue
        trial = next(
            (
                t
                for t in tunes.values()
                if t["spec"]["train"]["method"] == cell.method
                and t["spec"]["train"]["robot_model"] == cell.robot_model
                and _options(t["spec"]["train"]) == _options(result["spec"]["train"])
            ),
            None,
        )
        own = {
            case: evals.get(Cell("eval", cell.robot_model, row=cell.method, case=case, seed=cell.seed).id)
            for case in ("default", VALIDATION_CASE)
        }
        sr = {case: r and r["summary"]["success_rate"]["mean"] for case, r in own.items()}
        runs.append(
            {
                "cell": cell,
                "curve": _smoothed(result["curves"][SUCCESS_CURVE]),
                "trial": trial
                and {
                    "cell": trial["cell"],
                    "seed": trial["spec"]["train"]["seed"],
                    "curve": _smoothed(trial["curves"][SUCCESS_CURVE]),
                    "validation_sr": trial["summary"]["success_rate"]["mean"],
                },
                "sr": sr["default"],
                "validation_sr": sr[VALIDATION_CASE],
            }
        )
    return runs


def budget_section(store: ResultStore, budget: Budget, path: str) -> list[str]:
    """Markdown (and ``path``, a PNG) of the training SR curves against the tuning trials' budget:
    whether the table's longer runs end above or below where their tuning trial stopped."""
    runs = budget_runs(store, budget)
    if not runs:
        return ["No training cell has run yet.", ""]
    lines = [
        f"![training curves]({os.path.basename(path)}) Training-episode SR (%, the stochastic policy on "
        f"training crowds, mean over the last {CURVE_SMOOTHING} iterations) of every training cell; dashed, the "
        "tuning trial with the same options, which for seed 0 is the same run stopped early. A policy is "
        "the run's last iteration, whichever budget. Validation SR: the tuning trial's policy and the "
        "cell's final one on the same episodes (the validation seeds); for seed 0, one run at two budgets.",
        "",
        "| training cell | trial's validation SR | final policy's validation SR | curve at the trial's end | "
        "curve peak (at M steps) | curve at the end | SR (protocol) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    number = lambda value: "–" if value is None else f"{value:.1f}"  # noqa: E731
    for run in runs:
        curve, trial = run["curve"], run["trial"]
        peak = max(curve, key=lambda point: point[1])
        at_trial = "–"
        if trial is not None:
            trial_end = trial["curve"][-1][0]
            at_trial = f"{min(curve, key=lambda point: abs(point[0] - trial_end))[1]:.1f}"
        lines.append(
            f"| {run['cell'].id} | {number(trial and trial['validation_sr'])} | "
            f"{number(run['validation_sr'])} | {at_trial} | {peak[1]:.1f} ({peak[0]:.1f}) | "
            f"{curve[-1][1]:.1f} | {number(run['sr'])} |"
        )
    plot_budget(runs, path)
    return [*lines, ""]


def plot_budget(runs: list[dict[str, Any]], path: str) -> None:
    """One panel per (robot model, method) with a training cell: its seeds' curves, the trial dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = list(dict.fromkeys((run["cell"].robot_model, run["cell"].method) for run in runs))
    columns = min(len(panels), 5)
    rows = math.ceil(len(panels) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 2.6 * rows), sharey=True, squeeze=False)
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    for ax, (model, method) in zip(axes.flat, panels, strict=False):
        for run in (r for r in runs if (r["cell"].robot_model, r["cell"].method) == (model, method)):
            ax.plot(*zip(*run["curve"], strict=True), lw=1.2, label=f"s{run['cell'].seed}")
            if run["trial"] is not None and run["cell"].seed == run["trial"]["seed"]:
                ax.plot(*zip(*run["trial"]["curve"], strict=True), color="black", ls="--", lw=0.9, label="trial")
        ax.set(title=f"{method}, {model.replace('_', ' ')}", xlabel="M env steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    for ax in axes[:, 0]:
        ax.set_ylabel("training SR (%)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def runtime_section(root: str) -> list[str]:
    """The runtime figure's table (``runtime.json``, written by ``scripts/bench_cvar.py``), or a line
    saying it has not run."""
    path = os.path.join(root, "runtime.json")
    if not os.path.isfile(path):
        return ["Not run yet (`python scripts/reproduce.py` makes it once).", ""]
    with open(path) as f:
        data = json.load(f)
    methods = list(data["us_per_robot_step"])
    lines = [
        f"![CVaR runtime](runtime.png) µs per robot-step to build the CVaR-BF rows, batch {data['batch']}, "
        f"{data['threads']} thread(s). The paper: {RUNTIME_FIGURE_CLAIM}.",
        "",
        "| obstacles | " + " | ".join(methods) + " |",
        "|---:|" + "---:|" * len(methods),
    ]
    for i, k in enumerate(data["obstacles"]):
        lines.append(f"| {k} | " + " | ".join(f"{data['us_per_robot_step'][m][i]:.2f}" for m in methods) + " |")
    return [*lines, ""]


def cell_seconds(cell: Cell, result: dict[str, Any]) -> float | None:
    """Wall-clock seconds ``cell`` took, from its saved result: training (when its run was made in
    one call, not resumed) plus evaluation. None when the result cannot say."""
    if cell.kind in ("eval", "select"):
        return result.get("wall_seconds")
    if result.get("resumed_from_iteration", 0) != 0 or "wall_seconds_this_call" not in result:
        return None
    return result["wall_seconds_this_call"] + result.get("eval_wall_seconds", 0.0)


def compute_estimate(store: ResultStore, budget: Budget) -> dict[str, dict[str, float]]:
    """Per cell kind: cells done and left (failed cells are neither), hours measured, and hours the
    cells left would take, estimated from the finished ones: a training run from its method's
    measured env-steps/s on that robot model (its training runs', else its short runs'; an
    ablation's variant without one from the proposed method's), an evaluation from the same row's
    evaluations, else its method's evaluations of short runs (scaled to the protocol's episodes),
    else the robot model's."""
    cells = all_cells(budget, EXPERIMENTS)
    results = {kind: store.results(kind) for kind in CELL_KINDS}
    failed = store.failures()
    measured: dict[tuple, list[float]] = {}
    for cell in cells:
        result = results[cell.kind].get(cell.id)
        if result is None:
            continue
        if cell.kind == "eval":
            keys, value = [("eval", cell.row, cell.robot_model), ("eval", cell.robot_model)], result["wall_seconds"]
        elif cell.kind == "select":
            keys, value = [("select", cell.row, cell.robot_model), ("select", cell.robot_model)], result["wall_seconds"]
        else:
            keys = [(f"{cell.kind} steps/s", cell.method, cell.robot_model), ("steps/s", cell.method, cell.robot_model)]
            value = result.get("env_steps_per_second")
            if cell.kind != "train":  # a short run's evaluation: validation seeds (tune) or the protocol's
                seeds = budget.validation_seeds if cell.kind == "tune" else budget.eval_seeds
                measured.setdefault(("eval episode", cell.method, cell.robot_model), []).append(
                    result["eval_wall_seconds"] / (seeds * budget.eval_episodes)
                )
        for key in keys if value is not None else ():
            measured.setdefault(key, []).append(value)

    def mean(*keys: tuple) -> float | None:
        for key in keys:
            if measured.get(key):
                return sum(measured[key]) / len(measured[key])
        return None

    def training(method: str, robot_model: str, iterations: int) -> float | None:
        # a method's training runs use its chosen trial's options: their speed first, else its short runs'
        speed = mean(
            ("train steps/s", method, robot_model),
            ("steps/s", method, robot_model),
            ("steps/s", ABLATED_METHOD, robot_model),
        )
        return None if speed is None else iterations * budget.num_envs * budget.steps_per_env / speed

    def estimate(cell: Cell) -> float | None:
        if cell.kind == "train":
            return training(required(cell.method, f"the method of {cell.id}"), cell.robot_model, budget.iterations)
        if cell.kind in ("tune", "ablate"):
            seeds = budget.validation_seeds if cell.kind == "tune" else budget.eval_seeds
            train = training(
                required(cell.method, f"the method of {cell.id}"), cell.robot_model, budget.tune_iterations
            )
            episode = mean(
                ("eval episode", cell.method, cell.robot_model), ("eval episode", ABLATED_METHOD, cell.robot_model)
            )
            return None if train is None or episode is None else train + episode * seeds * budget.eval_episodes
        if cell.kind == "select":
            return mean(("select", cell.row, cell.robot_model), ("select", cell.robot_model))
        row = cell.table_row
        episode = mean(("eval episode", row.method, cell.robot_model)) if row.learned else None
        return (
            mean(("eval", cell.row, cell.robot_model))
            or (episode * budget.eval_seeds * budget.eval_episodes if episode else None)
            or mean(("eval", cell.robot_model))
        )

    table: dict[str, dict[str, float]] = {}
    for cell in cells:
        entry = table.setdefault(cell.kind, {"done": 0, "left": 0, "hours_done": 0.0, "hours_left": 0.0, "unknown": 0})
        result = results[cell.kind].get(cell.id)
        if result is not None:
            entry["done"] += 1
            entry["hours_done"] += (cell_seconds(cell, result) or estimate(cell) or 0.0) / 3600
        elif cell.id not in failed:
            seconds = estimate(cell)
            entry["left"] += 1
            entry["hours_left"] += (seconds or 0.0) / 3600
            entry["unknown"] += seconds is None
    return table


def compute_section(store: ResultStore, budget: Budget) -> list[str]:
    """Markdown of :func:`compute_estimate`, and one proposed-method training run's wall-clock."""
    table = compute_estimate(store, budget)
    lines = [
        "Wall-clock on this machine's CPU, each cell on one thread with a second sweep beside it (two "
        "sweeps use its two cores). Cells left are estimated from the finished ones "
        "(`report.compute_estimate`).",
        "",
        "| cells | done | hours done | left | hours left (estimate) |",
        "|---|---:|---:|---:|---:|",
    ]
    for kind, entry in table.items():
        unknown = f" (+{entry['unknown']} not estimable yet)" if entry["unknown"] else ""
        lines.append(
            f"| {kind} | {entry['done']} | {entry['hours_done']:.1f} | {entry['left']} | "
            f"{entry['hours_left']:.1f}{unknown} |"
        )
    done = sum(e["hours_done"] for e in table.values())
    left = sum(e["hours_left"] for e in table.values())
    lines += [
        "",
        f"The whole sweep: {done + left:.0f} core-hours ({done:.0f} done), about {(done + left) / 2:.0f} "
        "hours with two sweeps side by side.",
    ]
    trains = store.results("train")
    seconds = [
        cell_seconds(c, trains[c.id])
        for c in all_cells(budget, EXPERIMENTS)
        if c.kind == "train" and c.method == ABLATED_METHOD and c.id in trains
    ]
    proposed = [s for s in seconds if s is not None]
    if proposed:
        lines.append(
            f"One proposed-method training run ({budget.env_steps / 1e6:.1f} M steps): "
            f"{sum(proposed) / len(proposed) / 60:.0f} min (mean of {len(proposed)})."
        )
    return [*lines, ""]


def not_current_section(store: ResultStore, budget: Budget) -> list[str]:
    """Lines listing the train, tune and ablate cells whose saved result is not what the sweep would
    run now (stale, or blocked on tuning trials being re-made): the tables hold their policies'
    evaluations, made with the settings those cells record."""
    from marl_crowd.reproduction.experiment import EXPERIMENTS, all_cells
    from marl_crowd.reproduction.run import status

    lines = []
    for cell in all_cells(budget, EXPERIMENTS):
        if cell.kind not in ("eval", "select") and store.read(cell) is not None:
            state = status(cell, budget, store)
            if state != "done":
                lines.append(f"* `{cell.id}` ({state})")
    if not lines:
        return ["None: every training, tuning and ablation result is what the sweep runs now.", ""]
    return [
        "These results were made with settings the sweep no longer uses (`python scripts/reproduce.py --list` "
        "says why; `--redo` re-makes them). The tables evaluate the policies they shipped, so a learned row "
        "may mix policies made with old and new settings until they are re-made:",
        "",
        *lines,
        "",
    ]


def write_report(store: ResultStore, budget: Budget) -> list[str]:
    """Write ``README.md`` (both tables and the figure's table), ``results.json``, ``density.png``
    and ``training_curves.png`` (once a training cell has run) under the store's root; returns the
    paths."""
    os.makedirs(store.root, exist_ok=True)
    t1, d1 = table_i(store)
    t2, d2 = table_ii(store)
    t3, d3 = social_table(store)
    t4, d4 = selection_table(store, budget)
    curves = density(store)
    done = store.results("eval")
    trains = store.results("train")
    training_curves = os.path.join(store.root, "training_curves.png")
    commits = sorted({r["provenance"]["commit"] or "?" for r in [*done.values(), *trains.values()]})
    density_lines = []
    for model in ROBOT_MODELS:
        density_lines += [
            f"{model.replace('_', ' ')}:",
            "",
            "| method | " + " | ".join(str(n) for n in DENSITIES) + " |",
            "|---|" + "---:|" * len(DENSITIES),
        ]
        for name, values in curves[model].items():
            density_lines.append(
                f"| {ROW_BY_NAME[name].label} | " + " | ".join("–" if v is None else f"{v:.1f}" for v in values) + " |"
            )
        density_lines.append("")
    text = "\n".join(
        [
            "# Reproduction of the paper's evaluation",
            "",
            f"Budget `{budget.name}`: {budget.description} ({budget.env_steps:,} environment steps per training run, "
            f"{budget.eval_seeds} runs x {budget.eval_episodes} episodes per cell, evaluation seeds from 1000). "
            f"{len(done)} evaluation and {len(trains)} training cells done. Made by `python scripts/reproduce.py"
            f"{'' if budget.name == 'full' else ' --budget ' + budget.name}` at commit(s) {', '.join(commits) or '–'}; "
            "each cell's JSON under `cells/` records its command, commit and date.",
            "",
            "Each entry: ours as mean ± std over evaluation runs (learned rows: [std over training seeds, number of "
            "seeds]), then {the 95 % bootstrap interval of the mean, resampling training seeds and then evaluation "
            "runs}, the paper's mean in parentheses; under each table the paired sign-flip test of the proposed "
            "method's SR against the best baseline's on the shared evaluation runs (`marl_crowd/uncertainty.py`). "
            "SR, CR in %, Traj. Time in s, Min. Dist. in m; Avg. Ret. is "
            "the discounted return in the reward scale of the authors' code (`reward_set=paper_code`, as the paper's "
            "column), whatever reward a policy was trained with.",
            "",
            "## Table I: every method, 20 pedestrians",
            "",
            t1,
            "## Table II: out-of-distribution cases, single integrator",
            "",
            t2,
            "## Social-navigation metrics, Table I's world",
            "",
            "Defined in [`docs/metrics.md`](../metrics.md): path length, efficiency and irregularity over "
            "successful episodes, the others over all; the minimum time to collision over the episodes that came "
            "on a collision course; the pedestrian disturbance only where it was measured (`–` otherwise; the "
            "paper's pedestrians ignore the robot, so it is 0 there).",
            "",
            t3,
            "## SR versus crowd density",
            "",
            f"![SR versus pedestrians](density.png) The paper: {DENSITY_FIGURE_CLAIM}.",
            "",
            *density_lines,
            "## CVaR runtime",
            "",
            *runtime_section(store.root),
            "## Cells made with other settings",
            "",
            *not_current_section(store, budget),
            "## Cells that could not run",
            "",
            *([f"* `{cell}`: {error}" for cell, error in store.failures().items()] or ["None."]),
            "",
            "## Tuning trials",
            "",
            tuning_table(store, budget),
            "## Training budget",
            "",
            *budget_section(store, budget, training_curves),
            "## Checkpoint selection beside the fixed budget",
            "",
            t4,
            "## Ablations of the proposed method",
            "",
            ablation_table(store, budget),
            "## Compute",
            "",
            *compute_section(store, budget),
        ]
    )
    paths = [os.path.join(store.root, name) for name in ("README.md", "results.json", "density.png")]
    write_text_file(text, paths[0])
    write_json_file(
        {"budget": budget.name, "table_i": d1, "table_ii": d2, "social": d3, "density": curves, "selection": d4},
        paths[1],
        indent=1,
    )
    if any(curves[m] for m in ROBOT_MODELS):
        plot_density(curves, paths[2])
    else:
        paths.pop()
    return paths + [training_curves] * bool(trains)
