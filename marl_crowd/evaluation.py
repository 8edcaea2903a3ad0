"""The paper's evaluation protocol (§V): independent runs (seeds) x episodes, mean ± std over runs.

Each run is one world batch seeded with its seed, one episode per world, stepped until every
robot episode has ended -- so a whole evaluation is a few hundred batched steps. Reported per run
and aggregated: SR, CR, timeout rate, Avg. Ret. (discounted), Traj. Time and Min. Dist. (over
successful episodes), and for controllers with a safety layer the QP infeasibility rate and the
mean beta (summed over observed obstacles) and Delta R of the steps with an obstacle in view.
"""

from __future__ import annotations

import csv
import json
import math
import os
from typing import Any, Callable

import torch
from tqdm import tqdm

from marl_crowd.config import world_config
from marl_crowd.metrics import EpisodeLog, summarize
from marl_crowd.world import CrowdWorld
from policies.actors import load_policy
from policies.robots import FilteredGoalSeeking, GoalSeeking

METRICS = ("success_rate", "collision_rate", "timeout_rate", "avg_return", "traj_time", "min_dist",
           "infeasible_rate", "mean_beta", "mean_delta_r")
LABELS = {"success_rate": "SR", "collision_rate": "CR", "timeout_rate": "TR", "avg_return": "Avg. Ret.",
          "traj_time": "Traj. Time (s)", "min_dist": "Min. Dist. (m)", "infeasible_rate": "QP infeas.",
          "mean_beta": "β", "mean_delta_r": "ΔR (m)"}
BUILTIN = ("goal_seeking", "cbf_qp", "cvar_bf_qp")


def make_controller(name: str, layout: dict, world_cfg) -> Callable:
    """A built-in controller by name, or a policy file exported by training (``*.pt``)."""
    robot, noise = world_cfg.robot, world_cfg.motion_noise
    if name == "goal_seeking":
        return GoalSeeking(layout, v_max=robot.v_max, omega_max=robot.omega_max)
    if name in ("cbf_qp", "cvar_bf_qp"):
        return FilteredGoalSeeking(layout, risk="deterministic" if name == "cbf_qp" else "cvar",
                                   v_max=robot.v_max, omega_max=robot.omega_max, robot_radius=robot.radius,
                                   gmm_weights=noise.weights, gmm_stds=noise.stds,
                                   gmm_lateral_ratio=noise.lateral_ratio)
    if name.endswith(".pt") or os.path.isfile(name):
        policy = load_policy(name)
        if policy.layout != layout:
            raise ValueError(f"policy {name} was trained on observations {policy.layout}, this world gives {layout}")
        return policy
    raise ValueError(f"controller must be one of {BUILTIN} or an exported policy file (*.pt), got {name!r}")


def run_protocol(controller: Callable, worlds: list[CrowdWorld], progress: str | None = None) -> list[dict[str, float]]:
    """Every world batch (one per run) plays one episode per world, all stepped in lockstep so
    that the controller sees one big batch per step. Returns the metrics of each run.
    ``progress``: a label for a progress bar over the steps (None: no bar)."""
    bar = tqdm(total=worlds[0].config.max_steps, desc=progress, unit="step", disable=progress is None, leave=False)
    logs = [EpisodeLog() for _ in worlds]
    safety = [{"infeasible": 0.0, "steps": 0, "beta": [], "delta_r": []} for _ in worlds]
    observations = [world.reset() for world in worlds]
    while not all(bool((~w.present[:, : w.num_robots]).all()) for w in worlds):
        flat = torch.cat([obs.reshape(-1, obs.shape[-1]) for obs in observations])
        controls = controller(flat)
        layer = getattr(controller, "safety_layer", None)
        offset = 0
        for i, world in enumerate(worlds):
            n = world.num_worlds * world.num_robots
            if layer is not None:
                active = world.present[:, : world.num_robots].reshape(-1)
                rows = slice(offset, offset + n)
                seen = active & layer.observed[rows]
                safety[i]["infeasible"] += layer.infeasible[rows][active].float().sum().item()
                safety[i]["steps"] += int(active.sum())
                safety[i]["beta"].append(layer.beta[rows][seen].sum(-1))
                safety[i]["delta_r"].append(layer.delta_r[rows][seen].mean(-1))
            result = world.step(controls[offset : offset + n].reshape(world.num_worlds, world.num_robots, 2))
            logs[i].add(result.episodes)
            observations[i] = result.observations
            offset += n
        bar.update()
    bar.close()
    runs = []
    for log, stats in zip(logs, safety):
        metrics = summarize(log.records())
        metrics["infeasible_rate"] = stats["infeasible"] / stats["steps"] if stats["steps"] else math.nan
        for key, name in (("beta", "mean_beta"), ("delta_r", "mean_delta_r")):
            values = torch.cat(stats[key]) if stats[key] else torch.zeros(0)
            values = values[~torch.isnan(values)]
            metrics[name] = values.mean().item() if values.numel() else math.nan
        runs.append(metrics)
    return runs


