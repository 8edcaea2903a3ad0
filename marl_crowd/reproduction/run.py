"""Running the reproduction's cells: train (through ``marl-crowd train``) and evaluate, skipping
what is done, with a progress line per cell.

Training runs as a ``marl-crowd train`` subprocess (``python -m marl_crowd train``) in
``runs/reproduction/<budget>/<cell>``, so it keeps that command's guarantees (atomic checkpoints,
Ctrl-C saves the last iteration); a cell cut off mid-run resumes from its latest checkpoint on the
next call. Evaluation runs in this process with :func:`marl_crowd.evaluation.evaluate`.
:func:`plan` picks the cells a sweep runs and :func:`run_cell` runs one and saves its result:
:func:`run_cells` calls it for each in turn, a Ray task for the cell it is given
(``marl_crowd.reproduction.cluster``).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import marl_crowd
from marl_crowd.metrics import SOCIAL_METRICS
from marl_crowd.policies.actors.export import read_policy_content
from marl_crowd.policies.files import save_torch_file
from marl_crowd.reproduction.experiment import (
    ABLATED_METHOD,
    CASES,
    CELL_KINDS,
    DIAGNOSTIC_CASES,
    EVAL_FIRST_SEED,
    VALIDATION_CASE,
    VALIDATION_FIRST_SEED,
    Budget,
    Cell,
    required,
    tuning_cells,
    tuning_ids,
)
from marl_crowd.reproduction.store import ResultStore, jsonable

#: Training options every learned method gets on top of ``TrainConfig``'s defaults (the paper's
#: task); a train cell adds its method's chosen tuning trial (:func:`chosen_options`): the same
#: budget for all, only the method's own settings differ.
COMMON_TRAIN_OPTIONS: dict[str, Any] = {"save_interval": 25}
#: World options a learned method trains with, per robot model, where the sweep's world differs from
#: the world's defaults: the single integrator's observed heading as the authors' code reports it
#: (issue 25, docs/fidelity.md), which the paper's policies were trained on. Part of every train,
#: tune and ablate cell's spec, so cells trained with the velocity's heading read as stale.
TRAIN_WORLD_OPTIONS: dict[str, dict[str, Any]] = {"single_integrator": {"robot_heading": "code"}, "unicycle": {}}
#: The commands a cell runs, through the package (``python -m marl_crowd``, the ``marl-crowd`` console
#: command) so that an installed wheel reproduces as a checkout does.
TRAIN_COMMAND = [sys.executable, "-m", "marl_crowd", "train"]
PREDICTOR_COMMAND = [sys.executable, "-m", "marl_crowd", "train_predictor"]
#: Methods whose training needs the learned trajectory predictor (``--predictor``).
NEEDS_PREDICTOR = ("crowdnav_inferred",)


def work_root() -> str:
    """The folder the sweep's default folders (``docs/reproduction``, ``runs/reproduction``) and the
    recorded run folders are relative to: the checkout this package runs from (an editable install,
    ``scripts/``), else, for an installed wheel, the current directory."""
    parent = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return parent if os.path.isfile(os.path.join(parent, "pyproject.toml")) else os.getcwd()


def predictor_path(runs_root: str) -> str:
    """The sweep's learned trajectory predictor (``marl-crowd train_predictor`` with its defaults:
    the paper's world, seed 0), shared by every run that needs one."""
    return os.path.join(runs_root, "predictor.pt")


def chosen_options(method: str, robot_model: str, budget: Budget, store: ResultStore) -> dict[str, Any] | None:
    """The training options of ``method``'s full runs for ``robot_model``: those of its tuning trial
    with the highest validation SR (the first of equals), once all its trials (``budget``'s search
    trials included) have run with the current settings; None before."""
    found = _tuning_results(tuning_cells(method, robot_model, budget), budget, store)
    if found is None:
        return None
    best = max(range(len(found)), key=lambda i: found[i][1])
    return dict(found[best][0])


