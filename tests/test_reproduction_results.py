"""The committed reproduction results re-make themselves: the first evaluation run (seed 1000, 50
episodes) of every committed default-world cell, optimisation rows and shipped policies alike, is
evaluated again and must equal the stored run exactly (evaluation is deterministic on the CPU).
A change that alters what a committed cell measured fails here until the cell is re-run."""

from __future__ import annotations

import json
import math
import os

import pytest

from marl_crowd.evaluation import evaluate
from marl_crowd.reproduction.experiment import CASES, ROW_BY_NAME
from marl_crowd.reproduction.store import ResultStore

ROOT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "reproduction")
#: The privileged oracle peeks 25 steps ahead for every robot-step (~4 ms): its cells stay out.
SKIPPED_ROWS = ("oracle",)


def committed_default_cells() -> list[str]:
    store = ResultStore(ROOT)
    return sorted(cell for cell, result in store.results("eval").items()
                  if result["spec"]["world"] == {"robot_model": result["spec"]["world"]["robot_model"],
                                                 "reward_set": "paper_code", **CASES["default"]}
                  and result["spec"]["row"] not in SKIPPED_ROWS)


@pytest.mark.parametrize("cell", committed_default_cells())
def test_a_committed_cell_re_evaluates_to_its_first_run(cell):
    store = ResultStore(ROOT)
    result = store.results("eval")[cell]
    spec = result["spec"]
    controller = result["controller"]
    if ROW_BY_NAME[spec["row"]].learned:  # a shipped policy, relative to the store's root
        controller = os.path.join(ROOT, controller)
    again = evaluate(controller, seeds=1, episodes=spec["episodes"], first_seed=spec["first_seed"], **spec["world"])
    stored, fresh = result["runs"][0], again["runs"][0]
    assert stored["seed"] == fresh["seed"] == spec["first_seed"]
    for metric, value in stored.items():
        if isinstance(value, float) and math.isnan(value):
            assert math.isnan(fresh[metric]), metric
        else:
            assert fresh[metric] == pytest.approx(value, rel=1e-6, abs=1e-9), metric


def test_there_are_committed_cells_to_check():
    cells = committed_default_cells()
    assert len(cells) >= 8, cells  # the optimisation rows of Table I for both robots, at least
    assert all(json.load(open(os.path.join(ROOT, "cells", f"{c}.json")))["cell"] == c for c in cells)
