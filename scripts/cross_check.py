"""Evaluate controllers and policy files in the authors' simulator and in ours, side by side (issue 25, item 3).

    python scripts/cross_check.py --peer-repo <clone>        # every optimisation row and shipped policy
    python scripts/cross_check.py --peer-repo <clone> --controllers cbf_qp docs/reproduction/policies/ppo_unicycle_s0.pt
    python scripts/cross_check.py --peer-repo <clone> --robot-models unicycle --seeds 2 --episodes 10

``<clone>`` is a checkout of the authors' repository (``marl_crowd`` and their dependencies in one
Python: ``python -m venv --system-site-packages ../peer-venv`` and ``../peer-venv/bin/pip install --no-deps
"omegaconf==2.3.0" "antlr4-python3-runtime==4.9.3" "hydra-core==1.3.2"``). In their simulator a controller
runs in their evaluation loop (``scripts/eval.py``): their env (``SocialNavVarNum``, their default config,
pedestrian motion noise on) reset with seed ``s + k`` for episode ``k`` of each evaluation seed ``s`` in
100, 200, ..., their observation handed to our controller as it is (the first ``8 + 6 K`` entries: the same
layout as ours, nearest pedestrians first, ``tests/test_golden_transitions.py``), its control passed to
``env.step`` until their ``terminated``. In ours the same controller runs our protocol (evaluation seeds
1000.., the Table I cell). Their config evaluates 20 episodes per seed; ``--episodes`` defaults to the 50 of
our protocol. A policy file runs with the world options it records (its ``robot_heading`` among them) in
ours; in theirs the heading is whatever their simulator reports.

Results accumulate in ``--out`` (default ``results/cross_check.json``), one entry per controller, robot model
and protocol: an entry already there is kept and not re-run, so an interrupted check goes on where it
stopped. The table (``--table``, also printed at the end) gives SR in both simulators and their difference.
"""

from __future__ import annotations

import glob
import json
import os
import sys
import time
from typing import Any

import numpy as np
import torch
from peer_sim import (  # scripts/peer_sim.py, beside this script
    PEER_EVAL_SEEDS,
    PEER_REPOSITORY,
    PEER_ROBOT_MODELS,
    PeerSimulator,
)

from marl_crowd.cli import make_parser, positive_int
from marl_crowd.config import world_config
from marl_crowd.controllers import make_controller
from marl_crowd.evaluation import controller_world_options, evaluate
from marl_crowd.policies.files import write_json_file, write_text_file
from marl_crowd.threads import apply_threads_argument
from marl_crowd.world import CrowdWorld

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: The optimisation rows of Table I (the oracle is privileged: it reads our world, not an observation).
OPTIMISATION_CONTROLLERS = ("goal_seeking", "orca", "cbf_qp", "cvar_bf_qp", "adaptive_cvar_bf")
SHIPPED_POLICIES = os.path.join("docs", "reproduction", "policies")
#: Both simulators are scored in the reward scale of the authors' code.
OUR_WORLD = {"reward_set": "paper_code"}
OUR_FIRST_SEED = 1000


def default_controllers(robot_model: str) -> list[str]:
    """The optimisation rows and every shipped policy of ``robot_model``."""
    policies = sorted(glob.glob(os.path.join(ROOT, SHIPPED_POLICIES, f"*_{robot_model}_s*.pt")))
    return [*OPTIMISATION_CONTROLLERS, *(os.path.relpath(p, ROOT) for p in policies)]


def controller_for_peer(name: str, robot_model: str) -> tuple[Any, int]:
    """``name`` built for our world as its evaluation would build it, and how many entries of their
    observation it reads; ValueError when its observation layout is not the one their env gives."""
    options = controller_world_options(name, {"robot_model": robot_model, **OUR_WORLD})
    world = CrowdWorld(1, world_config(**options), seed=0)
    layout = world.layout
    if layout.frame != "world" or layout.num_robot_obstacles:
        raise ValueError(
            f"{name} observes in the {layout.frame!r} frame with {layout.num_robot_obstacles} robot "
            "slots; their env gives world-frame observations of pedestrians only"
        )
    return make_controller(name, world), layout.robot_state_dim + layout.num_obstacles * layout.obstacle_dim