def _tuning_results(cells: list[Cell], budget: Budget, store: ResultStore) -> list[tuple[dict[str, Any], float]] | None:
    """(training options, validation SR %) of each of ``cells`` (tune cells), once all have a
    current result; None before."""
    found = []
    for cell in cells:
        options = trial_options(cell, budget, store)
        if options is None:
            return None
        result = store.current(cell, spec(cell, budget, store))
        if result is None:
            return None
        found.append((options, float(result["summary"]["success_rate"]["mean"])))
    return found


def trial_options(cell: Cell, budget: Budget, store: ResultStore | None) -> dict[str, Any] | None:
    """A tune cell's trial options: its hand-listed trial's, or a search trial's, sampled by TPE
    from the results of the trials it needs (``reproduction.search``; None before they have all
    run with the current settings)."""
    if not cell.sampled:
        return dict(cell.trial_options)
    from marl_crowd.reproduction import search

    method = required(cell.method, f"the method of {cell.id}")
    history = (
        None
        if store is None
        else _tuning_results(tuning_cells(method, cell.robot_model, budget)[: len(cell.needs)], budget, store)
    )
    return None if history is None else search.sample(method, history, required(cell.trial, f"the trial of {cell.id}"))


def _tuned_method(cell: Cell) -> str | None:
    """The method whose chosen tuning trial ``cell`` trains with or evaluates (None: no training)."""
    if cell.kind == "ablate":
        return ABLATED_METHOD
    if cell.kind == "train":
        return cell.method
    if cell.kind in ("eval", "select") and cell.needs:
        return cell.table_row.method
    return None


def train_options(
    cell: Cell, budget: Budget, runs_root: str | None = None, store: ResultStore | None = None
) -> dict[str, Any]:
    """``scripts/train.py`` options (flag name -> value) of a train, tune or ablate cell; with
    ``runs_root``, the predictor path of the methods that need one. A train cell's options include
    its method's chosen tuning trial, an ablate cell's the proposed method's and then its variant's,
    read from ``store`` (:func:`chosen_options`; an error before the tuning has run)."""
    base = {
        "method": cell.method,
        "robot_model": cell.robot_model,
        "seed": cell.seed,
        "num_envs": budget.num_envs,
        "steps_per_env": budget.steps_per_env,
        **COMMON_TRAIN_OPTIONS,
        **TRAIN_WORLD_OPTIONS[cell.robot_model],
    }
    if runs_root is not None and cell.method in NEEDS_PREDICTOR:
        base["predictor"] = predictor_path(runs_root)
    if cell.kind == "tune":
        trial = trial_options(cell, budget, store)
        if trial is None:
            raise LookupError(
                f"{cell.id}'s options are sampled from the results of {', '.join(cell.needs)}: run them first"
            )
        return {**base, "iterations": budget.tune_iterations, **trial}
    # train cells take their method's best tuning trial, ablations the proposed method's
    tuned = required(_tuned_method(cell), f"the tuned method of {cell.id}")
    chosen = None if store is None else chosen_options(tuned, cell.robot_model, budget, store)
    if chosen is None:
        raise LookupError(
            f"{cell.id} trains with {tuned}'s best tuning trial: run "
            f"{', '.join(tuning_ids(tuned, cell.robot_model, budget))} first"
        )
    if cell.kind == "ablate":
        return {**base, "iterations": budget.tune_iterations, **chosen, **cell.ablation[1]}
    return {**base, "iterations": budget.iterations, **chosen}


def controller_name(cell: Cell, store: ResultStore) -> str:
    """What an eval cell evaluates: a registered controller, or the shipped policy (``+sf``)."""
    row = cell.table_row
    if not row.learned:
        return required(row.controller, f"the controller of row {row.name}")
    policy = store.policy_path(_train_cell_of(cell))
    if cell.case in DIAGNOSTIC_CASES:
        options = DIAGNOSTIC_CASES[cell.case][1]
        policy += "[" + ",".join(f"{key}={value!r}" for key, value in options.items()) + "]"
    return policy + ("+sf" if row.filtered else "")


#: World options of every evaluation: the paper's Avg. Ret. is in its code's reward scale (all
#: terms / 10, docs/fidelity.md), so the protocol scores returns with it. Rewards change no
#: controller's behaviour, and learned policies keep the reward they were trained with.
EVAL_OPTIONS: dict[str, Any] = {"reward_set": "paper_code"}


