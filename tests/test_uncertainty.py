"""Bootstrap intervals and paired tests (marl_crowd.uncertainty) against closed forms and scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from marl_crowd.uncertainty import bootstrap_ci, paired_test

Z = stats.norm.ppf(0.975)


def half_width(interval):
    return (interval.high - interval.low) / 2.0


def test_one_level_bootstrap_matches_the_normal_interval_of_a_mean():
    rng = np.random.default_rng(1)
    runs = rng.normal(70.0, 5.0, size=400)
    interval = bootstrap_ci(runs, resamples=20_000)
    expected = Z * runs.std() / math.sqrt(runs.size)  # the bootstrap's variance uses the n denominator
    assert interval.mean == pytest.approx(runs.mean())
    assert half_width(interval) == pytest.approx(expected, rel=0.04)
    assert interval.low < runs.mean() < interval.high


def test_success_rates_of_bernoulli_episodes_match_the_wald_interval():
    rng = np.random.default_rng(2)
    outcomes = 100.0 * (rng.random(600) < 0.7)  # per-episode success in percent
    p = outcomes.mean() / 100.0
    interval = bootstrap_ci(outcomes, resamples=20_000)
    assert half_width(interval) == pytest.approx(100.0 * Z * math.sqrt(p * (1 - p) / outcomes.size), rel=0.04)


def test_two_stage_bootstrap_adds_the_training_seeds_spread():
    # 40 training seeds whose means differ (sd 4) x 10 runs each (sd 1 around its seed's mean).
    # The two-stage bootstrap's variance of the grand mean is var(seed means) / S + mean
    # within-seed variance / (S R), each with the n denominator (Davison & Hinkley, sec. 3.8).
    rng = np.random.default_rng(3)
    S, R = 40, 10
    values = rng.normal(70.0, 4.0, size=(S, 1)) + rng.normal(0.0, 1.0, size=(S, R))
    interval = bootstrap_ci(values, resamples=20_000)
    variance = values.mean(axis=1).var() / S + values.var(axis=1).mean() / (S * R)
    assert half_width(interval) == pytest.approx(Z * math.sqrt(variance), rel=0.05)
    runs_only = bootstrap_ci(values.reshape(1, -1), resamples=20_000)  # pooled runs hide the seeds' spread
    assert half_width(interval) > 2.5 * half_width(runs_only)


def test_same_seed_same_interval_and_bad_input_is_named():
    values = np.arange(10.0)
    assert bootstrap_ci(values, seed=4) == bootstrap_ci(values, seed=4)
    with pytest.raises(ValueError, match="level must be in"):
        bootstrap_ci(values, level=1.0)
    with pytest.raises(ValueError, match="resamples must be >= 100"):
        bootstrap_ci(values, resamples=10)
    with pytest.raises(ValueError, match="must be finite"):
        bootstrap_ci([1.0, float("nan")])
    with pytest.raises(ValueError, match="must share their runs"):
        paired_test(np.ones(10), np.ones(9))


def test_paired_test_by_hand_when_every_run_favours_one_method():
    # 10 runs all better by some amount: of the 2^10 sign patterns only all-plus and all-minus are as extreme
    a = np.array([72.0, 70, 75, 68, 71, 74, 69, 73, 70, 72])
    result = paired_test(a, a - np.linspace(0.5, 3.0, 10))
    assert result.p_value == pytest.approx(2 / 1024) and result.runs == 10
    assert result.difference == pytest.approx(np.linspace(0.5, 3.0, 10).mean())
    assert paired_test(a, a).p_value == 1.0  # no difference at all


def test_paired_test_matches_scipys_exact_permutation_test_and_averages_training_seeds():
    rng = np.random.default_rng(5)
    b = rng.normal(70.0, 5.0, size=12)
    a = b + rng.normal(1.0, 2.0, size=12)
    reference = stats.permutation_test(
        (a, b), lambda x, y: np.mean(x - y), permutation_type="samples", n_resamples=np.inf
    )
    assert paired_test(a, b).p_value == pytest.approx(reference.pvalue)
    seeds = np.stack([a - 1.0, a, a + 1.0])  # three training seeds whose mean per run is a
    assert paired_test(seeds, b).p_value == pytest.approx(reference.pvalue)
    many = paired_test(rng.normal(1.0, 1.0, 40), np.zeros(40), resamples=5000)  # Monte Carlo beyond 16 runs
    assert 0.0 < many.p_value < 0.01


# -- in the evaluation's tables -----------------------------------------------------------------


def _result(name: str, success: list[float], seeds: list[int] | None = None) -> dict:
    """An evaluation result of one controller whose runs have these success rates (%)."""
    from marl_crowd.evaluation import METRICS, summarize_runs

    seeds = seeds or list(range(1000, 1000 + len(success)))
    runs = [
        {"seed": seed, **dict.fromkeys(METRICS, 0.0), "success_rate": value, "collision_rate": 100.0 - value}
        for seed, value in zip(seeds, success, strict=True)
    ]
    return {"controller": name, "seeds": len(runs), "episodes": 50, "runs": runs, "summary": summarize_runs(runs)}


def test_the_evaluation_summary_carries_the_bootstrap_interval_of_each_metric():
    result = _result("a", [60.0, 70.0, 80.0, 90.0, 50.0, 65.0])
    entry = result["summary"]["success_rate"]
    expected = bootstrap_ci([60.0, 70.0, 80.0, 90.0, 50.0, 65.0])
    assert (entry["ci_low"], entry["ci_high"]) == (expected.low, expected.high)
    assert entry["ci_low"] < entry["mean"] < entry["ci_high"]
    # one run: no interval (NaN), and the table shows none
    from marl_crowd.evaluation import format_markdown

    # an infinite run value (a time to collision where no pedestrian came near): the mean says so, no interval
    endless = _result("endless", [40.0, float("inf")])["summary"]["success_rate"]
    assert endless["mean"] == float("inf") and math.isnan(endless["ci_low"])
    single = _result("single", [40.0])
    assert math.isnan(single["summary"]["success_rate"]["ci_low"])
    row = next(line for line in format_markdown([single]).splitlines() if line.startswith("| single"))
    assert row.split("|")[2].strip() == "40.00 ± 0.00"


def test_the_table_pairs_every_controller_with_the_best_one_on_the_shared_seeds():
    from marl_crowd.evaluation import format_markdown, paired_success_tests

    best = _result("best", [70.0, 80.0, 90.0, 100.0])
    worse = _result("worse", [60.0, 70.0, 80.0, 90.0])  # 10 points below on every seed
    mixed = _result("mixed", [80.0, 70.0, 90.0, 90.0])  # +10, -10, 0, -10
    tests = paired_success_tests([worse, best, mixed])
    assert [t["controller"] for t in tests] == ["worse", "mixed"] and {t["best"] for t in tests} == {"best"}
    # every seed favours the best: only the observed signs and their mirror are as extreme (2 of 16)
    assert tests[0]["difference"] == -10.0 and tests[0]["p_value"] == 2 / 16
    # differences (+10, -10, 0, -10), mean -2.5: the patterns with |mean| >= 2.5 are those whose signed
    # sum is +-10 or +-30 over the three non-zero ones (each with both signs of the 0): 16 of 16
    assert tests[1]["difference"] == -2.5 and tests[1]["p_value"] == 1.0
    table = format_markdown([worse, best, mixed])
    assert "| worse | -10.00 | 0.125 |" in table and "against the best row (best)" in table
    # other seeds: nothing is paired
    assert paired_success_tests([best, _result("elsewhere", [60.0, 70.0, 80.0, 90.0], [1, 2, 3, 4])]) == []
    assert "Paired tests" not in format_markdown([best])