def with_our_conventions(obs: np.ndarray, previous_theta: float | None) -> np.ndarray:
    """Their unicycle observation as our world reports the same state (docs/fidelity.md, golden
    transitions): the heading wrapped into [-pi, pi) (theirs is drawn in [0, 2 pi) at reset) and the
    velocity along the heading the robot moved with, ``previous_theta`` (theirs is along the heading
    after the step); None at a reset, where the velocity is zero."""
    obs = np.array(obs, dtype=np.float64)
    theta = obs[6]
    if previous_theta is not None:
        speed = obs[4] * np.cos(theta) + obs[5] * np.sin(theta)  # signed: the unicycle may reverse
        obs[4:6] = speed * np.cos(previous_theta), speed * np.sin(previous_theta)
    obs[6] = (theta + np.pi) % (2 * np.pi) - np.pi
    return obs.astype(np.float32)


def run_in_peer(
    peer: PeerSimulator, name: str, robot_model: str, seeds: int, episodes: int, our_conventions: bool = False
) -> dict[str, Any]:
    """Success, collision and timeout rates (%), mean return and steps of ``name`` in their evaluation
    loop; with ``our_conventions`` a unicycle sees their observation as our world reports it
    (:func:`with_our_conventions`)."""
    controller, width = controller_for_peer(name, robot_model)
    env = peer.make_env(robot_model)
    outcomes = {"success": 0, "collision": 0, "timeout": 0}
    returns, lengths, start = [], [], time.perf_counter()
    total = seeds * episodes
    try:
        for i, seed in enumerate(PEER_EVAL_SEEDS[:seeds]):
            for k in range(episodes):
                obs, _ = env.reset(seed=seed + k)
                controller.reset(torch.ones(1, dtype=torch.bool))
                done, ret, steps, info, previous_theta = False, 0.0, 0, {}, None
                while not done:
                    seen = np.asarray(obs[:width], np.float32)
                    if our_conventions and robot_model == "unicycle":
                        seen, previous_theta = with_our_conventions(seen, previous_theta), float(obs[6])
                    with torch.no_grad():
                        control = controller(torch.as_tensor(seen)[None])
                    obs, reward, terminated, truncated, info = env.step(control[0].numpy().astype(np.float32))
                    done, ret, steps = bool(terminated or truncated), ret + float(reward), steps + 1
                for outcome in outcomes:
                    outcomes[outcome] += bool(info.get(f"is_{outcome}", False))
                returns.append(ret)
                lengths.append(steps)
            done_episodes = (i + 1) * episodes
            rate = done_episodes / (time.perf_counter() - start)
            print(
                f"  theirs: {done_episodes}/{total} episodes, {rate:.1f} episodes/s, "
                f"ETA {(total - done_episodes) / rate:.0f} s",
                flush=True,
            )
    finally:
        env.close()
    return {
        **{f"{k}_rate": 100.0 * v / total for k, v in outcomes.items()},
        "avg_return": float(np.mean(returns)),
        "episode_steps": float(np.mean(lengths)),
        "episodes": total,
        "wall_seconds": time.perf_counter() - start,
    }


def run_in_ours(name: str, robot_model: str, seeds: int, episodes: int) -> dict[str, Any]:
    """The same rates in our world with our protocol (seeds from 1000)."""
    start = time.perf_counter()
    result = evaluate(
        name, seeds=seeds, episodes=episodes, first_seed=OUR_FIRST_SEED, robot_model=robot_model, **OUR_WORLD
    )
    summary = result["summary"]
    return {
        **{key: summary[key]["mean"] for key in ("success_rate", "collision_rate", "timeout_rate")},
        "avg_return": summary["avg_return"]["mean"],
        "episodes": seeds * episodes,
        "world": result["world"],
        "wall_seconds": time.perf_counter() - start,
    }


def entry_key(name: str, robot_model: str, seeds: int, episodes: int, our_conventions: bool = False) -> str:
    return f"{name} | {robot_model} | {seeds}x{episodes}" + (" | our conventions" if our_conventions else "")