def eval_world(cell: Cell) -> dict[str, Any]:
    """The flat world options of an eval cell: its robot model, the protocol's and its case's options."""
    return {"robot_model": cell.robot_model, **EVAL_OPTIONS, **CASES[required(cell.case, f"the case of {cell.id}")]}


def spec(cell: Cell, budget: Budget, store: ResultStore | None = None) -> dict[str, Any]:
    """What running ``cell`` now would do; a saved result with another spec is stale. A train
    cell's spec needs the ``store`` (its options come from the tuning results there); with the
    store, a learned eval cell's spec names the policy file it evaluates by its digest
    (:func:`policy_digest`), so that re-training a policy makes its evaluations stale."""
    if cell.kind == "train":
        return {"budget": budget.name, "train": train_options(cell, budget, store=store)}
    if cell.kind in ("tune", "ablate"):
        seeds, first = _evaluation_seeds(cell, budget)
        return {
            "budget": budget.name,
            "train": train_options(cell, budget, store=store),
            "seeds": seeds,
            "episodes": budget.eval_episodes,
            "first_seed": first,
        }
    seeds, first = _evaluation_seeds(cell, budget)
    return {
        "budget": budget.name,
        "row": cell.row,
        "world": eval_world(cell),
        "seeds": seeds,
        "episodes": budget.eval_episodes,
        "first_seed": first,
        **(
            {"selected_on": {"seeds": budget.validation_seeds, "first_seed": VALIDATION_FIRST_SEED}}
            if cell.kind == "select"
            else {}
        ),
        **({"trained_by": _train_cell_of(cell).id} if cell.seed is not None else {}),
        **({"policy_sha256": policy_digest(cell, store)} if cell.seed is not None and store is not None else {}),
        **({"policy_options": DIAGNOSTIC_CASES[cell.case][1]} if cell.case in DIAGNOSTIC_CASES else {}),
    }


def policy_digest(cell: Cell, store: ResultStore) -> str | None:
    """The SHA-256 of the shipped policy a learned eval cell evaluates (None before it is trained)."""
    path = store.policy_path(_train_cell_of(cell))
    if not os.path.isfile(path):
        return None
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _evaluation_seeds(cell: Cell, budget: Budget) -> tuple[int, int]:
    """(number, first) evaluation seeds of a cell: validation seeds for a tune cell (the choice of
    options must not see the reported ones) and the validation case; the protocol's otherwise
    (ablate cells and every other eval cell are reported results)."""
    if cell.kind == "tune" or cell.case == VALIDATION_CASE:
        return budget.validation_seeds, VALIDATION_FIRST_SEED
    return budget.eval_seeds, EVAL_FIRST_SEED


def _train_cell_of(cell: Cell) -> Cell:
    return Cell("train", cell.robot_model, method=cell.table_row.method, seed=cell.seed)


def available(cell: Cell) -> str | None:
    """Why ``cell`` cannot run in this checkout (a method or controller not registered), or None."""
    from marl_crowd.methods import METHODS

    method = cell.table_row.method if cell.kind == "eval" else cell.method
    if method is not None and method not in METHODS:
        return f"method {method!r} is not registered in marl_crowd.methods"
    controller = cell.table_row.controller if cell.kind == "eval" else None
    if controller is not None and controller not in marl_crowd.CONTROLLERS:
        return f"controller {controller!r} is not registered"
    return None


def status(cell: Cell, budget: Budget, store: ResultStore) -> str:
    """One of ``done``, ``todo``, ``stale`` (a result with another spec), ``failed`` (it raised
    with this spec), ``blocked`` (a train cell it needs is not done, or a train cell's tuning
    trials, or the trials a search trial is sampled from) or ``unavailable`` (see :func:`available`)."""
    if available(cell):
        return "unavailable"
    if cell.kind in ("eval", "select") and store.is_current(cell, spec(cell, budget, store)):
        return "done"  # it names the policy it evaluated: done whatever the state of that policy's training
    tuned = _tuned_method(cell)
    if tuned is not None and chosen_options(tuned, cell.robot_model, budget, store) is None:
        return "blocked"
    if cell.kind == "tune" and trial_options(cell, budget, store) is None:
        return "blocked"  # a search trial before the trials it is sampled from
    wanted = spec(cell, budget, store)
    current = store.is_current(cell, wanted)
    if current:
        return "done"
    if current is False:
        return "stale"
    if store.failure(cell, wanted):
        return "failed"
    if cell.kind in ("eval", "select") and cell.needs:
        train = _train_cell_of(cell)
        if not store.is_current(train, spec(train, budget, store)):
            return "blocked"
    return "todo"


