"""Trajectory prediction and the motion GMM on the real ETH/UCY scenes, leave one scene out.

    python scripts/fit_real_crowds.py                      # the tables, printed
    python scripts/fit_real_crowds.py --out results/real_crowds.json

For each of the five scenes (eth, hotel, univ, zara1, zara2) as the test scene: constant
velocity's ADE / FDE over every 8 + 12-frame window (m; beside the published Linear and Social GAN
figures of Gupta et al. 2018, Table 1), and the 3-mode motion GMM fitted on the four other scenes'
velocity pairs (weights, stds m/s, lateral ratio) with the mean log-likelihood of the test scene's
pairs under it and under the paper's GMM (:mod:`marl_crowd.real_crowds.prediction`); and the
learned ("inferred") predictor fitted on the four other scenes' windows (``--predictor-iterations``
Adam steps, 0 to skip it; about a minute per scene on one core). An existing ``--out`` file is kept
unless ``--overwrite``.
"""

from __future__ import annotations

import json
import os
from typing import Any

from marl_crowd.cli import make_parser
from marl_crowd.config import MotionNoiseConfig, PedestrianConfig
from marl_crowd.policies.prediction.learned import PredictorSpec
from marl_crowd.real_crowds.eth_ucy import OBSERVATION_PERIOD
from marl_crowd.real_crowds.prediction import PREDICTED, PUBLISHED, learned_leave_one_out, leave_one_out


def tables(rows: list[dict[str, Any]]) -> str:
    """The two markdown tables of ``rows`` (:func:`leave_one_out`)."""
    scenes = [row["scene"] for row in rows]
    lines = ["ADE / FDE (m), 8 observed and 12 predicted frames (3.2 s / 4.8 s):", ""]
    lines += ["| predictor | " + " | ".join(scenes) + " | mean |", "|---|" + "---:|" * (len(scenes) + 1)]
    ours = [("constant velocity (ours)", [(row["cv_ade"], row["cv_fde"]) for row in rows])]
    if all("learned" in row for row in rows):
        ours.append(("learned, last frame only (ours)", [tuple(row["learned"]) for row in rows]))
    for name, cells in [*ours, *((n, [p[s] for s in scenes]) for n, p in PUBLISHED.items())]:
        mean = (sum(c[0] for c in cells) / len(cells), sum(c[1] for c in cells) / len(cells))
        lines.append(f"| {name} | " + " | ".join(f"{a:.2f} / {f:.2f}" for a, f in [*cells, mean]) + " |")
    lines += [
        "",
        "Motion GMM fitted on the other four scenes; mean log-likelihood (nats) of the test scene's pairs:",
        "",
    ]
    lines += [
        "| test scene | windows | weights | stds (m/s) | lateral ratio | log-lik. fitted | log-lik. paper's |",
        "|---|---:|---|---|---:|---:|---:|",
    ]
    for row in rows:
        weights = " / ".join(f"{w:.2f}" for w in row["gmm_weights"])
        stds = " / ".join(f"{s:.3f}" for s in row["gmm_stds"])
        lines.append(
            f"| {row['scene']} | {row['windows']:,} | {weights} | {stds} | {row['gmm_lateral_ratio']:.2f} | "
            f"{row['test_log_likelihood_fitted']:.2f} | {row['test_log_likelihood_paper']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = make_parser(__doc__, world_options=False)
    parser.add_argument("--out", help="also write the rows as JSON to this file")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    parser.add_argument(
        "--predictor-iterations",
        type=int,
        default=3000,
        help="Adam steps of the learned predictor per left-out scene (0: skip it; default 3000)",
    )
    parser.add_argument("--seed", type=int, default=0, help="the learned predictor's initial weights and batches")
    args = parser.parse_args(argv)
    if args.out and os.path.exists(args.out) and not args.overwrite:
        parser.error(f"--out {args.out} exists; pass --overwrite to replace it")
    if args.predictor_iterations < 0:
        parser.error(f"--predictor-iterations must be >= 0, got {args.predictor_iterations}")
    paper = MotionNoiseConfig()
    rows = leave_one_out((paper.weights, paper.stds, paper.lateral_ratio))
    if args.predictor_iterations:
        spec = PredictorSpec(horizon=PREDICTED, dt=OBSERVATION_PERIOD)
        learned = learned_leave_one_out(
            spec, PedestrianConfig().radius, args.predictor_iterations, batch_size=1024, lr=3e-3, seed=args.seed
        )
        for row, fold in zip(rows, learned, strict=True):
            row.update(learned=list(fold["learned"]), learned_train_samples=fold["train_samples"])
    print(tables(rows), end="")
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w", encoding="utf-8") as file:
            json.dump(rows, file, indent=1)
    return rows