def table(entries: dict[str, dict[str, Any]]) -> str:
    """Markdown: SR (%) of each entry in our world and theirs, and theirs minus ours."""
    lines = [
        "| controller | robot | ours SR | theirs SR | theirs − ours ± SE | ours CR | theirs CR | episodes |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for entry in entries.values():
        ours, theirs = entry["ours"], entry["theirs"]
        name = os.path.basename(entry["controller"]).removesuffix(".pt")
        if entry.get("our_conventions"):
            name += " (theirs seen with our conventions)"
        # the standard error of a difference of two success rates over independent episodes, in points
        n = entry["seeds"] * entry["episodes"]
        p, q = ours["success_rate"] / 100, theirs["success_rate"] / 100
        se = 100 * ((p * (1 - p) + q * (1 - q)) / n) ** 0.5
        lines.append(
            f"| {name} | {entry['robot_model']} | {ours['success_rate']:.1f} | {theirs['success_rate']:.1f} "
            f"| {theirs['success_rate'] - ours['success_rate']:+.1f} ± {se:.1f} | "
            f"{ours['collision_rate']:.1f} | {theirs['collision_rate']:.1f} | {entry['seeds']} x "
            f"{entry['episodes']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = make_parser(__doc__, world_options=False)
    parser.add_argument("--peer-repo", required=True, help="a clone of the authors' repository")
    parser.add_argument(
        "--controllers",
        nargs="+",
        metavar="NAME",
        help="controllers or policy files (default: the optimisation rows of Table I and every "
        f"shipped policy under {SHIPPED_POLICIES} of each robot model)",
    )
    parser.add_argument("--robot-models", nargs="+", choices=PEER_ROBOT_MODELS, default=list(PEER_ROBOT_MODELS))
    parser.add_argument(
        "--seeds",
        type=positive_int,
        default=len(PEER_EVAL_SEEDS),
        help=f"evaluation seeds in each simulator, at most {len(PEER_EVAL_SEEDS)} (theirs: 100, 200, "
        "...; ours: 1000, 1001, ...)",
    )
    parser.add_argument("--episodes", type=positive_int, default=50, help="episodes per seed")
    parser.add_argument(
        "--out",
        default=os.path.join("results", "cross_check.json"),
        help="results file: entries in it are kept and not re-run",
    )
    parser.add_argument("--table", help="also write the markdown table here")
    parser.add_argument(
        "--our-conventions",
        action="store_true",
        help="a diagnostic: in their simulator, hand a unicycle controller their observation with our "
        "world's conventions (heading wrapped into [-pi, pi), velocity along the heading it moved "
        "with), to measure what their two conventions cost a policy trained in ours",
    )
    args = parser.parse_args(argv)
    if args.seeds > len(PEER_EVAL_SEEDS):
        parser.error(f"--seeds must be at most {len(PEER_EVAL_SEEDS)} (their evaluation seeds), got {args.seeds}")
    apply_threads_argument(args)
    try:
        peer = PeerSimulator(args.peer_repo)
    except (ValueError, ImportError) as error:
        parser.error(str(error))
    entries: dict[str, dict[str, Any]] = {}
    if os.path.exists(args.out):
        try:
            with open(args.out, encoding="utf-8") as f:
                saved = json.load(f)
            entries = saved["entries"]
        except (ValueError, KeyError, TypeError) as error:
            parser.error(f"--out {args.out} is not a cross-check results file ({error}); name another file")
        if saved.get("peer_commit") != peer.commit:
            parser.error(
                f"--out {args.out} holds results of peer commit {saved.get('peer_commit')}, the clone is at "
                f"{peer.commit}; name another file"
            )

    todo = [(name, model) for model in args.robot_models for name in (args.controllers or default_controllers(model))]
    for i, (name, model) in enumerate(todo):
        key = entry_key(name, model, args.seeds, args.episodes, args.our_conventions)
        if key in entries:
            print(f"[{i + 1}/{len(todo)}] {key}: kept from {args.out}")
            continue
        print(f"[{i + 1}/{len(todo)}] {key}", flush=True)
        try:
            theirs = run_in_peer(peer, name, model, args.seeds, args.episodes, args.our_conventions)
        except ValueError as error:
            print(f"  skipped: {error}", file=sys.stderr)
            continue
        ours = run_in_ours(name, model, args.seeds, args.episodes)
        entries[key] = {
            "controller": name,
            "robot_model": model,
            "seeds": args.seeds,
            "episodes": args.episodes,
            "our_conventions": args.our_conventions,
            "ours": ours,
            "theirs": theirs,
        }
        print(f"  SR ours {ours['success_rate']:.1f} %, theirs {theirs['success_rate']:.1f} %", flush=True)
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        write_json_file(
            {"peer_repository": PEER_REPOSITORY, "peer_commit": peer.commit, "entries": entries}, args.out, indent=1
        )
    text = table(entries)
    print(text)
    if args.table:
        write_text_file(text, args.table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
