"""Evaluate controllers with the paper's protocol and write Markdown, CSV and JSON tables.

    python scripts/evaluate.py goal_seeking cvar_bf_qp runs/cvar_bf_single_integrator_s0/policy.pt
    python scripts/evaluate.py runs/x/policy.pt --preset ood_dense --out-dir results/ood_dense

Controllers: built-in ones (goal_seeking, cbf_qp, cvar_bf_qp) or exported policies (*.pt).
Default protocol: 10 seeds x 50 episodes; results in --out-dir (never overwritten without
--overwrite).
"""

from __future__ import annotations

import argparse
import sys
import time

from marl_crowd.config import add_world_arguments, world_kwargs_from_args
from marl_crowd.evaluation import evaluate, format_markdown, write_results
from marl_crowd.presets import PRESETS


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("controllers", nargs="+", help="built-in controller names or policy files")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=50, help="episodes per seed")
    parser.add_argument("--first-seed", type=int, default=1000, help="evaluation seeds start here (default 1000, "
                        "away from training seeds)")
    parser.add_argument("--preset", choices=sorted(PRESETS))
    parser.add_argument("--out-dir", default="results/eval")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--device", default="cpu")
    add_world_arguments(parser)
    args = parser.parse_args(argv)

    results, start = [], time.perf_counter()
    for name in args.controllers:
        results.append(evaluate(name, seeds=args.seeds, episodes=args.episodes, first_seed=args.first_seed,
                                device=args.device, preset=args.preset, **world_kwargs_from_args(args)))
    try:
        paths = write_results(results, args.out_dir, overwrite=args.overwrite)
    except FileExistsError as error:
        sys.exit(f"error: {error}")
    print(format_markdown(results))
    print(f"{args.seeds} seeds x {args.episodes} episodes per controller in {time.perf_counter() - start:.1f} s; "
          f"wrote {', '.join(paths)}")
    return results


if __name__ == "__main__":
    main()
