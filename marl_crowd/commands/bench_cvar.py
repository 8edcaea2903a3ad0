"""Per-step cost of building the CVaR-BF-QP rows: closed-form CVaR vs sampling-based CVaR.

The paper's "computational time" figure: microseconds per robot-step to build the rows
``G u <= h`` of ``B`` robots against ``K`` obstacles with the 3-mode constant-velocity GMM, with
the closed form (paper eq. 17) or with CVaR estimated from N velocity samples per obstacle-mode.

    python scripts/bench_cvar.py [--batch 256] [--threads 1] [--out results/bench_cvar.png] [--json PATH] [--overwrite]
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from marl_crowd.cli import make_parser, positive_float, positive_int  # noqa: E402
from marl_crowd.safety.barrier import control_point, cvar_barrier_rows  # noqa: E402
from marl_crowd.safety.gmm import constant_velocity_gmm  # noqa: E402

OBSTACLE_COUNTS = (1, 5, 10, 20, 35)
METHODS = {"closed form": None, "sampled N=100": 100, "sampled N=1000": 1000}


def scene(batch: int, k: int, generator: torch.Generator) -> dict:
    """Random robots with ``k`` obstacles each, all active, uniform risk ``0.99 beta_max / k``."""
    state = torch.randn(batch, 3, generator=generator)
    return {
        "obstacle_pos": state[:, None, :2] + 4 * torch.randn(batch, k, 2, generator=generator),
        "obstacle_radius": torch.full((batch, k), 0.4),
        "gmm": constant_velocity_gmm(torch.randn(batch, k, 2, generator=generator)),
        "beta": torch.full((batch, k), 0.99 * 0.5 / k),
        "state": state,
    }


def time_rows(batch: int, k: int, n_samples: int | None, min_time: float) -> float:
    """Median seconds per call of building the rows (control point included)."""
    generator = torch.Generator().manual_seed(k)
    s = scene(batch, k, generator)

    def build() -> None:
        point, g = control_point(s["state"], "single_integrator")
        cvar_barrier_rows(
            point,
            g,
            s["obstacle_pos"],
            s["obstacle_radius"],
            s["gmm"],
            s["beta"],
            n_samples=n_samples,
            generator=generator,
        )

    build()  # warm-up
    times: list[float] = []
    while len(times) < 3 or sum(times) < min_time:
        start = time.perf_counter()
        build()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def main(argv: list[str] | None = None) -> None:
    parser = make_parser(__doc__, world_options=False, threads=False)
    parser.add_argument("--batch", type=positive_int, default=256, help="robots per call (default 256)")
    parser.add_argument(
        "--threads", type=positive_int, default=1, help="torch CPU threads (default 1, as in the paper)"
    )
    parser.add_argument("--min-time", type=positive_float, default=0.3, help="seconds of timed calls per cell")
    parser.add_argument("--out", type=Path, default=Path("results/bench_cvar.png"), help="plot path")
    parser.add_argument("--json", type=Path, help="also write the table here (obstacle counts, us per robot-step)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing plot")
    args = parser.parse_args(argv)
    for path in (args.out, args.json):
        if path is not None and path.exists() and not args.overwrite:
            parser.error(f"refusing to overwrite {path}; pass --overwrite or choose another path")
    torch.set_num_threads(args.threads)

    with torch.inference_mode():
        cost = {
            name: [1e6 * time_rows(args.batch, k, n, args.min_time) / args.batch for k in OBSTACLE_COUNTS]
            for name, n in METHODS.items()
        }

    print(f"us per robot-step to build the rows (batch {args.batch}, {args.threads} thread(s), float32, M = 3 modes)")
    print(f"{'K obstacles':>12}" + "".join(f"{name:>17}" for name in METHODS))
    for i, k in enumerate(OBSTACLE_COUNTS):
        print(f"{k:>12}" + "".join(f"{cost[name][i]:>17.2f}" for name in METHODS))

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name, values in cost.items():
        ax.plot(OBSTACLE_COUNTS, values, marker="o", label=name)
    ax.set(
        xlabel="number of obstacles",
        ylabel="µs per robot-step",
        yscale="log",
        title=f"CVaR-BF rows, batch {args.batch}",
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=150)
    print(f"saved {args.out}")
    if args.json is not None:
        args.json.write_text(
            json.dumps(
                {
                    "batch": args.batch,
                    "threads": args.threads,
                    "obstacles": OBSTACLE_COUNTS,
                    "us_per_robot_step": cost,
                    "torch": torch.__version__,
                },
                indent=1,
            )
        )
        print(f"saved {args.json}")
