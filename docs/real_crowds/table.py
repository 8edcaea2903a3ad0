"""The out-of-distribution tables of docs/real_crowds.md ("Results in the real scenes") from the
evaluations under docs/real_crowds/eval/ (made by docs/real_crowds/eval.sh).

    python docs/real_crowds/table.py > /tmp/table.md

Each folder ``<scene>_<robot model>`` holds one ``scripts/evaluate.py`` run (its metrics.json). A
shipped policy's three training seeds (``<method>_<model>_s<seed>.pt``) make one row: the mean of
their per-seed means. The first table per robot model gives SR / CR (%) per scene, and in the paper's
synthetic world (``paper``, ``SCENES=paper bash docs/real_crowds/eval.sh``) where it was evaluated; the
second the social metrics averaged over the five real scenes (each scene's value the mean over its
10 runs), the third those of the synthetic world.
"""

from __future__ import annotations

import json
import math
import os
import re

HERE = os.path.dirname(os.path.abspath(__file__))
SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
SYNTHETIC = "paper"
MODELS = ("single_integrator", "unicycle")
SOCIAL = (
    ("traj_time", "Traj. Time (s)", 1),
    ("path_efficiency", "Path eff.", 2),
    ("path_irregularity", "Path irreg. (rad)", 2),
    ("jerk", "Jerk (m²/s⁶)", 0),
    ("personal_space_intrusion", "PS intrusion (%)", 1),
    ("time_to_collision_min", "min TTC (s)", 2),
)


#: Evaluation folders ``<scene>_<model><suffix>`` and the label their rows get.
VARIANTS = {"": "", "_fitted_gmm": " + fitted GMM", "_centred": ", centred scene"}


def row_name(controller: str, variant: str = "") -> str:
    """A controller's row: a policy file by its method (the seeds share a row), else its name; the
    evaluations of a variant (:data:`VARIANTS`: ``FITTED_GMM=1`` and ``CENTRE=1`` of eval.sh) in rows of their own."""
    base = controller.split("[", 1)[0]
    stem = os.path.splitext(os.path.basename(base))[0]
    name = re.sub(r"_(single_integrator|unicycle)_s\d+$", "", stem) if base.endswith(".pt") else base
    return name + VARIANTS[variant]


def mean(values: list[float]) -> float:
    """The mean of the defined ``values`` (NaN without any)."""
    values = [v for v in values if v is not None and not math.isnan(v)]
    return sum(values) / len(values) if values else math.nan


def main() -> None:
    """Print the two tables of each robot model."""
    for model in MODELS:
        # row -> scene -> metric -> the per-seed means
        rows: dict[str, dict[str, dict[str, list[float]]]] = {}
        folders = [(scene, "") for scene in (*SCENES, SYNTHETIC)]
        folders += [(scene, variant) for variant in VARIANTS if variant for scene in SCENES]
        for scene, variant in folders:
            path = os.path.join(HERE, "eval", f"{scene}_{model}{variant}", "metrics.json")
            if not os.path.exists(path):
                continue
            with open(path, encoding="utf-8") as file:
                for result in json.load(file)["results"]:
                    metrics = rows.setdefault(row_name(result["controller"], variant), {}).setdefault(scene, {})
                    for key, entry in result["summary"].items():
                        metrics.setdefault(key, []).append(entry["mean"])
        if not rows:
            continue
        name = model.replace("_", " ")
        print(f"\n{name} — SR / CR (%) per scene, robot=replace (replayed pedestrians do not react):\n")
        print("| controller | " + " | ".join(SCENES) + " | mean SR, real | synthetic (paper) |")
        print("|---|" + "---:|" * (len(SCENES) + 2))
        for row, scenes in rows.items():
            cells = [
                f"{mean(scenes[s]['success_rate']):.1f} / {mean(scenes[s]['collision_rate']):.1f}"
                if s in scenes
                else "–"
                for s in (*SCENES, SYNTHETIC)
            ]
            overall = mean([mean(scenes[s]["success_rate"]) for s in SCENES if s in scenes])
            print(f"| {row} | " + " | ".join(cells[:-1]) + f" | {overall:.1f} | {cells[-1]} |")
        for title, which in (("mean over the real scenes", SCENES), ("the synthetic world", (SYNTHETIC,))):
            print(f"\n{name} — social metrics, {title}:\n")
            print("| controller | " + " | ".join(label for _, label, _ in SOCIAL) + " |")
            print("|---|" + "---:|" * len(SOCIAL))
            for row, scenes in rows.items():
                if not any(s in scenes for s in which):
                    continue  # a variant evaluated elsewhere only
                cells = []
                for key, _, digits in SOCIAL:
                    value = mean([mean(scenes[s].get(key, [])) for s in which if s in scenes])
                    cells.append("–" if math.isnan(value) else f"{value:.{digits}f}")
                print(f"| {row} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
