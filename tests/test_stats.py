"""Aggregate statistics against simple references: scipy's trimmed mean, known orderings, repeatability."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as scipy_stats

from orad import stats
from orad.errors import ConfigError


def _scores(seed: int, shift: float = 0.0, runs: int = 5, tasks: int = 3) -> np.ndarray:
    return np.random.default_rng(seed).normal(50 + shift, 10, size=(runs, tasks))


def test_point_estimates_match_their_definitions_and_lie_in_their_intervals():
    a = _scores(0)
    result = stats.aggregate({"a": a}, reps=2000)["a"]
    np.testing.assert_allclose(result["iqm"].value, scipy_stats.trim_mean(a, 0.25, axis=None))
    np.testing.assert_allclose(result["mean"].value, a.mean())
    np.testing.assert_allclose(result["median"].value, np.median(a.mean(axis=0)))  # rliable: median of task means
    for estimate in result.values():
        assert estimate.low <= estimate.value <= estimate.high and estimate.low < estimate.high


def test_intervals_are_repeatable_with_a_seed_and_differ_without_it():
    a = _scores(1)
    first = stats.aggregate({"a": a}, reps=1000, seed=3)["a"]["iqm"]
    again = stats.aggregate({"a": a}, reps=1000, seed=3)["a"]["iqm"]
    other = stats.aggregate({"a": a}, reps=1000, seed=4)["a"]["iqm"]
    assert first == again and first != other


def test_stratified_bootstrap_keeps_each_task_constant_when_runs_agree():
    # Every run of a task has the same score: resampling runs within tasks cannot move any aggregate.
    a = np.tile(np.array([[10.0, 50.0, 90.0]]), (4, 1))
    result = stats.aggregate({"a": a}, reps=500)["a"]
    for estimate in result.values():
        assert estimate.low == pytest.approx(estimate.value) == pytest.approx(estimate.high)


def test_probability_of_improvement_orders_methods():
    better, worse = _scores(2, shift=100), _scores(3)  # no overlap at all: every run beats every run
    assert stats.probability_of_improvement(better, worse).value == pytest.approx(1.0)
    assert stats.probability_of_improvement(worse, better).value == pytest.approx(0.0)
    same = stats.probability_of_improvement(worse, worse)
    assert same.value == pytest.approx(0.5) and same.low <= 0.5 <= same.high


def test_performance_profile_falls_with_the_threshold():
    a = _scores(4)
    thresholds = np.linspace(0, 100, 11)
    profile, ci = stats.performance_profile({"a": a}, thresholds, reps=200)["a"]
    assert profile[0] == 1.0 and profile[-1] == 0.0 and np.all(np.diff(profile) <= 0)
    assert ci.shape == (2, len(thresholds))
    np.testing.assert_allclose(profile, [(a > t).mean() for t in thresholds])


@pytest.mark.parametrize("bad, message", [
    ({}, "no scores"),
    ({"a": np.zeros((0, 3))}, "(runs, tasks) matrix"),
    ({"a": np.array([[1.0, np.nan]])}, "NaN or inf"),
])
def test_bad_scores_are_refused(bad, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        stats.aggregate(bad, reps=10)
