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


def _rliable_intervals(scores: dict, metrics: tuple, reps: int, seed: int) -> dict:
    """The reference: rliable's own get_interval_estimates, its per-sample loop, on the same seeded RNG."""
    from rliable import library as rly
    from rliable import metrics as rly_metrics

    functions = {"iqm": rly_metrics.aggregate_iqm, "mean": rly_metrics.aggregate_mean,
                 "median": rly_metrics.aggregate_median}
    np.random.seed(seed)
    points, intervals = rly.get_interval_estimates(
        scores, lambda x: np.array([functions[m](x) for m in metrics]), reps=reps)
    return {name: {m: stats.Estimate(float(points[name][i]), float(intervals[name][0, i]),
                                     float(intervals[name][1, i])) for i, m in enumerate(metrics)}
            for name in scores}


@pytest.mark.parametrize("runs, tasks, reps, metrics, ties", [
    (5, 3, 500, stats.METRICS, False),
    (4, 14, 600, stats.METRICS, False),
    (3, 29, 300, stats.METRICS, True),     # tied scores: partition and median must break ties as rliable's do
    (1, 6, 200, stats.METRICS, False),     # one run: every sample is the data itself
    (9, 1, 400, ("median", "iqm"), False),  # one task, a subset of metrics in another order
    (2, 7, 1_000, stats.METRICS, True),    # many chunks of a few samples each
])
def test_intervals_are_rliables_to_the_last_bit(runs, tasks, reps, metrics, ties, monkeypatch):
    rng = np.random.default_rng(runs * 100 + tasks)
    scores = {name: rng.normal(50, 30, (runs, tasks)) for name in ("a", "b")}  # two methods: one RNG stream
    if ties:
        scores = {name: np.round(m / 10) * 10 for name, m in scores.items()}
    monkeypatch.setattr(stats, "_SAMPLE_CHUNK", 97)  # many small chunks: chunked draws must equal rliable's
    assert stats.aggregate(scores, metrics=metrics, reps=reps, seed=7) == _rliable_intervals(scores, metrics, reps, 7)


def test_probability_of_improvement_orders_methods():
    better, worse = _scores(2, shift=100), _scores(3)  # no overlap at all: every run beats every run
    assert stats.probability_of_improvement(better, worse).value == pytest.approx(1.0)
    assert stats.probability_of_improvement(worse, better).value == pytest.approx(0.0)
    same = stats.probability_of_improvement(worse, worse)
    assert same.value == pytest.approx(0.5) and same.low <= 0.5 <= same.high


@pytest.mark.parametrize("runs_x, runs_y, tasks, ties", [
    (3, 3, 2, False),
    (4, 2, 3, True),   # runs differ (x's and y's draws interleave with two ranges); ties count half
    (3, 3, 1, True),   # scores on a 3-step grid: resamples often tie, and x's column often equals y's
])
def test_probability_of_improvement_is_rliables_to_the_last_bit(runs_x, runs_y, tasks, ties, monkeypatch):
    from rliable import library as rly
    from rliable import metrics as rly_metrics

    rng = np.random.default_rng(runs_x * 10 + tasks)
    x, y = rng.normal(52, 10, (runs_x, tasks)), rng.normal(50, 10, (runs_y, tasks))
    if ties:
        x, y = np.round(x / 10) * 10, np.round(y / 10) * 10
    monkeypatch.setattr(stats, "_SAMPLE_CHUNK", 50)  # several chunks
    np.random.seed(5)
    points, intervals = rly.get_interval_estimates({"pair": (x, y)}, rly_metrics.probability_of_improvement, reps=150)
    expected = stats.Estimate(float(np.ravel(points["pair"])[0]), *map(float, np.ravel(intervals["pair"])))
    assert stats.probability_of_improvement(x, y, reps=150, seed=5) == expected


def test_performance_profile_falls_with_the_threshold():
    a = _scores(4)
    thresholds = np.linspace(0, 100, 11)
    profile, ci = stats.performance_profile({"a": a}, thresholds, reps=200)["a"]
    assert profile[0] == 1.0 and profile[-1] == 0.0 and np.all(np.diff(profile) <= 0)
    assert ci.shape == (2, len(thresholds))
    np.testing.assert_allclose(profile, [(a > t).mean() for t in thresholds])


