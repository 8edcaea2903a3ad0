"""The paper's evaluation protocol (§V): independent runs (seeds) x episodes, mean ± std over runs.

Each run is one world batch seeded with its seed, one episode per world, stepped until every
robot episode has ended -- so a whole evaluation is a few hundred batched steps. Reported per run
and aggregated: SR, CR, timeout rate, Avg. Ret. (discounted), Traj. Time and Min. Dist. (over
successful episodes), and for controllers with a safety layer the QP infeasibility rate and the
mean beta (summed over observed obstacles) and Delta R of the steps with an obstacle in view.
Rates are in percent (:mod:`marl_crowd.metrics`). With several robots per world it also reports
the collision rates with robots and with pedestrians apart, the team success rate (every robot of
a world reached its goal) and the makespan (the time the last robot of a successful team
arrived); robots never respawn here (``respawn_robots`` must be off). A metric undefined in some
runs (Traj. Time without a success) is averaged over the runs that define it, and the summary
says how many did.

How sure each number is (:mod:`marl_crowd.uncertainty`): every summary entry carries the 95 %
percentile-bootstrap interval of its mean over the runs (``ci_low``, ``ci_high``), and a table of
several controllers evaluated on the same seeds ends with a paired sign-flip test of each one's
success rate against the best row's (:func:`paired_success_tests`).
"""

from __future__ import annotations

import csv
import io
import math
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tqdm import tqdm

from marl_crowd.config import WorldConfig, world_config
from marl_crowd.controllers import make_controller, observed_agents, policy_world_options
from marl_crowd.kernel_compiles import kernel_compiles
from marl_crowd.metrics import EPISODE_METRICS, EpisodeLog, Metric, summarize, team_summary
from marl_crowd.policies.files import json_text, write_text_files
from marl_crowd.policies.robots import RobotController
from marl_crowd.policies.robots.base import bind_worlds
from marl_crowd.policies.robots.registry import is_policy_file, unfiltered_name
from marl_crowd.uncertainty import LEVEL, bootstrap_ci, paired_test
from marl_crowd.world import CrowdWorld

#: The metrics of worlds of several robots; the markdown table shows them when a result has some.
TEAM_METRICS = ("collision_robot_rate", "collision_pedestrian_rate", "team_success_rate", "makespan")
#: The metrics of worlds with static geometry; the markdown table shows them when a result has some.
GEOMETRY_METRICS = ("collision_static_rate",)
METRICS = (
    "success_rate",
    "collision_rate",
    "timeout_rate",
    "avg_return",
    "traj_time",
    "min_dist",
    "infeasible_rate",
    "mean_beta",
    "mean_delta_r",
    *TEAM_METRICS,
    *GEOMETRY_METRICS,
)
UNITS = {
    "success_rate": "%",
    "collision_rate": "%",
    "timeout_rate": "%",
    "avg_return": "",
    "traj_time": "s",
    "min_dist": "m",
    "infeasible_rate": "%",
    "mean_beta": "",
    "mean_delta_r": "m",
    "collision_robot_rate": "%",
    "collision_pedestrian_rate": "%",
    "team_success_rate": "%",
    "makespan": "s",
    "collision_static_rate": "%",
}
LABELS = {
    "success_rate": "SR",
    "collision_rate": "CR",
    "timeout_rate": "TR",
    "avg_return": "Avg. Ret.",
    "traj_time": "Traj. Time",
    "min_dist": "Min. Dist.",
    "infeasible_rate": "QP infeas.",
    "mean_beta": "β",
    "mean_delta_r": "ΔR",
    "collision_robot_rate": "CR robot",
    "collision_pedestrian_rate": "CR ped.",
    "team_success_rate": "Team SR",
    "makespan": "Makespan",
    "collision_static_rate": "CR static",
}
RESULT_FILES = ("metrics.md", "metrics.csv", "metrics.json")


def label(key: str, results: Sequence[dict[str, Any]] = ()) -> str:
    """Column header of metric ``key`` with its unit, e.g. ``SR (%)``: one of the paper's, or one
    that some of ``results`` requested (its label and unit are in the result)."""
    if key in LABELS:
        text, unit = LABELS[key], UNITS[key]
    else:
        result = next(result for result in results if key in result.get("metrics", {}))
        text, unit = result["metrics"][key], result["units"][key]
    return f"{text} ({unit})" if unit else text


def episode_metric(name: str) -> Metric:
    """The requested metric ``name`` of :data:`~marl_crowd.metrics.EPISODE_METRICS` (a registered name or
    an installed plug-in's); a ValueError for one of the paper's, which every evaluation reports."""
    if name in METRICS:
        raise ValueError(f"metric {name!r} is one of the paper's metrics, which every evaluation reports")
    return EPISODE_METRICS.resolve(name)


