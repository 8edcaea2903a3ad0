"""Reproduce the paper's evaluation: Tables I and II, SR versus crowd density, the CVaR runtime.

    python scripts/reproduce.py --list                        # every cell and its status
    python scripts/reproduce.py                               # run what is not done, then write the report
    python scripts/reproduce.py --only "eval/cvar_bf_qp_*" "train/ppo_*_s0"
    python scripts/reproduce.py --experiments table1 --stop-after 3600
    python scripts/reproduce.py --experiments tuning ablations  # the short runs: tuning trials, ablations
    python scripts/reproduce.py --experiments selection         # each run's best checkpoint on validation seeds
    python scripts/reproduce.py --budget smoke                # every cell in seconds, under runs/reproduction/smoke
    python scripts/reproduce.py --report                      # rewrite the report from the finished cells
    python scripts/reproduce.py --experiments tuning --search-trials 8   # + 8 TPE-sampled trials per method
    python scripts/reproduce.py --executor ray --address auto --threads 2  # each cell a Ray task, 2 CPUs each

The sweep is a grid of cells (``marl_crowd.reproduction.experiment``): every learned method is
trained per robot model and training seed (``train/...``, shipped as
``<root>/policies/<method>_<robot_model>_s<seed>.pt``), then every row of the tables is evaluated
with the paper's protocol per case (``eval/...``). Two experiments of short runs stand apart:
``tuning`` (``tune/...``, the same number of trials of training options per method, judged on
validation seeds) and ``ablations`` (``ablate/...``, the proposed method's variants: latent, learned
beta only, Delta R only, u_nom only, the code's smooth-max rows). Finished cells are kept and skipped, so an
interrupted sweep goes on where it stopped (a training run resumes from its latest checkpoint);
a cell whose saved result was made with other settings is reported stale and kept unless
``--redo``. ``selection`` (``select/...``, not in the default list) scores every checkpoint of each
training run on the validation seeds and evaluates the best with the protocol, beside Table I's
fixed budget: it needs the runs' folders (``runs/reproduction/<budget>/train/...``, not committed),
so it runs where the training ran. The ``full`` budget writes to ``docs/reproduction`` (the committed results), the
others to ``runs/reproduction/<budget>``. Rows whose method is not registered yet are listed as
unavailable.

``--search-trials N`` tunes by search: after its hand-listed trials, each method gets N trials whose
options Optuna's TPE samples from the results of the trials before (``marl_crowd.reproduction.search``
lists the space); a sampled trial is a tune cell like the others, so training takes the best of all.
Give the same ``--search-trials`` on every call of a sweep: the trials are part of its grid.
``--executor ray`` runs the cells as Ray tasks on the cluster at ``--address`` (docs/cluster.md);
both need the ``cluster`` extra (``pip install 'marl_crowd[cluster]'``).
"""

from __future__ import annotations

import dataclasses
import fnmatch
import functools
import os
import subprocess
import sys
from collections import Counter
from collections.abc import Callable

from marl_crowd.cli import make_parser
from marl_crowd.reproduction.experiment import BUDGETS, DEFAULT_EXPERIMENTS, EXPERIMENTS, all_cells
from marl_crowd.reproduction.report import write_report
from marl_crowd.reproduction.run import Progress, available, run_cells, status, work_root
from marl_crowd.reproduction.store import ResultStore
from marl_crowd.threads import add_threads_argument, apply_threads_argument, thread_budget