@dataclass
class Progress:
    """Cells done, failed and skipped this call, and seconds per cell of each kind so far, for the ETA."""

    total: int
    done: int = 0
    skipped: int = 0
    failed: list[str] = field(default_factory=list)
    seconds: dict[str, list[float]] = field(default_factory=lambda: {kind: [] for kind in CELL_KINDS})

    def line(self, outcome: Outcome, kind: str, left: list[Cell], budget: Budget) -> str:
        """Count ``outcome`` (of a cell of ``kind``) and say it, with the ETA of the ``left`` cells."""
        position = f"[{self.done + len(self.failed) + self.skipped + 1}/{self.total}]"
        if outcome.state == "skipped":
            self.skipped += 1
            return f"{position} skip {outcome.cell}: {outcome.message}"
        if outcome.state == "failed":
            self.failed.append(outcome.cell)
            return f"{position} {outcome.cell} FAILED: {outcome.message}"
        self.done += 1
        self.seconds[kind].append(outcome.seconds)
        remaining = {k: sum(c.kind == k for c in left) for k in CELL_KINDS}
        summary = "" if outcome.success_rate is None else ": SR {:.1f} ± {:.1f} %".format(*outcome.success_rate)
        rest = " + ".join(f"{n} {k}" for k, n in remaining.items() if n)
        eta = f"ETA {_duration(self.eta(remaining, budget))} for {rest} cells" if rest else "no cells left"
        return f"{position} {outcome.cell}{summary} ({outcome.seconds:.0f} s); {eta}"

    def eta(self, remaining: dict[str, int], budget: Budget) -> float:
        short_run = budget.tune_iterations * budget.num_envs * budget.steps_per_env / 12_000
        saved = budget.iterations // COMMON_TRAIN_OPTIONS["save_interval"] + 1  # checkpoints a select cell scores
        guess = {
            "train": budget.env_steps / 12_000,
            "eval": 0.08 * budget.eval_seeds * budget.eval_episodes,
            "select": 0.08 * (saved * budget.validation_seeds + budget.eval_seeds) * budget.eval_episodes,
            "tune": short_run + 0.08 * budget.validation_seeds * budget.eval_episodes,
            "ablate": short_run + 0.08 * budget.eval_seeds * budget.eval_episodes,
        }
        return sum(
            n * (sum(self.seconds[k]) / len(self.seconds[k]) if self.seconds[k] else guess[k])
            for k, n in remaining.items()
        )


def train_run(
    cell: Cell, budget: Budget, runs_root: str, threads: int | None, store: ResultStore | None = None
) -> dict[str, Any]:
    """Train (or resume) the run of a train or tune cell in ``runs_root/<cell id>`` through
    ``marl-crowd train``; returns what the run was (its directory, steps, speed, curves)."""
    from marl_crowd import training
    from marl_crowd.learning_curves import curve

    run_dir = os.path.join(runs_root, cell.id)
    options = train_options(cell, budget, runs_root, store)
    if "predictor" in options and not os.path.isfile(options["predictor"]):
        _run_logged(
            [*PREDICTOR_COMMAND, "--out", options["predictor"]],
            options["predictor"][: -len(".pt")] + ".log",
            "the learned trajectory predictor",
        )
    command = list(TRAIN_COMMAND)
    done_iterations = 0
    if os.path.isdir(run_dir) and training.checkpoints(run_dir):
        check_resumable(run_dir, options)
        checkpoint, _ = training.latest_readable_checkpoint(run_dir)
        done_iterations = training.read_checkpoint(checkpoint)["iter"] + 1
        command += ["--resume", run_dir, "--iterations", str(options["iterations"] - done_iterations)]
    else:
        if os.path.isdir(run_dir):  # a run killed before its first checkpoint: nothing to keep
            shutil.rmtree(run_dir)
        command += ["--run-dir", run_dir, *_flags(options)]
    if threads is not None:
        command += ["--threads", str(threads)]
    remaining = options["iterations"] - done_iterations
    start = time.perf_counter()
    if remaining > 0:
        _run_logged(command, run_dir + ".log", cell.id)
    elapsed = time.perf_counter() - start
    steps = remaining * budget.num_envs * budget.steps_per_env
    tags = (
        "/episode/success_rate",
        "/episode/collision_rate",
        "/episode/discounted_return",
        "/safety/beta",
        "/safety/delta_r",
    )
    curves = {tag: curve(run_dir, tag) for tag in tags}
    return {
        "run_dir": os.path.relpath(run_dir, work_root()),
        "env_steps": options["iterations"] * budget.num_envs * budget.steps_per_env,
        "wall_seconds_this_call": elapsed,
        "resumed_from_iteration": done_iterations,
        "env_steps_per_second": steps / elapsed if steps and elapsed > 0 else None,
        "curves": {tag: values for tag, values in curves.items() if values},
    }