def requested_metrics(results: list[dict[str, Any]]) -> list[str]:
    """The requested metrics (beyond the paper's) of any of ``results``, in order of first request."""
    return list(dict.fromkeys(name for result in results for name in result.get("metrics", ())))


def reward_name(cfg: WorldConfig) -> str:
    """The reward an Avg. Ret. is in: the reward set, and its scale where the set takes one
    (``paper_text``, ``paper_text x0.1``, ``paper_code``) -- the text's and the code's returns
    differ by about a factor of ten."""
    reward = cfg.reward
    return reward.set if reward.set == "paper_code" or reward.scale == 1 else f"{reward.set} x{reward.scale:g}"


@dataclass
class _SafetyTally:
    """A world batch's safety-layer record over an evaluation: ``infeasible`` robot-steps whose QP
    was infeasible, of ``steps`` robot-steps in all; ``beta`` and ``delta_r``, a (k,) tensor per
    step, the mean risk level and margin (metres) over each robot's observed obstacles."""

    infeasible: float = 0.0
    steps: int = 0
    beta: list[torch.Tensor] = field(default_factory=list)
    delta_r: list[torch.Tensor] = field(default_factory=list)


def run_protocol(
    controller: RobotController,
    worlds: list[CrowdWorld],
    progress: str | None = None,
    name: str = "controller",
    metrics: Sequence[str] = (),
) -> list[dict[str, float]]:
    """Every world batch (one per run) plays one episode per world, all stepped in lockstep so
    that the controller sees one big batch per step. Returns the metrics of each run: the paper's,
    then those named in ``metrics`` (:data:`~marl_crowd.metrics.EPISODE_METRICS`). ``progress``: a
    label for a progress bar over the steps (None: no bar); ``name`` names the controller in errors."""
    requested = {metric: episode_metric(metric) for metric in metrics}
    if any(world.respawns_robots for world in worlds):
        raise ValueError(
            "the evaluation protocol plays one episode per robot: build its worlds with "
            "respawn_robots off (False or None)"
        )
    bar = tqdm(total=worlds[0].config.max_steps, desc=progress, unit="step", disable=progress is None, leave=False)
    compiles, checked = kernel_compiles(), time.time()
    logs = [EpisodeLog() for _ in worlds]
    safety = [_SafetyTally() for _ in worlds]
    observations = [world.reset() for world in worlds]
    total = sum(world.num_worlds * world.num_robots for world in worlds)
    bind_worlds(controller, worlds)  # a privileged controller (the oracle) reads the worlds of its rows
    controller.reset(torch.ones(total, dtype=torch.bool, device=worlds[0].device))
    while not all(bool((~w.present[:, : w.num_robots]).all()) for w in worlds):
        flat = torch.cat([obs.reshape(-1, obs.shape[-1]) for obs in observations])
        controls = controller(flat)
        if not (torch.is_tensor(controls) and controls.shape == (total, 2)):
            shape = tuple(controls.shape) if torch.is_tensor(controls) else type(controls).__name__
            raise ValueError(
                f"{name} returned {shape} for {total} observations; a controller returns controls "
                f"of shape (N, 2) = ({total}, 2)"
            )
        layer = controller.safety_pass
        offset = 0
        for i, world in enumerate(worlds):
            n = world.num_worlds * world.num_robots
            if layer is not None:
                active = world.present[:, : world.num_robots].reshape(-1)
                rows = slice(offset, offset + n)
                slots = layer.observed[rows].to(layer.beta.dtype)  # (n, K): means over observed slots only
                seen = active & layer.observed[rows].any(-1)
                safety[i].infeasible += layer.infeasible[rows][active].float().sum().item()
                safety[i].steps += int(active.sum())
                safety[i].beta.append((layer.beta[rows] * slots).sum(-1)[seen])
                safety[i].delta_r.append(((layer.delta_r[rows] * slots).sum(-1) / slots.sum(-1))[seen])
            result = world.step(controls[offset : offset + n].reshape(world.num_worlds, world.num_robots, 2))
            logs[i].add(result.episodes)
            observations[i] = result.observations
            offset += n
        now = time.time()
        compiling, checked = compiles.seconds(checked, now), now
        if compiling and not bar.disable:  # a first run's kernel compilation stays out of the bar's rate and ETA
            bar.start_t += compiling
            bar.last_print_t += compiling
        bar.update()
    bar.close()
    runs = []
    for log, stats, world in zip(logs, safety, worlds, strict=True):
        run = summarize(log.records())
        team = team_summary(log.records(), world.num_robots)
        run.update(team_success_rate=team["team_success_rate"], makespan=team["makespan"])
        run["infeasible_rate"] = 100.0 * stats.infeasible / stats.steps if stats.steps else math.nan
        for steps, metric in ((stats.beta, "mean_beta"), (stats.delta_r, "mean_delta_r")):
            values = torch.cat(steps) if steps else torch.zeros(0)
            values = values[~torch.isnan(values)]
            run[metric] = values.mean().item() if values.numel() else math.nan
        run.update({key: float(metric.compute(log.records())) for key, metric in requested.items()})
        runs.append(run)
    return runs


