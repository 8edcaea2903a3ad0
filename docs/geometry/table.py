"""The table of docs/geometry.md ("Results") from the evaluations under docs/geometry/eval/.

    python docs/geometry/table.py > /tmp/table.md

Each folder ``<scenario>_<robot model>`` holds one ``scripts/evaluate.py`` run (its metrics.json),
and ``<scenario>_<robot model>_learned`` one of the policy alone where it was evaluated apart
(``PART=learned bash docs/geometry/eval.sh``; its row replaces the other folder's); a cell is
SR / CR / CR static (%), mean over the 10 evaluation runs.
"""

from __future__ import annotations

import json
import os

HERE = os.path.dirname(os.path.abspath(__file__))
SCENARIOS = ("corridor", "parallel_traffic", "intersection", "doorway", "room", "map")
MODELS = ("single_integrator", "unicycle")


def main() -> None:
    """Print one table per robot model."""
    for model in MODELS:
        rows: dict[str, list[str]] = {}
        for scenario in SCENARIOS:
            results = []
            for folder in (f"{scenario}_{model}", f"{scenario}_{model}_learned"):
                path = os.path.join(HERE, "eval", folder, "metrics.json")
                if os.path.exists(path):
                    with open(path, encoding="utf-8") as file:
                        results += json.load(file)["results"]
            for result in results:
                summary = result["summary"]
                cell = " / ".join(
                    f"{summary[key]['mean']:.1f}" for key in ("success_rate", "collision_rate", "collision_static_rate")
                )
                # a policy file is named by its stem (cvar_bf_<model>_mix)
                name = os.path.splitext(os.path.basename(result["controller"]))[0]
                rows.setdefault(name, [""] * len(SCENARIOS))[SCENARIOS.index(scenario)] = cell
        print(f"\n{model.replace('_', ' ')} — SR / CR / CR static (%):\n")
        print("| controller | " + " | ".join(SCENARIOS) + " |")
        print("|---|" + "---:|" * len(SCENARIOS))
        for controller, cells in rows.items():
            print(f"| {controller} | " + " | ".join(cell or "–" for cell in cells) + " |")


if __name__ == "__main__":
    main()
