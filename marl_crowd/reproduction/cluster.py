"""The sweep on a Ray cluster: each cell of the plan a Ray task, started once the cells it needs end.

``reproduce.py --executor ray [--address ADDR]`` hands the cells a local sweep would run
(:func:`marl_crowd.reproduction.run.plan`) to Ray, one task per cell, asking for the CPUs a cell
trains or evaluates with and a GPU where its training options name a CUDA device
(:func:`resources`). A task's arguments hold the object refs of the tasks of the cells it needs
(a train cell its method's tuning trials, a search trial the trials it is sampled from, an
evaluation its train cell), so Ray starts it when they have ended: the order is the local run's
(tuning, then training, then evaluation), and whatever does not depend on each other runs side by
side. Each task runs :func:`marl_crowd.reproduction.run.run_cell` on the node it lands on, so the
cell files are those of a local run, written by the same :class:`ResultStore`: the store's folder
(and the runs folder) must be one shared filesystem for all nodes. Ray is the optional extra
``cluster`` (``pip install 'marl_crowd[cluster]'``), imported only here.
"""

from __future__ import annotations

import contextlib
import os
import time
from typing import Any

from marl_crowd.reproduction.experiment import Budget, Cell
from marl_crowd.reproduction.run import Outcome, Progress, command_line, plan, run_cell, train_options
from marl_crowd.reproduction.store import ResultStore


def require_ray():
    """The ``ray`` module, or ModuleNotFoundError naming the extra that installs it."""
    try:
        import ray
    except ModuleNotFoundError as error:
        raise ModuleNotFoundError(
            "--executor ray needs Ray: pip install 'marl_crowd[cluster]' (a local run needs nothing: --executor local)"
        ) from error
    return ray


def resources(cell: Cell, budget: Budget, store: ResultStore, cpus: int) -> dict[str, float]:
    """What a cell's Ray task asks for: ``cpus`` CPUs (the threads it trains or evaluates with), and
    a GPU for a train, tune or ablate cell whose training options name a CUDA ``device``."""
    gpus = 0
    if cell.kind in ("train", "tune", "ablate"):
        try:
            device = str(train_options(cell, budget, store=store).get("device", "cpu"))
        except LookupError:  # options that come from cells running before it: the sweep's default device
            device = "cpu"
        gpus = 1 if device.startswith("cuda") else 0
    return {"num_cpus": cpus, "num_gpus": gpus}


def cell_task(
    cell: Cell,
    budget: Budget,
    root: str,
    runs_root: str,
    threads: int,
    redo: bool,
    deadline: float | None,
    command: str,
    *needs: Outcome,
) -> Outcome:
    """A cell's Ray task: :func:`run_cell` with a store on ``root``, in a worker limited to
    ``threads`` threads, recording the sweep's ``command``; a cell that would start after
    ``deadline`` (seconds since the epoch) is skipped. ``needs`` are the outcomes of the cells it
    needs: passing them makes Ray wait for them. What the cell prints (an evaluation's progress
    bar, warnings) goes to ``runs_root/<cell id>.task.log``, not to the driver's output, where the
    bars of the cells running side by side would interleave."""
    from marl_crowd.threads import set_thread_budget

    if deadline is not None and time.time() > deadline:
        return Outcome(cell.id, "skipped", "--stop-after reached before it started")
    set_thread_budget(threads)
    log_path = os.path.join(runs_root, cell.id + ".task.log")
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    with open(log_path, "a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        return run_cell(cell, budget, ResultStore(root), runs_root, threads, redo, command)


def run_cells_on_ray(
    cells: list[Cell],
    budget: Budget,
    store: ResultStore,
    runs_root: str,
    redo: bool = False,
    stop_after: float | None = None,
    threads: int | None = None,
    on_result=None,
    address: str | None = None,
) -> Progress:
    """:func:`marl_crowd.reproduction.run.run_cells` on Ray: every cell of the plan submitted at
    once as a task that waits for the cells it needs, a line printed per cell as it ends. Joins the
    cluster at ``address`` (``auto``: the one ``ray start`` made on this node) unless Ray is
    initialised already; without it, starts a local one. ``threads``: CPUs per cell (default 1).
    ``stop_after``: cells not started within that many seconds are skipped. Ctrl-C cancels the
    tasks (a training run keeps its last iteration, as in a local run)."""
    ray = require_ray()
    if not ray.is_initialized():
        ray.init(address=address)
    cpus = threads or 1
    todo = plan(cells, budget, store, redo)
    deadline = None if stop_after is None else time.time() + stop_after
    # absolute: a worker's current folder is not the driver's
    root, runs_root, command = os.path.abspath(store.root), os.path.abspath(runs_root), command_line()
    task = ray.remote(cell_task)
    refs: dict[str, Any] = {}
    for cell in todo:  # a cell's needs come before it in the plan
        needs = [refs[need] for need in cell.needs if need in refs]
        refs[cell.id] = task.options(name=cell.id, **resources(cell, budget, store, cpus)).remote(
            cell, budget, root, runs_root, cpus, redo, deadline, command, *needs
        )
    print(f"submitted {len(refs)} cells to Ray ({ray.cluster_resources().get('CPU', 0):.0f} CPUs in the cluster)")
    progress, kinds = Progress(len(todo)), {cell.id: cell for cell in todo}
    pending = {ref: cell_id for cell_id, ref in refs.items()}
    try:
        while pending:
            [ref], _ = ray.wait(list(pending), num_returns=1)
            cell_id = pending.pop(ref)
            try:
                outcome = ray.get(ref)
            except ray.exceptions.RayError as error:  # the task itself died (not a cell that failed: that is recorded)
                outcome = Outcome(cell_id, "failed", f"its Ray task ended with {type(error).__name__}: {error}")
            left = [kinds[c] for c in pending.values()]
            print(progress.line(outcome, kinds[cell_id].kind, left, budget), flush=True)
            if outcome.state == "done" and on_result is not None:
                on_result()
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref)
        raise
    return progress