def controller_world_options(
    controller_name: str, world_kwargs: dict[str, Any], preset: str | None = None
) -> dict[str, Any]:
    """The world options to evaluate ``controller_name`` in: a policy file's own robot and
    observation settings (:func:`~marl_crowd.controllers.policy_world_options`), then ``world_kwargs``,
    then the observed agents the name asks for (``[obstacles=K|all]``, which changes what the robot
    observes, never the episodes: the same seeds give the same crowds)."""
    policy = unfiltered_name(controller_name)  # a filtered policy needs its policy's world
    options = {**policy_world_options(policy), **world_kwargs} if is_policy_file(policy) else dict(world_kwargs)
    wanted = observed_agents(controller_name, world_config(preset=preset, **options))
    return options if wanted is None else {**options, "num_obstacles": wanted}


def evaluate(
    controller_name: str,
    seeds: int = 10,
    episodes: int = 50,
    first_seed: int = 0,
    device: str = "cpu",
    preset: str | None = None,
    controller_options: dict[str, Any] | None = None,
    metrics: Sequence[str] = (),
    **world_kwargs: Any,
) -> dict[str, Any]:
    """The protocol: ``seeds`` runs of ``episodes`` episodes each. Returns per-run and summary
    metrics, the paper's and those named in ``metrics`` (:data:`~marl_crowd.metrics.EPISODE_METRICS`,
    listed in the result's ``metrics``); each summary entry has ``mean``, ``std`` and ``runs`` (how
    many runs define it)."""
    if seeds < 1 or episodes < 1:
        raise ValueError(f"seeds and episodes must be >= 1, got seeds={seeds}, episodes={episodes}")
    world_kwargs = controller_world_options(controller_name, world_kwargs, preset)
    cfg = world_config(preset=preset, **world_kwargs)
    if cfg.respawn_robots:
        raise ValueError("the evaluation protocol plays one episode per robot; respawn_robots must be off")
    if episodes % cfg.num_robots:
        raise ValueError(f"episodes ({episodes}) must be a multiple of num_robots ({cfg.num_robots})")
    seed_list = list(range(first_seed, first_seed + seeds))
    worlds = [CrowdWorld(episodes // cfg.num_robots, cfg, device=device, seed=seed) for seed in seed_list]
    controller = make_controller(controller_name, worlds[0], **(controller_options or {}))
    per_run = run_protocol(
        controller,
        worlds,
        progress=f"{controller_name} ({seeds} runs x {episodes} episodes)",
        name=controller_name,
        metrics=metrics,
    )
    runs = [{"seed": seed, **m} for seed, m in zip(seed_list, per_run, strict=True)]
    requested = {name: episode_metric(name) for name in metrics}
    labels = {"metrics": {name: metric.label or name for name, metric in requested.items()}} if metrics else {}
    return {
        "controller": controller_name,
        "controller_options": dict(controller_options or {}),
        "preset": preset,
        "world": world_kwargs,
        "num_robots": cfg.num_robots,
        "static_segments": worlds[0].num_segments,
        "seeds": seeds,
        "episodes": episodes,
        "reward": reward_name(cfg),
        "runs": runs,
        "summary": summarize_runs(runs, metrics),
        "units": {**UNITS, **{name: metric.unit for name, metric in requested.items()}},
        **labels,  # a result without requested metrics reads as before
    }


def summarize_runs(runs: list[dict[str, float]], metrics: Sequence[str] = ()) -> dict[str, dict[str, float]]:
    """Mean, (population) std and the 95 % bootstrap interval of the mean (``ci_low``, ``ci_high``)
    over the runs that define each metric (the paper's, then ``metrics``), and their number (the
    interval is NaN with fewer than two, or with an infinite value among them)."""
    summary = {}
    for key in (*METRICS, *metrics):
        # runs saved before the geometry metrics existed have none: undefined there
        values = torch.tensor(
            [run.get(key, math.nan) if key in GEOMETRY_METRICS else run[key] for run in runs], dtype=torch.float64
        )
        values = values[~torch.isnan(values)]
        defined = len(values)
        # one run gives no interval, nor does an infinite value (a run that never met a pedestrian)
        interval = bootstrap_ci(values.numpy()) if defined > 1 and bool(torch.isfinite(values).all()) else None
        summary[key] = {
            "mean": values.mean().item() if defined else math.nan,
            "std": values.std(unbiased=False).item() if defined else math.nan,
            "ci_low": interval.low if interval else math.nan,
            "ci_high": interval.high if interval else math.nan,
            "runs": defined,
        }
    return summary


def paired_success_tests(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each result's success rate against the best one's (the highest mean SR, the first of equals),
    paired on the shared seeds (:func:`~marl_crowd.uncertainty.paired_test`): ``controller``,
    ``difference`` (its SR minus the best's, percentage points), ``p_value``, ``runs`` and ``best``.
    Empty with fewer than two results or two seeds, or when their seeds differ (nothing is paired)."""
    seeds = [[run["seed"] for run in result["runs"]] for result in results]
    if len(results) < 2 or len(seeds[0]) < 2 or any(s != seeds[0] for s in seeds):
        return []
    best = max(results, key=lambda result: result["summary"]["success_rate"]["mean"])
    reference = [run["success_rate"] for run in best["runs"]]
    tests = []
    for result in results:
        if result is best:
            continue
        test = paired_test([run["success_rate"] for run in result["runs"]], reference)
        tests.append(
            {
                "controller": result["controller"],
                "best": best["controller"],
                "difference": test.difference,
                "p_value": test.p_value,
                "runs": test.runs,
            }
        )
    return tests


def format_paired_tests(tests: list[dict[str, Any]]) -> str:
    """The Markdown of :func:`paired_success_tests` (empty without tests)."""
    if not tests:
        return ""
    lines = [
        f"Paired tests: SR against the best row ({tests[0]['best']}), two-sided sign-flip test over "
        f"the {tests[0]['runs']} shared seeds (marl_crowd.uncertainty):",
        "",
        "| controller | Δ SR (pp) | p |",
        "|---|---:|---:|",
    ]
    lines += [f"| {t['controller']} | {t['difference']:+.2f} | {t['p_value']:.3g} |" for t in tests]
    return "\n".join(lines) + "\n"


def format_markdown(results: list[dict[str, Any]], unfinished: Sequence[str] = (), reason: str = "") -> str:
    """One row per evaluated controller: mean ± std over the runs and ``{low, high}`` the bootstrap
    interval of the mean, in the units of the headers; ``(k/n runs)`` where only k of the n runs
    define a metric; then the paired tests of :func:`paired_success_tests`. The :data:`TEAM_METRICS` columns
    appear when some result has several robots per world. The Avg. Ret. header names the reward
    it is in (:func:`reward_name`; each cell does when the rows differ); the :data:`GEOMETRY_METRICS`
    columns when some result's worlds have static segments. With ``unfinished``
    controllers (the evaluation stopped, for ``reason``) a first line says the table is partial."""
    multi_robot = any(result.get("num_robots", 1) > 1 for result in results)
    geometry = any(result.get("static_segments", 0) > 0 for result in results)
    hidden = (() if multi_robot else TEAM_METRICS) + (() if geometry else GEOMETRY_METRICS)
    keys = tuple(k for k in METRICS if k not in hidden)
    keys = (*keys, *requested_metrics(results))
    rewards = {result.get("reward") for result in results}
    one_reward = len(rewards) == 1
    reward_header = f"reward {next(iter(rewards))}" if one_reward else "reward per row"
    headers = [
        f"{label(k)} ({reward_header})" if k == "avg_return" and rewards != {None} else label(k, results) for k in keys
    ]
    lines = [f"{partial_note(unfinished, reason)}\n"] if unfinished else []
    lines += [
        f"Cells: mean ± std over the runs {{the {LEVEL:.0%} bootstrap interval of the mean}}.",
        "",
        "| controller | " + " | ".join(headers) + " |",
        "|---|" + "---:|" * len(keys),
    ]
    for result in results:
        cells = []
        for key in keys:
            entry = result["summary"].get(key, {"runs": 0})  # a metric another row asked for
            runs = entry.get("runs", result["seeds"])
            cell = "–" if runs == 0 else f"{entry['mean']:.2f} ± {entry['std']:.2f}" + format_interval(entry, 2)
            if 0 < runs < result["seeds"]:
                cell += f" ({runs}/{result['seeds']} runs)"
            if key == "avg_return" and not one_reward:
                cell += f" [{result.get('reward')}]"
            cells.append(cell)
        lines.append(f"| {result['controller']} | " + " | ".join(cells) + " |")
    tests = format_paired_tests(paired_success_tests(results))
    return "\n".join(lines) + "\n" + (f"\n{tests}" if tests else "")


def format_interval(entry: dict[str, Any], digits: int) -> str:
    """`` {low, high}``: a summary entry's bootstrap interval (``ci_low``, ``ci_high``), or nothing
    where it has none (one run, or a result saved before intervals existed)."""
    low, high = entry.get("ci_low"), entry.get("ci_high")
    if low is None or high is None or math.isnan(low):  # None: read back from JSON, where NaN is null
        return ""
    return f" {{{low:.{digits}f}, {high:.{digits}f}}}"


def partial_note(unfinished: Sequence[str], reason: str = "") -> str:
    """The line that marks results as partial: which controllers did not finish, and why."""
    why = f" ({reason})" if reason else ""
    return f"PARTIAL RESULTS: {', '.join(unfinished)} did not finish{why}; only the controllers listed are complete"


def result_paths(out_dir: str) -> list[str]:
    """The files :func:`write_results` writes in ``out_dir``."""
    return [os.path.join(out_dir, name) for name in RESULT_FILES]


def check_output(out_dir: str, overwrite: bool = False) -> None:
    """Raise before any work when :func:`write_results` could not write to ``out_dir``: files
    that exist (without ``overwrite``), or a directory that cannot be created or written to
    (tried for real: the directory is created, a scratch file written and removed, and the
    directories it created removed again, so that a run that fails later leaves no empty folder)."""
    existing = [p for p in result_paths(out_dir) if os.path.exists(p)]
    if existing and not overwrite:
        raise FileExistsError(
            f"{', '.join(existing)} exist; pass overwrite=True (--overwrite) or choose another directory"
        )
    created = _missing_folders(out_dir)
    try:
        os.makedirs(out_dir, exist_ok=True)
        with tempfile.TemporaryFile(dir=out_dir):
            pass
    except OSError as error:
        raise PermissionError(f"cannot write results to {out_dir}: {error.strerror or error}") from error
    finally:
        _remove_folders(created)


def _missing_folders(path: str) -> list[str]:
    """``path`` and those of its parents that do not exist yet, deepest first."""
    missing = []
    path = os.path.abspath(path)
    while not os.path.exists(path):
        missing.append(path)
        path = os.path.dirname(path)
    return missing


def _remove_folders(folders: list[str]) -> None:
    """Remove ``folders`` (deepest first) that :func:`_missing_folders` found missing, if still empty."""
    for folder in folders:
        if os.path.isdir(folder) and not os.listdir(folder):
            os.rmdir(folder)


def write_results(
    results: list[dict[str, Any]],
    out_dir: str,
    overwrite: bool = False,
    unfinished: Sequence[str] = (),
    reason: str = "",
) -> list[str]:
    """Write ``metrics.md``, ``metrics.csv`` (one row per run) and ``metrics.json`` (strict JSON:
    an undefined metric is ``null``), all three or none (a full disk leaves no file behind);
    refuse to replace existing files unless ``overwrite``. With ``unfinished`` controllers (an
    evaluation stopped for ``reason``) every file says it is partial: the Markdown's first line,
    the CSV's first line (a ``#`` comment) and the JSON's ``partial``, ``unfinished`` and
    ``reason``."""
    check_output(out_dir, overwrite)
    paths = result_paths(out_dir)
    table = io.StringIO(newline="")
    if unfinished:
        table.write(f"# {partial_note(unfinished, reason)}\r\n")  # csv.writer ends its rows with \r\n too
    writer = csv.writer(table)
    keys = (*METRICS, *requested_metrics(results))
    units = {**UNITS, **{key: unit for result in results for key, unit in result.get("units", {}).items()}}
    writer.writerow(["controller", "seed", *(f"{k} ({units[k]})" if units[k] else k for k in keys), "reward"])
    for result in results:
        for run in result["runs"]:
            writer.writerow(
                [result["controller"], run["seed"], *(run.get(k, math.nan) for k in keys), result.get("reward", "")]
            )
    saved = {
        "partial": bool(unfinished),
        "unfinished": list(unfinished),
        "reason": reason or None,
        "results": results,
        "paired_tests": paired_success_tests(results),
    }
    created = _missing_folders(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    try:
        write_text_files(
            {
                paths[0]: format_markdown(results, unfinished, reason),
                paths[1]: table.getvalue(),
                paths[2]: json_text(saved),
            }
        )
    except BaseException:
        _remove_folders(created)
        raise
    return paths