@pytest.mark.parametrize("runs, tasks", [(5, 3), (2, 9), (1, 4)])
def test_performance_profile_is_rliables_to_the_last_bit(runs, tasks, monkeypatch):
    from rliable import library as rly

    rng = np.random.default_rng(runs + tasks)
    scores = {name: np.round(rng.normal(50, 30, (runs, tasks))) for name in ("a", "b")}  # ties at thresholds
    thresholds = np.linspace(0, 100, 21)
    monkeypatch.setattr(stats, "_SAMPLE_CHUNK", 500)  # several chunks
    np.random.seed(2)
    profiles, cis = rly.create_performance_profile(scores, thresholds, reps=300)
    ours = stats.performance_profile(scores, thresholds, reps=300, seed=2)
    for name in scores:
        assert np.array_equal(ours[name][0], profiles[name]) and np.array_equal(ours[name][1], cis[name])


@pytest.mark.parametrize("bad, message", [
    ({}, "no scores"),
    ({"a": np.zeros((0, 3))}, "(runs, tasks) matrix"),
    ({"a": np.array([[1.0, np.nan]])}, "NaN or inf"),
])
def test_bad_scores_are_refused(bad, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        stats.aggregate(bad, reps=10)


@pytest.mark.parametrize("call", [
    lambda: stats.aggregate({"a": _scores(0)}, reps=0),
    lambda: stats.probability_of_improvement(_scores(0), _scores(1), reps=2.5),
    lambda: stats.performance_profile({"a": _scores(0)}, np.linspace(0, 1, 3), reps=-1),
    lambda: stats.compare_iqm(_scores(0), _scores(1), paired=True, reps=True),
])
def test_a_bad_number_of_resamples_is_refused(call):
    with pytest.raises(ConfigError, match="positive integer"):
        call()


def test_empty_thresholds_are_refused():
    with pytest.raises(ConfigError, match="non-empty 1-D"):
        stats.performance_profile({"a": _scores(0)}, np.array([]))


def test_welchs_difference_is_scipys_t_interval_and_covers_the_true_difference_95_percent_of_the_time():
    """Three seeds a side, unequal spreads: the interval is scipy's Welch interval, and over simulated draws it
    covers the true difference ~95% of the time, where a percentile bootstrap of the same 3 + 3 runs falls short
    (its interval only spans what the 3 runs happen to show)."""
    x, y = np.array([50.0, 53.0, 58.0]), np.array([40.0, 41.0, 45.0])
    e = stats.welch_difference(x, y)
    welch = scipy_stats.ttest_ind(x, y, equal_var=False)
    assert e.value == pytest.approx(161 / 3 - 42) and [e.low, e.high] == pytest.approx(list(welch.confidence_interval(0.95)))
    rng = np.random.default_rng(0)
    welch_hits, bootstrap_hits = [], []
    for trial in range(1500):
        x, y = rng.normal(10.0, 4.0, 3), rng.normal(7.0, 1.0, 3)
        e = stats.welch_difference(x, y)
        welch_hits.append(e.low <= 3.0 <= e.high)
        boot = stats.compare_iqm(x[:, None], y[:, None], paired=False, reps=300, seed=trial).difference
        bootstrap_hits.append(boot.low <= 3.0 <= boot.high)
    assert np.mean(welch_hits) == pytest.approx(0.95, abs=0.025)  # 1500 trials: the binomial sd is 0.006
    assert np.mean(bootstrap_hits) < 0.85  # the bootstrap over 3 runs a side: well under its nominal 95%
    assert stats.welch_difference([5.0, 5.0], [3.0, 3.0]).as_dict() == {"value": 2.0, "low": 2.0, "high": 2.0}
    with pytest.raises(ConfigError, match="two runs or more"):
        stats.welch_difference([5.0], [3.0, 4.0])


def test_welchs_difference_at_a_corrected_level_is_scipys_interval_at_that_level_and_wider():
    """Bonferroni's correction for 4 contrasts asks each for 1 - 0.05 / 4: scipy's interval at 98.75%."""
    x, y = np.array([50.0, 53.0, 58.0]), np.array([40.0, 41.0, 45.0])
    plain, corrected = stats.welch_difference(x, y), stats.welch_difference(x, y, level=0.9875)
    welch = scipy_stats.ttest_ind(x, y, equal_var=False)
    assert [corrected.low, corrected.high] == pytest.approx(list(welch.confidence_interval(0.9875)))
    assert corrected.low < plain.low < plain.high < corrected.high and corrected.value == plain.value
    for bad in (0.0, 1.0, 95):
        with pytest.raises(ConfigError, match="between 0 and 1"):
            stats.welch_difference(x, y, level=bad)


def test_the_comparison_over_seeds_is_welchs_or_the_paired_t_test_on_one_dataset():
    x, y = np.array([50.0, 53.0, 58.0]), np.array([40.0, 41.0, 45.0, 47.0])
    unpaired = stats.compare_over_seeds([(x, y)], paired=False)
    assert (unpaired.x, unpaired.y) == pytest.approx((x.mean(), y.mean()))
    assert [unpaired.difference.low, unpaired.difference.high] == pytest.approx(
        list(scipy_stats.ttest_ind(x, y, equal_var=False).confidence_interval(0.95)))
    z = np.array([44.0, 43.0, 51.0])
    paired = stats.compare_over_seeds([(x, z)], paired=True)
    assert [paired.difference.low, paired.difference.high] == pytest.approx(
        list(scipy_stats.ttest_rel(x, z).confidence_interval(0.95)))
    assert paired.freedom == pytest.approx(2.0)
    # A constant paired drop: no spread, a point; its ratio too.
    drop = stats.compare_over_seeds([(x - 5, x)], paired=True)
    assert drop.difference.as_dict() == pytest.approx({"value": -5.0, "low": -5.0, "high": -5.0})
    # y's level known exactly (no spread): Fieller's interval is the difference's divided by that level.
    known = stats.compare_over_seeds([(x, np.full(3, 40.0))], paired=False)
    assert [known.relative.low, known.relative.high] == pytest.approx(
        [known.difference.low / 40.0, known.difference.high / 40.0])
    with pytest.raises(ConfigError, match="two runs or more"):
        stats.compare_over_seeds([(x, y), (x[:1], y)], paired=False)
    with pytest.raises(ConfigError, match="same runs"):
        stats.compare_over_seeds([(x, y)], paired=True)


def test_the_comparison_over_seeds_pools_datasets_and_covers_95_percent():
    """Three datasets of 3 seeds a side, unequal levels and spreads: the level is the mean of the datasets' means
    (rliable's mean aggregate of the pooled matrix), and both the difference's and the ratio's intervals cover
    the true values ~95% of the time, paired or not."""
    rng = np.random.default_rng(1)
    means_x, means_y, spread = np.array([60.0, 90.0, 30.0]), np.array([50.0, 85.0, 30.0]), np.array([6.0, 2.0, 9.0])
    true_difference, true_ratio = means_x.mean() - means_y.mean(), means_x.mean() / means_y.mean() - 1
    groups = [(rng.normal(mx, s, 3), rng.normal(my, s, 3)) for mx, my, s in zip(means_x, means_y, spread)]
    c = stats.compare_over_seeds(groups, paired=False)
    pooled_x = np.stack([g[0] for g in groups], axis=1)  # (runs, datasets)
    assert c.x == pytest.approx(stats.aggregate({"x": pooled_x}, ("mean",), reps=10)["x"]["mean"].value)
    for paired in (False, True):
        hits = {"difference": [], "relative": []}
        for _ in range(1000):  # the binomial sd at 95%: 0.007
            shared = rng.normal(0, 5, (3, 3)) if paired else 0  # a run's own level, shared by its two scores
            groups = [(mx + shared[:, i] + rng.normal(0, s, 3) if paired else rng.normal(mx, s, 3),
                       my + shared[:, i] + rng.normal(0, s, 3) if paired else rng.normal(my, s, 3))
                      for i, (mx, my, s) in enumerate(zip(means_x, means_y, spread))]
            c = stats.compare_over_seeds(groups, paired=paired)
            hits["difference"].append(c.difference.low <= true_difference <= c.difference.high)
            hits["relative"].append(c.relative.low <= true_ratio <= c.relative.high)
        for name, found in hits.items():
            assert np.mean(found) == pytest.approx(0.95, abs=0.03), (paired, name)
