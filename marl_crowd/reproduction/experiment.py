"""The reproduction's grid: rows (methods), cases (worlds), budgets, and the cells they make.

A **train cell** trains one learned method for one robot model and training seed and ships its
``policy.pt``; an **eval cell** evaluates one row (a controller, or a shipped policy, possibly
with ``+sf``) in one case with the paper's protocol (10 seeds x 50 episodes). Experiments are
the sets of eval cells behind each table and figure; the train cells they need come with them.
Cell ids (``train/cvar_bf_unicycle_s0``, ``eval/ppo+sf_single_integrator_s1_ood_dense``) are
what ``scripts/reproduce.py --only`` matches.

The ``tuning`` experiment gives every learned method the same number of **tune cells**
(``tune/<method>_<robot_model>_t<k>``): a short training run with one set of training options
(:data:`COMMON_TRIALS`, then the method's own :data:`METHOD_TRIALS`), evaluated on validation
seeds disjoint from the reported ones. A budget's ``search_trials`` add trials after those,
whose options Optuna's TPE samples from the results of the earlier ones
(``marl_crowd.reproduction.search``): trial k needs the trials before its batch. A train cell
needs its method's tune cells and trains with the options of the one with the highest validation
SR (``marl_crowd.reproduction.run.chosen_options``).

The ``selection`` experiment is the checkpoint-selection protocol beside the fixed budget: a
**select cell** (``select/<row>_<robot_model>_s<seed>``) scores every checkpoint its train cell's
run saved on the validation seeds, ships the best (:func:`marl_crowd.checkpoint_scores.best_score`,
the same rule for every method) and evaluates it with the protocol in the paper's world, so that a
run that peaked early and ended lower shows as such.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, TypeVar

ROBOT_MODELS = ("single_integrator", "unicycle")
#: Pedestrian counts of the density figure (the paper's unicycle figure spans 5...35).
DENSITIES = (5, 10, 15, 20, 25, 30, 35)
#: The world options of each evaluation case; "default" is the paper's world (20 SFM pedestrians).
CASES: dict[str, dict[str, Any]] = {
    "default": {},
    "ood_orca": {"pedestrian_policy": "orca"},  # Table II case I
    "ood_dense": {"num_pedestrians": 30},  # case II
    "ood_large": {"pedestrian_radius": 0.5},  # case III
    **{f"density_{n}": {"num_pedestrians": n} for n in DENSITIES if n != 20},  # 20 is "default"
}
#: Diagnostic cases, not the paper's: name -> (the case whose world and paper values it shares, the
#: learned policies' options there; policy-file options, ``marl_crowd.policies.robots.registry``). Only
#: learned rows are evaluated in them. ``ood_large_held`` is case III with the policy's observation
#: normaliser mapping the pedestrian radius, constant in training, to its training value
#: (``hold_unseen_inputs``): the network sees the world change but not a 10-sigma input; the safety
#: layers read the true radius.
DIAGNOSTIC_CASES: dict[str, tuple[str, dict[str, Any]]] = {
    "ood_large_held": ("ood_large", {"hold_unseen_inputs": True}),
}
CASES.update({name: CASES[base] for name, (base, _) in DIAGNOSTIC_CASES.items()})
#: The paper's world on the tuning trials' validation seeds (the ``budget`` experiment): a training
#: cell's final policy scored where its tuning trial was, which for seed 0 is the same run stopped
#: at the tuning budget -- what the longer budget bought, on the same episodes.
VALIDATION_CASE = "validation"
CASES[VALIDATION_CASE] = {}
EVAL_FIRST_SEED = 1000  # evaluation seeds 1000..1009: disjoint from every training seed
VALIDATION_FIRST_SEED = 2000  # tuning is judged on seeds 2000.., never on the reported ones


@dataclass(frozen=True)
class Row:
    """A row of the tables: ``name`` (its id), ``label`` (as the paper prints it), ``family``
    (Opt., RL, RL+Opt., or bound), and either a ``controller`` name or a learned ``method``
    (``scripts/train.py --method``) whose policy is evaluated, ``filtered`` with ``+sf``."""

    name: str
    label: str
    family: str
    controller: str | None = None
    method: str | None = None
    filtered: bool = False

    @property
    def learned(self) -> bool:
        return self.method is not None


ROWS: tuple[Row, ...] = (
    Row("orca", "ORCA", "Opt.", controller="orca"),
    Row("cbf_qp", "CBF-QP", "Opt.", controller="cbf_qp"),
    Row("cvar_bf_qp", "CVaR-BF-QP", "Opt.", controller="cvar_bf_qp"),
    Row("adaptive_cvar_bf", "Adaptive-CVaR-BF", "Opt.", controller="adaptive_cvar_bf"),
    Row("ppo", "Vanilla RL", "RL", method="ppo"),
    Row("crowdnav_cv", "CrowdNav++ (const vel)", "RL", method="crowdnav_cv"),
    Row("crowdnav_inferred", "CrowdNav++ (inferred)", "RL", method="crowdnav_inferred"),
    Row("ppo+sf", "Vanilla RL + SF", "RL+Opt.", method="ppo", filtered=True),
    Row("crowdnav_cv+sf", "CrowdNav++ (const vel) + SF", "RL+Opt.", method="crowdnav_cv", filtered=True),
    Row("crowdnav_inferred+sf", "CrowdNav++ (inferred) + SF", "RL+Opt.", method="crowdnav_inferred", filtered=True),
    Row("barriernet", "BarrierNet", "RL+Opt.", method="barriernet"),
    Row("cvar_bf", "Proposed", "RL+Opt.", method="cvar_bf"),
    Row("oracle", "Oracle (ours, privileged)", "bound", controller="oracle"),
)
ROW_BY_NAME = {row.name: row for row in ROWS}
TABLE_II_ROWS = ("cvar_bf_qp", "ppo", "ppo+sf", "cvar_bf")
TABLE_II_CASES = ("ood_orca", "ood_dense", "ood_large", "ood_large_held")


def table_ii_rows(case: str) -> tuple[str, ...]:
    """The rows of Table II evaluated in ``case``: all, or the learned ones in a diagnostic case."""
    return tuple(name for name in TABLE_II_ROWS if case not in DIAGNOSTIC_CASES or ROW_BY_NAME[name].learned)


@dataclass(frozen=True)
class Budget:
    """How much each cell gets: training (the same for every learned method of a robot model:
    ``iterations`` x ``num_envs`` x ``steps_per_env`` environment steps) and the evaluation
    protocol (``eval_seeds`` runs x ``eval_episodes`` episodes), and how many training seeds."""

    name: str
    iterations: int
    num_envs: int
    steps_per_env: int
    train_seeds: int
    eval_seeds: int
    eval_episodes: int
    description: str
    tune_iterations: int = 60
    validation_seeds: int = 5
    #: Tuning trials per method sampled by TPE after the hand-listed ones (:func:`trials`), and how
    #: many of them are sampled at a time from the same finished trials (they can run side by side).
    search_trials: int = 0
    search_batch: int = 4

    def __post_init__(self) -> None:
        if self.search_trials < 0:
            raise ValueError(f"search_trials must be >= 0, got {self.search_trials}")
        if self.search_batch < 1:
            raise ValueError(f"search_batch must be >= 1, got {self.search_batch}")

    @property
    def env_steps(self) -> int:
        return self.iterations * self.num_envs * self.steps_per_env


BUDGETS: dict[str, Budget] = {
    # The authors trained 20 M steps (their config/trainer/ppo.yaml); half of it keeps a run near
    # 10 minutes here. Tuning trials get half again.
    "full": Budget(
        "full",
        600,
        512,
        32,
        3,
        10,
        50,
        "the reported sweep: 9.8 M environment steps per training run (tuning trials 4.9 M), 3 training "
        "seeds, the paper's 10 x 50 protocol",
        tune_iterations=300,
    ),
    "short": Budget(
        "short",
        120,
        512,
        32,
        1,
        10,
        50,
        "a quick look: 2.0 M steps per run (tuning trials 1.0 M), one training seed, the full protocol",
        tune_iterations=60,
    ),
    "smoke": Budget(
        "smoke",
        2,
        16,
        8,
        1,
        2,
        4,
        "a check that every cell runs: seconds per cell",
        tune_iterations=2,
        validation_seeds=2,
    ),
}

#: PPO as the authors' code trains it (config/trainer/ppo.yaml: lr 1e-4, entropy 0.01, lambda
#: 0.98, 8 epochs of 32 minibatches, target KL 0.02).
AUTHORS_PPO: dict[str, Any] = {
    "learning_rate": 1e-4,
    "entropy_coef": 0.01,
    "lam": 0.98,
    "num_learning_epochs": 8,
    "num_mini_batches": 32,
    "desired_kl": 0.02,
}
#: Training options every learned method is tried with (the first: TrainConfig's defaults).
COMMON_TRIALS: tuple[dict[str, Any], ...] = ({}, AUTHORS_PPO)
#: One more trial per method, of its own settings (the same count for every method).
METHOD_TRIALS: dict[str, tuple[dict[str, Any], ...]] = {
    "ppo": ({"hidden_dims": (256, 256)},),
    # alpha 1: the gain our runs of the authors' simulator used (issue 10); their config/env/env.yaml has 2,
    # TrainConfig's default, with which our optimisation rows match Table I
    "cvar_bf": ({"alpha": 1.0},),
    "crowdnav_cv": ({"hidden_dims": (256, 256)},),
    "crowdnav_inferred": ({"hidden_dims": (256, 256)},),
    "barriernet": ({"hidden_dims": (256, 256)},),
}


#: The ablations the paper implies, of the proposed method (``cvar_bf``): variant -> (method,
#: training options over the proposed method's chosen tuning trial, so that a variant changes one
#: thing of the method as the sweep trains it). Each is trained once (seed 0) with a tuning trial's
#: budget and evaluated with the protocol (the reported seeds), ``through_layer`` being the method
#: itself in the same budget.
ABLATED_METHOD = "cvar_bf"
ABLATIONS: dict[str, tuple[str, dict[str, Any]]] = {
    "through_layer": ("cvar_bf", {}),
    "latent": ("cvar_bf_latent", {}),  # the Gaussian over the layer's inputs (the paper's code)
    "beta_only": ("cvar_bf", {"learned_parameters": "beta"}),  # Delta R = 0
    "delta_r_only": ("cvar_bf", {"learned_parameters": "delta_r"}),  # beta = 0.1, the CVaR-BF-QP's
    "u_nom_only": ("cvar_bf", {"learned_parameters": "none"}),  # RL through the fixed CVaR-BF-QP
    "smooth_max": ("cvar_bf", {"mode_rows": "smooth_max"}),  # the code's one row over the GMM modes
}


def trials(method: str) -> tuple[dict[str, Any], ...]:
    """The training options of each tuning trial of ``method``."""
    return COMMON_TRIALS + METHOD_TRIALS.get(method, ())


@dataclass(frozen=True)
class Cell:
    """One unit of work; ``kind`` is one of :data:`CELL_KINDS`. Train cells have ``method``, eval
    cells ``row`` and ``case``, select cells ``row`` (a learned row without ``+sf``), ``method`` (its
    method) and ``case`` (the paper's world); all have ``robot_model`` and (learned) ``seed``."""

    kind: str
    robot_model: str
    method: str | None = None
    row: str | None = None
    case: str | None = None
    seed: int | None = None
    trial: int | None = None
    variant: str | None = None
    needs: tuple[str, ...] = field(default=(), compare=False)

    @property
    def id(self) -> str:
        seed = "" if self.seed is None else f"_s{self.seed}"
        if self.kind == "train":
            return f"train/{self.method}_{self.robot_model}{seed}"
        if self.kind == "tune":
            return f"tune/{self.method}_{self.robot_model}_t{self.trial}"
        if self.kind == "ablate":
            return f"ablate/{self.variant}_{self.robot_model}"
        if self.kind == "select":
            return f"select/{self.row}_{self.robot_model}{seed}"
        return f"eval/{self.row}_{self.robot_model}{seed}_{self.case}"

    @property
    def policy_name(self) -> str:
        """File name of the policy a train or select cell ships (``<method>_<robot_model>_s<seed>.pt``)."""
        return f"{self.method}_{self.robot_model}_s{self.seed}.pt"

    @property
    def table_row(self) -> Row:
        """The row an eval cell evaluates."""
        return ROW_BY_NAME[required(self.row, f"the row of {self.id}")]

    @property
    def sampled(self) -> bool:
        """Whether a tune cell is a search trial (its options sampled, not listed in :func:`trials`)."""
        return self.kind == "tune" and required(self.trial, f"the trial of {self.id}") >= len(
            trials(required(self.method, f"the method of {self.id}"))
        )

    @property
    def trial_options(self) -> dict[str, Any]:
        """The training options of a tune cell's hand-listed trial (a search trial's are sampled
        from the results of the trials before it: ``marl_crowd.reproduction.search``)."""
        method, trial = (
            required(self.method, f"the method of {self.id}"),
            required(self.trial, f"the trial of {self.id}"),
        )
        if self.sampled:
            raise LookupError(f"{self.id} is a search trial: its options are sampled (reproduction.search)")
        return trials(method)[trial]

    @property
    def ablation(self) -> tuple[str, dict[str, Any]]:
        """(method, training options) of an ablate cell's variant."""
        return ABLATIONS[required(self.variant, f"the variant of {self.id}")]


T = TypeVar("T")


def required(value: T | None, what: str) -> T:
    """``value``, a field that its cell's kind always sets (see :class:`Cell`); a LookupError naming
    ``what`` where it is missing (a cell built wrong)."""
    if value is None:
        raise LookupError(f"{what} is missing")
    return value


def tuning_cells(method: str, robot_model: str, budget: Budget | None = None) -> list[Cell]:
    """``method``'s tuning trials for ``robot_model``, trial 0 first: the hand-listed ones, then
    ``budget``'s search trials (none without a budget), each needing the trials before its batch."""
    listed = len(trials(method))
    cells = [Cell("tune", robot_model, method=method, seed=0, trial=k) for k in range(listed)]
    searched, batch = (0, 1) if budget is None else (budget.search_trials, budget.search_batch)
    for k in range(listed, listed + searched):
        batch_start = listed + (k - listed) // batch * batch
        history = tuple(cell.id for cell in cells[:batch_start])
        cells.append(Cell("tune", robot_model, method=method, seed=0, trial=k, needs=history))
    return cells


def tuning_ids(method: str, robot_model: str, budget: Budget | None = None) -> tuple[str, ...]:
    """The ids of ``method``'s tuning trials for ``robot_model`` (with ``budget``'s search trials)."""
    return tuple(cell.id for cell in tuning_cells(method, robot_model, budget))


def train_cell(method: str, robot_model: str, seed: int, budget: Budget | None = None) -> Cell:
    """The train cell of ``method`` for ``robot_model`` and training ``seed``; it needs the
    method's tuning trials (it trains with the best one's options), ``budget``'s search trials
    included."""
    return Cell("train", robot_model, method=method, seed=seed, needs=tuning_ids(method, robot_model, budget))


def select_cells(budget: Budget) -> list[Cell]:
    """The checkpoint-selection cells: every learned row without ``+sf``, robot model and training
    seed, each needing its train cell (whose run's checkpoints it scores)."""
    return [
        Cell(
            "select",
            model,
            method=row.method,
            row=row.name,
            case="default",
            seed=s,
            needs=(train_cell(row.method, model, s, budget).id,),
        )
        for model in ROBOT_MODELS
        for row in ROWS
        if row.method is not None and not row.filtered
        for s in range(budget.train_seeds)
    ]


def eval_cells(row: Row, robot_model: str, case: str, budget: Budget) -> list[Cell]:
    """The eval cells of ``row`` in ``case``: one, or one per training seed for a learned row."""
    if row.method is None:  # not learned
        return [Cell("eval", robot_model, row=row.name, case=case)]
    return [
        Cell(
            "eval",
            robot_model,
            row=row.name,
            case=case,
            seed=s,
            needs=(train_cell(row.method, robot_model, s, budget).id,),
        )
        for s in range(budget.train_seeds)
    ]


def experiment_cells(experiment: str, budget: Budget) -> list[Cell]:
    """The cells of ``experiment`` (``table1``, ``table2``, ``density``, ``budget``: eval cells; ``tuning``:
    tune cells, trial 0 of every method first; ``ablations``: ablate cells, single integrator first;
    ``selection``: select cells)."""
    cells: list[Cell] = []
    if experiment == "selection":
        return select_cells(budget)
    if experiment == "ablations":
        return [
            Cell(
                "ablate", model, method=method, seed=0, variant=variant, needs=tuning_ids(ABLATED_METHOD, model, budget)
            )
            for model in ROBOT_MODELS
            for variant, (method, _) in ABLATIONS.items()
        ]
    if experiment == "tuning":
        methods = list(dict.fromkeys(row.method for row in ROWS if row.method is not None))
        per_method = {(m, model): tuning_cells(m, model, budget) for m in methods for model in ROBOT_MODELS}
        count = max(len(cells) for cells in per_method.values())
        return [
            per_method[m, model][k]
            for model in ROBOT_MODELS
            for k in range(count)
            for m in methods
            if k < len(per_method[m, model])
        ]
    if experiment == "table1":
        for model in ROBOT_MODELS:
            for row in ROWS:
                cells += eval_cells(row, model, "default", budget)
    elif experiment == "table2":
        for case in TABLE_II_CASES:
            for name in table_ii_rows(case):
                cells += eval_cells(ROW_BY_NAME[name], "single_integrator", case, budget)
    elif experiment == "budget":
        for model in ROBOT_MODELS:
            for row in ROWS:
                if row.learned and not row.filtered:
                    cells += eval_cells(row, model, VALIDATION_CASE, budget)
    elif experiment == "density":
        for model in ROBOT_MODELS:
            for n in DENSITIES:
                case = "default" if n == 20 else f"density_{n}"
                for row in ROWS:
                    cells += eval_cells(row, model, case, budget)
    else:
        raise ValueError(f"experiment must be one of {EXPERIMENTS}, got {experiment!r}")
    return cells


EXPERIMENTS = ("table1", "table2", "density", "budget", "tuning", "ablations", "selection")
#: A sweep's experiments unless it names others: all but ``selection``, which needs the training runs'
#: folders (their checkpoints), kept only where the training ran.
DEFAULT_EXPERIMENTS = tuple(e for e in EXPERIMENTS if e != "selection")
#: What a cell does: a tuning trial, an ablation, a training run, an evaluation, a checkpoint selection.
CELL_KINDS = ("tune", "ablate", "train", "eval", "select")
#: Experiments of short runs that stand alone (no eval cells, no shipped policies).
SHORT_RUN_EXPERIMENTS = ("tuning", "ablations")


def all_cells(budget: Budget, experiments: tuple[str, ...] = EXPERIMENTS[:3]) -> list[Cell]:
    """Every cell of ``experiments`` (by default the tables and the figure; tuning is run on
    its own, before), train cells first in the order the eval cells need them, duplicates (a
    default-world cell is in Table I and the density figure) once."""
    tunes = [c for e in experiments if e in SHORT_RUN_EXPERIMENTS for c in experiment_cells(e, budget)]
    evals: dict[str, Cell] = {}
    for experiment in (e for e in experiments if e not in SHORT_RUN_EXPERIMENTS):
        for cell in experiment_cells(experiment, budget):
            evals.setdefault(cell.id, cell)
    trains: dict[str, Cell] = {}
    for cell in evals.values():
        if cell.needs:
            method = required(cell.table_row.method, f"the method of {cell.id}'s row")
            train = train_cell(method, cell.robot_model, required(cell.seed, f"the seed of {cell.id}"), budget)
            trains.setdefault(train.id, train)
    # seed 0 of every method before seed 1 of any, so a partial sweep fills whole tables first
    ordered = sorted(trains.values(), key=lambda c: (c.seed, ROBOT_MODELS.index(c.robot_model)))
    return tunes + ordered + list(evals.values())