#: Options a resumed run may differ in: the total is the cell's, the predictor's path the checkout's.
RESUME_IGNORED_OPTIONS = ("iterations", "predictor")


def check_resumable(run_dir: str, options: dict[str, Any]) -> None:
    """Raise ValueError naming each training option in which the run in ``run_dir`` differs from
    ``options`` (e.g. a run made before the sweep set ``robot_heading``): resuming it would ship a
    policy trained with other settings under this cell's name."""
    from marl_crowd import training

    saved = training.load_config(run_dir)
    missing = object()
    differ = []
    for key, value in options.items():
        # a world option the run's command line did not give was that day's default, which may not be today's
        there = getattr(saved, key) if hasattr(saved, key) else saved.world.get(key, missing)
        if key not in RESUME_IGNORED_OPTIONS and (there is missing or jsonable(there) != jsonable(value)):
            differ.append(f"{key} {'not given' if there is missing else repr(there)} there, {value!r} here")
    if differ:
        raise ValueError(
            f"{run_dir} holds a run with other settings ({'; '.join(differ)}); move it away to train this cell afresh"
        )


def _flags(options: dict[str, Any]) -> list[str]:
    flags = []
    for key, value in options.items():
        values = value if isinstance(value, (list, tuple)) else [value]
        flags += ["--" + key.replace("_", "-"), *(str(v).lower() if isinstance(v, bool) else str(v) for v in values)]
    return flags


def run_train(cell: Cell, budget: Budget, store: ResultStore, runs_root: str, threads: int | None) -> dict[str, Any]:
    """Train (or resume) ``cell``'s run and ship its policy; returns the train cell's result."""
    result = train_run(cell, budget, runs_root, threads, store)
    policy = store.policy_path(cell)
    os.makedirs(os.path.dirname(policy), exist_ok=True)
    ship_policy(os.path.join(runs_root, cell.id, "policy.pt"), policy)
    return {**result, "policy": os.path.relpath(policy, store.root)}


def ship_policy(source: str, destination: str) -> None:
    """Copy the policy file ``source`` to ``destination`` with the paths its training recorded
    (``metadata.train_config``, e.g. the predictor's) made relative to their checkout
    (:func:`portable_path`): a shipped policy names no machine's folders. Weights, layout and every
    other entry are copied as they are."""
    data = read_policy_content(source)
    config = data.get("metadata", {}).get("train_config", {})
    for key, value in config.items():
        if isinstance(value, str):
            config[key] = portable_path(value)
    save_torch_file(data, destination)