def main(argv: list[str] | None = None) -> int:
    parser = make_parser(__doc__, world_options=False, threads=False)
    parser.add_argument(
        "--budget",
        choices=sorted(BUDGETS),
        default="full",
        help="; ".join(f"{b.name}: {b.description}" for b in BUDGETS.values()),
    )
    parser.add_argument(
        "--experiments",
        nargs="+",
        choices=EXPERIMENTS,
        default=list(DEFAULT_EXPERIMENTS),
        help=f"default: {' '.join(DEFAULT_EXPERIMENTS)} (selection needs the training runs' folders)",
    )
    parser.add_argument(
        "--only",
        nargs="+",
        metavar="PATTERN",
        help="run only cells whose id matches one of these shell patterns (and the train cells they need)",
    )
    parser.add_argument("--list", action="store_true", help="print every cell and its status; run nothing")
    parser.add_argument("--report", action="store_true", help="only rewrite the report from the finished cells")
    parser.add_argument("--redo", action="store_true", help="rerun cells whose saved result has other settings")
    parser.add_argument(
        "--stop-after",
        type=float,
        metavar="SECONDS",
        help="start no new cell after this many seconds (the one running finishes)",
    )
    parser.add_argument(
        "--root",
        help="where results go (default docs/reproduction for the full budget, runs/reproduction/<budget> otherwise)",
    )
    parser.add_argument("--no-runtime", action="store_true", help="skip the CVaR runtime figure")
    parser.add_argument(
        "--search-trials",
        type=int,
        metavar="N",
        help="tuning trials per method sampled by Optuna's TPE after the hand-listed ones (default: the budget's)",
    )
    parser.add_argument(
        "--search-batch",
        type=int,
        metavar="N",
        help="search trials sampled at a time from the same finished trials (they can run side by side; "
        "default: the budget's)",
    )
    parser.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",
        help="local: the cells one after another in this process; ray: each cell a Ray task with --threads "
        "CPUs (default 1), in dependency order, on the cluster at --address",
    )
    parser.add_argument(
        "--address",
        help="the Ray cluster to join (auto: the one `ray start` made on this node; default: start a local one)",
    )
    add_threads_argument(parser)
    args = parser.parse_args(argv)
    if args.stop_after is not None and args.stop_after <= 0:
        parser.error(f"--stop-after must be > 0 seconds, got {args.stop_after}")
    if args.address is not None and args.executor != "ray":
        parser.error("--address goes with --executor ray")
    apply_threads_argument(args)

    budget = BUDGETS[args.budget]
    searched = {
        name: value
        for name, value in (("search_trials", args.search_trials), ("search_batch", args.search_batch))
        if value is not None
    }
    try:
        budget = dataclasses.replace(budget, **searched)
    except ValueError as error:
        parser.error(str(error).replace("search_", "--search-"))
    try:  # the extras these need, named now rather than in a traceback mid-sweep
        if budget.search_trials:
            from marl_crowd.reproduction.search import require_optuna

            require_optuna()
        if args.executor == "ray":
            from marl_crowd.reproduction.cluster import require_ray

            require_ray()
    except ModuleNotFoundError as error:
        parser.error(str(error))
    runs_root = os.path.join(work_root(), "runs", "reproduction", budget.name)
    root = args.root or (os.path.join(work_root(), "docs", "reproduction") if budget.name == "full" else runs_root)
    store = ResultStore(root)
    cells = all_cells(budget, tuple(args.experiments))
    if args.only:
        chosen = [c for c in cells if any(fnmatch.fnmatchcase(c.id, p) for p in args.only)]
        if not chosen:
            parser.error(f"--only {' '.join(args.only)} matches no cell; see --list")
        needed = {need for c in chosen for need in c.needs}
        cells = [c for c in cells if c in chosen or c.id in needed]

    if args.list:
        states: Counter[str] = Counter()
        for cell in cells:
            state = status(cell, budget, store)
            states[state] += 1
            reason = f"  ({available(cell)})" if state == "unavailable" else ""
            print(f"{state:<12} {cell.id}{reason}")
        print(", ".join(f"{n} {s}" for s, n in states.most_common()) + f"; results under {root}")
        return 0

    def report() -> None:
        write_report(store, budget)

    if not args.report:
        if args.executor == "ray":
            from marl_crowd.reproduction.cluster import run_cells_on_ray

            execute: Callable[..., Progress] = functools.partial(run_cells_on_ray, address=args.address)
        else:
            execute = run_cells
        try:
            progress = execute(
                cells,
                budget,
                store,
                runs_root,
                redo=args.redo,
                stop_after=args.stop_after,
                threads=thread_budget(),
                on_result=report,
            )
        except KeyboardInterrupt:
            print(
                "\ninterrupted: finished cells are saved (a training run keeps its last iteration); run the same "
                "command to go on",
                file=sys.stderr,
            )
            report()
            return 130
        if not args.no_runtime and not args.only:
            runtime(root, budget.name == "smoke")
    paths = write_report(store, budget)
    print(f"wrote {', '.join(paths)}")
    if not args.report and progress.failed:
        print(
            f"{len(progress.failed)} cell(s) failed (recorded; --redo retries them): {', '.join(progress.failed)}",
            file=sys.stderr,
        )
        return 1
    return 0


def runtime(root: str, smoke: bool) -> None:
    """The runtime figure (closed form vs sampled CVaR vs obstacles), once: kept if it exists."""
    png, data = os.path.join(root, "runtime.png"), os.path.join(root, "runtime.json")
    if os.path.exists(data):
        return
    command = [sys.executable, "-m", "marl_crowd", "bench", "cvar", "--out", png, "--json", data]
    if smoke:
        command += ["--batch", "8", "--min-time", "0.01"]
    subprocess.run(command, check=True)
