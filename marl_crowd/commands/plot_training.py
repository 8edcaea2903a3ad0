"""Plot learning curves of training runs from their TensorBoard logs.

    python scripts/plot_training.py runs/cvar_bf_single_integrator_s0 runs/ppo_single_integrator_s0 \
        --out results/learning_curves.png

One panel per metric (success, collision and timeout rates, discounted return, mean beta and
Delta R when logged), x axis in environment steps; an existing output file is kept unless
``--overwrite``.
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from marl_crowd.cli import USER_ERRORS, make_parser  # noqa: E402
from marl_crowd.learning_curves import PANELS, read_scalars, steps_per_iteration  # noqa: E402


def main(argv: list[str] | None = None) -> str:
    parser = make_parser(__doc__, world_options=False)
    parser.add_argument("runs", nargs="+", help="run directories written by scripts/train.py")
    parser.add_argument("--out", default="results/learning_curves.png")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    if os.path.exists(args.out) and not args.overwrite:
        parser.error(f"{args.out} exists; pass --overwrite to replace it")
    try:  # a missing or foreign folder: one line naming it
        scales = {run: steps_per_iteration(run) for run in args.runs}
    except USER_ERRORS as error:
        parser.error(str(error))
    runs = {run: read_scalars(run) for run in args.runs}
    panels = [(tag, label) for tag, label in PANELS if any(tag in scalars for scalars in runs.values())]
    if not panels:
        parser.error(f"no episode metrics logged in {args.runs}")
    cols = min(3, len(panels))
    rows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.4 * rows), squeeze=False)
    colours = {run: f"C{i}" for i, run in enumerate(runs)}  # one colour per run in every panel
    for ax, (tag, label) in zip(axes.flat, panels, strict=False):
        for run, scalars in runs.items():
            if tag in scalars:
                x, y = zip(*scalars[tag], strict=True)
                ax.plot(
                    [i * scales[run] for i in x], y, color=colours[run], label=os.path.basename(os.path.normpath(run))
                )
        ax.set_title(label)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.legend(*axes.flat[0].get_legend_handles_labels(), loc="upper center", ncol=min(len(runs), 5), fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    try:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        fig.savefig(args.out, dpi=120)
    except FileExistsError:  # os.makedirs met a file where a folder of the path should be
        parser.error(f"could not write {args.out}: a folder on its path is a file")
    except OSError as error:  # e.g. a full or read-only disk
        parser.error(f"could not write {args.out}: {error.strerror or error}")
    print(f"wrote {args.out}")
    return args.out