def run_short(cell: Cell, budget: Budget, store: ResultStore, runs_root: str, threads: int | None) -> dict[str, Any]:
    """A tuning trial or an ablation: a short run with its options, evaluated on the validation
    seeds (tune) or the protocol's (ablate)."""
    from marl_crowd.evaluation import evaluate

    result = train_run(cell, budget, runs_root, threads, store)
    seeds, first_seed = _evaluation_seeds(cell, budget)
    start = time.perf_counter()
    evaluation = evaluate(
        os.path.join(runs_root, cell.id, "policy.pt"),
        seeds=seeds,
        episodes=budget.eval_episodes,
        first_seed=first_seed,
        robot_model=cell.robot_model,
        **EVAL_OPTIONS,
    )
    options = trial_options(cell, budget, store) if cell.kind == "tune" else cell.ablation[1]
    return {
        **result,
        ("trial" if cell.kind == "tune" else "options"): options,
        **({"sampled_from": list(cell.needs)} if cell.sampled else {}),
        "summary": evaluation["summary"],
        "runs": evaluation["runs"],
        "eval_wall_seconds": time.perf_counter() - start,
    }


def _run_logged(command: list[str], log_path: str, what: str) -> None:
    """Run ``command`` with its output appended to ``log_path`` (rsl-rl prints a block per
    iteration); on failure, raise with the end of the log."""
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    print(f"training {what}, log in {log_path}", flush=True)
    with open(log_path, "a") as log:
        # its own session: a Ctrl-C (or a SIGINT to this process alone) reaches it once, from here
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            code = process.wait()
        except KeyboardInterrupt:  # let it save its last finished iteration, then stop
            process.send_signal(signal.SIGINT)
            process.wait()
            raise
    if code == 130:
        raise KeyboardInterrupt
    if code != 0:
        with open(log_path) as log:
            tail = "".join(log.readlines()[-15:])
        raise RuntimeError(f"{what}: {' '.join(command)} failed with status {code}; end of {log_path}:\n{tail}")


def run_eval(cell: Cell, budget: Budget, store: ResultStore) -> dict[str, Any]:
    """Evaluate ``cell`` with the protocol; returns its result (per-run and summary metrics)."""
    from marl_crowd.evaluation import evaluate

    start = time.perf_counter()
    seeds, first_seed = _evaluation_seeds(cell, budget)
    result = evaluate(
        controller_name(cell, store),
        seeds=seeds,
        episodes=budget.eval_episodes,
        first_seed=first_seed,
        metrics=tuple(SOCIAL_METRICS),  # beside the paper's; they change none of its metrics
        **eval_world(cell),
    )
    result["controller"] = (
        os.path.relpath(result["controller"], store.root) if cell.seed is not None else result["controller"]
    )
    result["wall_seconds"] = time.perf_counter() - start
    return result


#: What a select cell keeps of each checkpoint's validation summary.
SELECT_SCORE_METRICS = ("success_rate", "collision_rate", "timeout_rate", "mean_beta", "mean_delta_r")


def run_select(cell: Cell, budget: Budget, store: ResultStore, runs_root: str) -> dict[str, Any]:
    """Score every checkpoint of the cell's training run on the validation seeds, ship the best
    (:func:`marl_crowd.checkpoint_scores.best_score`) and evaluate it with the protocol; returns the
    select cell's result (the scores, the chosen checkpoint, its evaluation)."""
    import tempfile

    from marl_crowd import training
    from marl_crowd.checkpoint_scores import best_score, score_checkpoints
    from marl_crowd.evaluation import evaluate

    train = _train_cell_of(cell)
    run_dir = os.path.join(runs_root, train.id)
    if not os.path.isdir(run_dir) or not training.checkpoints(run_dir):
        raise ValueError(
            f"{cell.id} scores the checkpoints of {train.id}'s run, but {run_dir} holds none: the run folders "
            "are not committed; re-make that run there (delete its cell JSON and run it: the same seed gives "
            "the same run) or copy its folder there"
        )
    start, world = time.perf_counter(), eval_world(cell)
    policy = store.policy_path(cell)
    with tempfile.TemporaryDirectory() as scratch:
        scores = score_checkpoints(
            run_dir,
            every=1,
            seeds=budget.validation_seeds,
            episodes=budget.eval_episodes,
            first_seed=VALIDATION_FIRST_SEED,
            world=world,
            policy_dir=scratch,
        )
        check_same_run(os.path.join(scratch, f"model_{scores[-1]['iteration']}.pt"), store.policy_path(train), run_dir)
        chosen = scores[best_score(scores)]
        os.makedirs(os.path.dirname(policy), exist_ok=True)
        ship_policy(os.path.join(scratch, f"model_{chosen['iteration']}.pt"), policy)
    seeds, first_seed = _evaluation_seeds(cell, budget)
    result = evaluate(
        policy,
        seeds=seeds,
        episodes=budget.eval_episodes,
        first_seed=first_seed,
        metrics=tuple(SOCIAL_METRICS),
        **world,
    )
    kept = [
        {
            **{key: score[key] for key in ("iteration", "env_steps", "checkpoint")},
            "validation": {m: score["summary"][m] for m in SELECT_SCORE_METRICS if m in score["summary"]},
        }
        for score in scores
    ]
    return {
        **result,
        "controller": os.path.relpath(result["controller"], store.root),
        "policy": os.path.relpath(policy, store.root),
        "run_dir": os.path.relpath(run_dir, work_root()),
        "checkpoints": kept,
        "chosen": {key: chosen[key] for key in ("iteration", "env_steps", "checkpoint")},
        "wall_seconds": time.perf_counter() - start,
    }


