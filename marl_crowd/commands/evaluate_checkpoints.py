"""Score checkpoints of one training run with the protocol: where along the run its policy was best.

    python scripts/evaluate_checkpoints.py runs/ppo_unicycle_s0                 # every 100th iteration and the last
    python scripts/evaluate_checkpoints.py runs/x --every 50 --seeds 10 --first-seed 1000

Each chosen ``model_<it>.pt`` is exported as ``train.py --export`` would and evaluated like a policy
file by ``evaluate.py`` (its robot and observation settings from the run). The default seeds are the
tuning trials' validation seeds (2000.., 5 x 50 episodes), never the reported ones: a choice of
checkpoint made on the reported seeds would flatter the run. Writes a table (Markdown, printed),
``checkpoint_scores.json`` and ``checkpoint_scores.png`` (SR and CR against environment steps) to
``--out-dir`` (default ``RUN_DIR/checkpoint_scores``; kept unless ``--overwrite``), each atomically;
the JSON is strict (an undefined metric is ``null``).
"""

from __future__ import annotations

import os
import sys
from typing import Any

from marl_crowd import training
from marl_crowd.checkpoint_scores import best_score, chosen_checkpoints, score_checkpoints
from marl_crowd.cli import USER_ERRORS, make_parser, world_options
from marl_crowd.policies.files import write_atomically, write_json_file

__all__ = ["chosen_checkpoints", "format_table", "main", "plot_scores", "score_checkpoints"]

#: The metrics of the table and the figure, with their headers.
COLUMNS = {"success_rate": "SR (%)", "collision_rate": "CR (%)", "timeout_rate": "TR (%)"}
#: Columns the table adds for a policy with a safety layer (the learned risk level and margin).
LAYER_COLUMNS = {"mean_beta": "Σβ", "mean_delta_r": "ΔR (m)"}


def format_table(scores: list[dict[str, Any]]) -> str:
    """Markdown: one row per checkpoint, mean ± std over the evaluation runs, the best SR in bold;
    a safety layer's mean Σβ and ΔR where the policy has one."""
    best = best_score(scores)
    layer = {m: h for m, h in LAYER_COLUMNS.items() if all(s["summary"][m]["runs"] for s in scores)}
    columns = {**COLUMNS, **layer}
    lines = [
        "| checkpoint | M env steps | " + " | ".join(columns.values()) + " |",
        "|---|---:|" + "---:|" * len(columns),
    ]
    for k, score in enumerate(scores):
        cells = [f"{score['summary'][m]['mean']:.1f} ± {score['summary'][m]['std']:.1f}" for m in COLUMNS]
        cells += [f"{score['summary'][m]['mean']:.3f}" for m in layer]
        if k == best:
            cells[0] = f"**{cells[0]}**"
        lines.append(f"| {score['checkpoint']} | {score['env_steps'] / 1e6:.2f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_scores(scores: list[dict[str, Any]], title: str, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    steps = [s["env_steps"] / 1e6 for s in scores]
    for metric, label in COLUMNS.items():
        mean = [s["summary"][metric]["mean"] for s in scores]
        std = [s["summary"][metric]["std"] for s in scores]
        ax.errorbar(steps, mean, yerr=std, marker="o", ms=3, capsize=2, label=label)
    ax.set(title=title, xlabel="M env steps", ylabel="%", ylim=(0, 100))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    write_atomically(path, lambda temporary: fig.savefig(temporary, dpi=120, format="png"))
    plt.close(fig)


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = make_parser(__doc__)
    parser.add_argument("run_dir", help="a training run directory (config.json and model_<it>.pt files)")
    parser.add_argument(
        "--every",
        type=int,
        default=100,
        help="score checkpoints at multiples of this many iterations, and the last (default 100)",
    )
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=50, help="episodes per seed")
    parser.add_argument("--first-seed", type=int, default=2000, help="default 2000: the validation seeds")
    parser.add_argument("--out-dir", help="default RUN_DIR/checkpoint_scores")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.episodes < 1:
        parser.error(f"--seeds and --episodes must be >= 1, got {args.seeds} and {args.episodes}")
    out_dir = args.out_dir or os.path.join(args.run_dir, "checkpoint_scores")
    outputs = [os.path.join(out_dir, name) for name in ("checkpoint_scores.json", "checkpoint_scores.png")]
    try:
        for _, checkpoint in chosen_checkpoints(args.run_dir, args.every):
            training.read_checkpoint(checkpoint)  # a bad one is one line now, not a traceback after hours of scores
        world = world_options(parser, args, base=training.run_world_options(training.load_config(args.run_dir)))
    except (*USER_ERRORS, FileNotFoundError) as error:
        parser.error(str(error))
    if any(os.path.exists(p) for p in outputs) and not args.overwrite:
        parser.error(f"{out_dir} holds the scores of an earlier call; pass --overwrite to replace them, or --out-dir")
    scores = score_checkpoints(args.run_dir, args.every, args.seeds, args.episodes, args.first_seed, world)
    print(format_table(scores))
    run = os.path.basename(os.path.normpath(args.run_dir))
    try:
        os.makedirs(out_dir, exist_ok=True)
        write_json_file(
            {
                "run": run,
                "seeds": args.seeds,
                "episodes": args.episodes,
                "first_seed": args.first_seed,
                "world": world,
                "scores": scores,
            },
            outputs[0],
            indent=1,
        )
        plot_scores(scores, run, outputs[1])
    except OSError as error:  # a full or read-only disk: one line, the table above is printed
        raise SystemExit(f"{parser.prog}: error: {error}") from None
    print(f"wrote {', '.join(outputs)}", file=sys.stderr)
    return scores