def evaluate(controller_name: str, seeds: int = 10, episodes: int = 50, first_seed: int = 0, device: str = "cpu",
             preset: str | None = None, **world_kwargs: Any) -> dict[str, Any]:
    """The protocol: ``seeds`` runs of ``episodes`` episodes each. Returns per-run and summary metrics."""
    if seeds < 1 or episodes < 1:
        raise ValueError(f"seeds and episodes must be >= 1, got seeds={seeds}, episodes={episodes}")
    cfg = world_config(preset=preset, **world_kwargs)
    if episodes % cfg.num_robots:
        raise ValueError(f"episodes ({episodes}) must be a multiple of num_robots ({cfg.num_robots})")
    seed_list = list(range(first_seed, first_seed + seeds))
    worlds = [CrowdWorld(episodes // cfg.num_robots, cfg, device=device, seed=seed) for seed in seed_list]
    controller = make_controller(controller_name, worlds[0].layout.to_dict(), cfg)
    metrics = run_protocol(controller, worlds, progress=f"{controller_name} ({seeds} runs x {episodes} episodes)")
    runs = [{"seed": seed, **m} for seed, m in zip(seed_list, metrics)]
    summary = {}
    for key in METRICS:
        values = torch.tensor([run[key] for run in runs], dtype=torch.float64)
        values = values[~torch.isnan(values)]
        summary[key] = {"mean": values.mean().item() if len(values) else math.nan,
                        "std": values.std(unbiased=False).item() if len(values) else math.nan}
    return {"controller": controller_name, "preset": preset, "world": world_kwargs, "seeds": seeds,
            "episodes": episodes, "runs": runs, "summary": summary}


def format_markdown(results: list[dict[str, Any]]) -> str:
    """One row per evaluated controller: mean ± std over the runs (rates in %)."""
    header = "| controller | " + " | ".join(LABELS[k] for k in METRICS) + " |"
    lines = [header, "|---|" + "---:|" * len(METRICS)]
    for result in results:
        cells = []
        for key in METRICS:
            m, s = result["summary"][key]["mean"], result["summary"][key]["std"]
            scale = 100.0 if key.endswith("_rate") else 1.0
            cells.append("n/a" if math.isnan(m) else f"{scale * m:.2f} ± {scale * s:.2f}")
        lines.append(f"| {result['controller']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_results(results: list[dict[str, Any]], out_dir: str, overwrite: bool = False) -> list[str]:
    """Write ``metrics.md``, ``metrics.csv`` (one row per run) and ``metrics.json``; refuse to
    replace existing files unless ``overwrite``."""
    paths = [os.path.join(out_dir, name) for name in ("metrics.md", "metrics.csv", "metrics.json")]
    existing = [p for p in paths if os.path.exists(p)]
    if existing and not overwrite:
        raise FileExistsError(f"{existing} exist; pass overwrite=True (--overwrite) or choose another directory")
    os.makedirs(out_dir, exist_ok=True)
    with open(paths[0], "w") as f:
        f.write(format_markdown(results))
    with open(paths[1], "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["controller", "seed", *METRICS])
        for result in results:
            for run in result["runs"]:
                writer.writerow([result["controller"], run["seed"], *(run[k] for k in METRICS)])
    with open(paths[2], "w") as f:
        json.dump(results, f, indent=2)
    return paths