def check_same_run(last: str, shipped: str, run_dir: str) -> None:
    """Raise ValueError unless the policy exported from the run's last checkpoint (``last``) has the
    weights of the train cell's ``shipped`` policy: a folder holding another run (other settings,
    another seed) must not be scored as this cell's."""
    import torch

    ours, theirs = read_policy_content(last)["state_dict"], read_policy_content(shipped)["state_dict"]
    same = ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)
    if not same:
        raise ValueError(
            f"the last checkpoint of {run_dir} is not the policy its train cell shipped ({shipped}): the folder "
            "holds another run; move it away and re-make the run there"
        )


def provenance(command: str | None = None) -> dict[str, Any]:
    """The commit (and whether the tree had changes) and versions a result was made with, and the
    ``command`` that made it (default: this process's, :func:`command_line`)."""
    import torch

    here = os.path.dirname(os.path.abspath(__file__))

    def git(*args: str) -> str | None:
        try:
            return subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return None

    return {
        "commit": git("rev-parse", "HEAD"),
        "dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "torch": torch.__version__,
        "python": sys.version.split()[0],
        "cpu": cpu_numerics(),
        "command": command_line() if command is None else command,
    }


def command_line() -> str:
    """This process's command line as a result records it: the script's name and its arguments,
    paths from their checkout's root (:func:`portable_path`)."""
    return " ".join([os.path.basename(sys.argv[0]), *map(portable_path, sys.argv[1:])])


