"""A training run's saved checkpoints scored with the protocol, and the rule that picks one.

:func:`score_checkpoints` exports each chosen ``model_<it>.pt`` as ``train.py --export`` would and
evaluates it like a policy file (``scripts/evaluate_checkpoints.py`` prints and plots the scores;
the reproduction's checkpoint-selection cells ship the best one). :func:`best_score` is the
selection rule, the same for every method: the highest mean SR, the earliest of equals. The scores
it reads must come from seeds the reported results do not use (the validation seeds, 2000..): a
checkpoint chosen on the reported seeds would flatter its run.
"""

from __future__ import annotations

import os
import tempfile
import time
from typing import Any

from marl_crowd import learning_curves, training
from marl_crowd.evaluation import evaluate


def chosen_checkpoints(run_dir: str, every: int) -> list[tuple[int, str]]:
    """(iteration, path) of the run's checkpoints whose iteration is a multiple of ``every``, and
    its last one, by iteration."""
    if every < 1:
        raise ValueError(f"every must be >= 1 iteration, got {every}")
    found = [(int(os.path.basename(p)[6:-3]), p) for p in training.checkpoints(run_dir)]
    if not found:
        raise FileNotFoundError(f"{run_dir} has no model_<it>.pt checkpoint")
    return [(it, path) for k, (it, path) in enumerate(found) if it % every == 0 or k == len(found) - 1]


def score_checkpoints(
    run_dir: str,
    every: int = 100,
    seeds: int = 5,
    episodes: int = 50,
    first_seed: int = 2000,
    world: dict[str, Any] | None = None,
    policy_dir: str | None = None,
    metrics: tuple[str, ...] = (),
) -> list[dict[str, Any]]:
    """Per chosen checkpoint: ``iteration``, ``env_steps``, ``checkpoint`` (its file name) and the
    evaluation's ``summary`` (``evaluate``'s, with ``world`` options and extra ``metrics``). With
    ``policy_dir`` the exported policies are kept there as ``model_<it>.pt``; else they are scratch."""
    cfg = training.load_config(run_dir)
    chosen = chosen_checkpoints(run_dir, every)
    runner, env = training.make_runner(cfg)  # no log_dir: nothing is written to the run
    steps_per_iteration = learning_curves.steps_per_iteration(run_dir)
    scores, start = [], time.perf_counter()
    with tempfile.TemporaryDirectory() as scratch:
        folder = policy_dir or scratch
        for k, (iteration, checkpoint) in enumerate(chosen):
            training.load_checkpoint(runner, checkpoint)
            path = os.path.join(folder, f"model_{iteration}.pt")
            training.export_run_policy(runner, env, cfg, path)
            result = evaluate(
                path, seeds=seeds, episodes=episodes, first_seed=first_seed, metrics=metrics, **(world or {})
            )
            # a checkpoint saved after iteration i has trained i + 1 iterations (model_0 after the first)
            scores.append(
                {
                    "iteration": iteration,
                    "env_steps": (iteration + 1) * steps_per_iteration,
                    "checkpoint": os.path.basename(checkpoint),
                    "summary": result["summary"],
                }
            )
            elapsed = time.perf_counter() - start
            eta = elapsed / (k + 1) * (len(chosen) - k - 1)
            print(
                f"[{k + 1}/{len(chosen)}] {os.path.basename(checkpoint)}: SR "
                f"{result['summary']['success_rate']['mean']:.1f} %; ETA {eta:.0f} s",
                flush=True,
            )
    return scores


def best_score(scores: list[dict[str, Any]]) -> int:
    """The index of the score with the highest mean SR, the earliest of equals (scores in iteration
    order, as :func:`score_checkpoints` gives them)."""
    if not scores:
        raise ValueError("no checkpoint scores to choose from")
    return max(range(len(scores)), key=lambda k: (scores[k]["summary"]["success_rate"]["mean"], -k))