def cpu_numerics() -> str:
    """The CPU's vendor and the vector instructions torch's kernels use on it (``"AuthenticAMD AVX2"``).

    Why it is recorded: a learned policy's matmuls run in MKL, whose kernels differ between CPUs and
    round differently; over a 50-episode run a 1e-6 difference in a control can turn an episode's
    outcome, so a learned cell re-makes itself bit for bit only on a CPU of the same kind."""
    import torch

    vendor = "unknown"
    if os.path.isfile("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            vendor = next((line.split(":", 1)[1].strip() for line in f if line.startswith("vendor_id")), vendor)
    return f"{vendor} {torch.backends.cpu.get_cpu_capability()}"


def portable_path(arg: str) -> str:
    """``arg``, or, for an absolute path inside a git checkout, that path from the checkout's root
    (``/home/me/marl_crowd/docs/reproduction`` -> ``docs/reproduction``): a recorded command names
    no machine's folders."""
    if not os.path.isabs(arg):
        return arg
    folder = os.path.dirname(arg)
    while folder != os.path.dirname(folder):
        if os.path.exists(os.path.join(folder, ".git")):
            return os.path.relpath(arg, folder)
        folder = os.path.dirname(folder)
    return arg


def plan(cells: list[Cell], budget: Budget, store: ResultStore, redo: bool = False) -> list[Cell]:
    """The cells of ``cells`` a sweep runs, in order: those not done (``redo``: stale and failed
    ones too), and those blocked on a cell that runs before them; a line for each stale or failed
    cell it keeps. With ``redo``, an evaluation that is done but needs a train cell that runs goes
    after it: it runs when the re-trained policy differs from the one it evaluated (stale then)."""
    todo: list[Cell] = []
    for cell in cells:
        state = status(cell, budget, store)
        after_training = any(c.id in cell.needs for c in todo)
        if (
            state == "todo"
            or (state in ("stale", "failed") and redo)
            or (state == "blocked" and after_training)
            or (state == "done" and redo and after_training)
        ):
            todo.append(cell)
        elif state == "stale":
            print(f"skip {cell.id}: its saved result was made with other settings (--redo replaces it)")
        elif state == "failed":
            print(
                f"skip {cell.id}: it failed before ({store.failure(cell, spec(cell, budget, store))}; "
                "--redo retries it)"
            )
    return todo


@dataclass(frozen=True)
class Outcome:
    """What running a cell came to: ``state`` ``done`` (its result saved), ``failed`` (its error
    recorded, in ``message``) or ``skipped`` (why, in ``message``); ``seconds`` of work, and
    ``success_rate`` (mean, std) % of a result that has one."""

    cell: str
    state: str
    message: str = ""
    seconds: float = 0.0
    success_rate: tuple[float, float] | None = None


def run_cell(
    cell: Cell,
    budget: Budget,
    store: ResultStore,
    runs_root: str,
    threads: int | None,
    redo: bool = False,
    command: str | None = None,
) -> Outcome:
    """Run ``cell`` now if it can run (not blocked, not done, not failed unless ``redo``, claimed
    from other sweeps) and save its result or its failure in ``store``: what a local sweep does for
    each cell of its :func:`plan`, and a cluster's worker for the cell it was given (``command``:
    the sweep's command line, recorded in the result; default this process's)."""
    state = status(cell, budget, store)
    if state == "blocked":
        return Outcome(cell.id, "skipped", f"needs {', '.join(cell.needs)}, which did not finish")
    if state == "done" or (state == "failed" and not redo) or not store.claim(cell):
        return Outcome(cell.id, "skipped", "done or being run by another sweep")
    t0 = time.perf_counter()
    try:
        if cell.kind == "train":
            result = run_train(cell, budget, store, runs_root, threads)
        elif cell.kind in ("tune", "ablate"):
            result = run_short(cell, budget, store, runs_root, threads)
        elif cell.kind == "select":
            result = run_select(cell, budget, store, runs_root)
        else:
            result = run_eval(cell, budget, store)
        elapsed = time.perf_counter() - t0
        store.write(cell, spec(cell, budget, store), {**result, "provenance": provenance(command)}, overwrite=True)
    except (RuntimeError, ValueError) as error:  # this cell cannot run (e.g. agents that cannot be placed)
        store.write_failure(cell, spec(cell, budget, store), f"{type(error).__name__}: {error}")
        return Outcome(cell.id, "failed", str(error))
    finally:
        store.release(cell)
    sr = result.get("summary", {}).get("success_rate")
    return Outcome(cell.id, "done", seconds=elapsed, success_rate=None if sr is None else (sr["mean"], sr["std"]))


def run_cells(
    cells: list[Cell],
    budget: Budget,
    store: ResultStore,
    runs_root: str,
    redo: bool = False,
    stop_after: float | None = None,
    threads: int | None = None,
    on_result=None,
) -> Progress:
    """Run the cells of :func:`plan` one after another in this process, printing a line per cell
    with the ETA. Stops starting cells after ``stop_after`` seconds. ``on_result()`` is called
    after each finished cell (e.g. to rewrite the report)."""
    todo = plan(cells, budget, store, redo)
    progress, start = Progress(len(todo)), time.perf_counter()
    for i, cell in enumerate(todo):
        if stop_after is not None and time.perf_counter() - start > stop_after:
            print(f"stopping: --stop-after {stop_after:.0f} s reached; {len(todo) - i} cells left")
            break
        outcome = run_cell(cell, budget, store, runs_root, threads, redo)
        print(progress.line(outcome, cell.kind, todo[i + 1 :], budget), flush=True)
        if outcome.state == "done" and on_result is not None:
            on_result()
    return progress


def _duration(seconds: float) -> str:
    minutes = int(seconds // 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{minutes} min {int(seconds % 60):02d} s"
