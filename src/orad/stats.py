"""Reliable aggregate statistics of normalized scores (Agarwal et al., 2021), on top of rliable.

Scores are given per method as a (runs, tasks) matrix of normalized scores: one row per seed, one column per
task (an environment x dataset, possibly under one attack). The aggregates are the paper's:

    IQM     mean of the middle 50% of all runs x tasks scores (scipy's trim_mean(x, 0.25) on the flattened matrix)
    mean, median   the mean and the median of the per-task means (mean over runs), as rliable defines them
    CIs     95% percentile intervals of a stratified bootstrap: runs are resampled within each task

rliable draws its bootstrap samples from numpy's global RNG; every function here seeds it (`seed`), so the
same scores always give the same intervals.

The intervals are rliable's to the last bit, but computed on stacks of resamples at once instead of rliable's
per-resample Python loop (see `_resamples`): 126-220x faster (benchmarks/stats_speed.py), and a report computes
thousands of them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from orad.errors import ConfigError

METRICS = ("iqm", "mean", "median")


@dataclass(frozen=True)
class Estimate:
    """A point estimate with its confidence interval (95%, bootstrap or t, unless said otherwise)."""

    value: float
    low: float
    high: float

    def as_dict(self) -> dict:
        return {"value": self.value, "low": self.low, "high": self.high}

    @property
    def excludes_zero(self) -> bool:
        """A difference whose CI lies wholly above or below 0: the only case a report calls 'shown'."""
        return self.low > 0 or self.high < 0


def _check(scores: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    if not scores:
        raise ConfigError("no scores to aggregate")
    checked = {}
    for name, matrix in scores.items():
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.ndim == 1:
            matrix = matrix[:, None]  # one task
        if matrix.ndim != 2 or matrix.shape[0] < 1 or matrix.shape[1] < 1:
            raise ConfigError(f"scores of {name!r} must be a (runs, tasks) matrix (got shape {matrix.shape})")
        if not np.isfinite(matrix).all():
            raise ConfigError(f"scores of {name!r} contain NaN or inf")
        checked[name] = matrix
    return checked


def _aggregate_functions():
    from rliable import metrics

    return {"iqm": metrics.aggregate_iqm, "mean": metrics.aggregate_mean, "median": metrics.aggregate_median}


# rliable's bootstraps, vectorized. rliable (through arch's IIDBootstrap) draws one resample at a time from
# numpy's global RNG and calls the statistic on it in a Python loop; here the same resamples are drawn by the same
# calls (np.random.choice(runs, (runs, tasks)) per resample: one call for many resamples draws the same numbers)
# and each statistic is evaluated on a whole stack of them, in numpy, the same operations in the same order, so
# every interval is rliable's to the last bit (tests/test_stats.py checks each against rliable itself).
_SAMPLE_CHUNK = 4_000_000  # numbers resampled at once: bounds memory whatever reps x runs x tasks


def _check_reps(reps) -> int:
    if isinstance(reps, bool) or not isinstance(reps, (int, np.integer)) or reps < 1:
        raise ConfigError(f"bootstrap resamples (reps) must be a positive integer (got {reps!r})")
    return int(reps)


def _resamples(matrix: np.ndarray, reps: int, width: int = 1):
    """rliable's stratified resamples of a (runs, tasks) matrix, as stacks (count, runs, tasks): each task's
    runs drawn with replacement within the task. `width`: numbers a statistic makes per score (bounds a chunk)."""
    runs, tasks = matrix.shape
    chunk = max(1, _SAMPLE_CHUNK // (matrix.size * width))
    for start in range(0, reps, chunk):
        rows = np.random.choice(runs, (min(chunk, reps - start), runs, tasks), replace=True)
        yield matrix[rows, np.arange(tasks)]


def _iqm_per_sample(samples: np.ndarray) -> np.ndarray:
    """rliable's IQM (scipy's trim_mean(x, 0.25) of all scores) of each sample: the same partition and the same
    mean over the same slice, one row per sample."""
    flat = samples.reshape(samples.shape[0], -1)
    cut = int(0.25 * flat.shape[1])
    upper = flat.shape[1] - cut
    return np.mean(np.partition(flat, (cut, upper - 1), axis=1)[:, cut:upper], axis=1)


_PER_SAMPLE = {  # each metric of _aggregate_functions() over a (samples, runs, tasks) stack
    "iqm": _iqm_per_sample,
    "mean": lambda samples: np.mean(np.mean(samples, axis=1), axis=1),
    "median": lambda samples: np.median(np.mean(samples, axis=1), axis=1),
}


def _percentile_intervals(values: np.ndarray, size: float = 0.95) -> np.ndarray:
    """(2, k) percentile intervals of (reps, k) bootstrap values, cut as arch's conf_int cuts them (its
    arithmetic for the percentiles, so that they are its floats to the last bit: 2.5000000000000022, not 2.5)."""
    alpha = (1.0 - size) / 2
    return np.array([np.percentile(column, [100 * alpha, 100 * (1.0 - alpha)]) for column in values.T]).T


def aggregate(scores: Mapping[str, np.ndarray], metrics: Sequence[str] = METRICS, reps: int = 50_000,
              seed: int = 0) -> dict[str, dict[str, Estimate]]:
    """{method: {metric: Estimate}} for (runs, tasks) score matrices, with stratified-bootstrap 95% CIs."""
    checked, reps = _check(scores), _check_reps(reps)
    functions = _aggregate_functions()
    unknown = [m for m in metrics if m not in functions]
    if unknown:
        raise ConfigError(f"unknown metric(s) {', '.join(unknown)}; valid: {', '.join(METRICS)}")

    np.random.seed(seed)  # one stream over the methods in order, as rliable's get_interval_estimates draws it
    result = {}
    for name, matrix in checked.items():
        values = np.concatenate([np.stack([_PER_SAMPLE[m](samples) for m in metrics], axis=1)
                                 for samples in _resamples(matrix, reps)])
        intervals = _percentile_intervals(values)
        result[name] = {m: Estimate(float(functions[m](matrix)), float(intervals[0, i]), float(intervals[1, i]))
                        for i, m in enumerate(metrics)}
    return result


def probability_of_improvement(x: np.ndarray, y: np.ndarray, reps: int = 2_000, seed: int = 0) -> Estimate:
    """P(X > Y): the probability that a run of method X beats a run of method Y on a random task (ties count
    half), averaged over tasks; both (runs, tasks) with the same tasks. The point is rliable's; the interval is
    rliable's independent stratified bootstrap (x's runs and y's each resampled within tasks, drawn in its
    order: x, then y, resample after resample)."""
    from rliable import metrics as rly_metrics

    checked, reps = _check({"x": x, "y": y}), _check_reps(reps)
    x, y = checked["x"], checked["y"]
    if x.shape[1] != y.shape[1]:
        raise ConfigError("probability of improvement needs the same tasks (columns) for both methods")
    np.random.seed(seed)
    drawn = [(np.random.choice(len(x), x.shape, replace=True), np.random.choice(len(y), y.shape, replace=True))
             for _ in range(reps)]  # x's and y's ranges differ: one call per matrix and resample, in rliable's order
    tasks = np.arange(x.shape[1])
    sx, sy = x[np.stack([r for r, _ in drawn]), tasks], y[np.stack([r for _, r in drawn]), tasks]
    # Per task: the Mann-Whitney U of x over y (pairs with x > y, ties counting half: an exact half-integer, as
    # scipy's rank sums give it) over runs_x * runs_y; then the mean over tasks. Chunked: the pairs are many.
    chunk = max(1, _SAMPLE_CHUNK // (len(x) * len(y) * len(tasks)))
    values = np.concatenate([
        np.mean(((a[:, :, None] > b[:, None]).sum(axis=(1, 2)) + 0.5 * (a[:, :, None] == b[:, None]).sum(axis=(1, 2)))
                / (len(x) * len(y)), axis=1)
        for a, b in ((sx[i:i + chunk], sy[i:i + chunk]) for i in range(0, reps, chunk))])
    low, high = _percentile_intervals(values[:, None])[:, 0]
    return Estimate(float(rly_metrics.probability_of_improvement(x, y)), float(low), float(high))


def performance_profile(scores: Mapping[str, np.ndarray], thresholds: np.ndarray, reps: int = 2_000,
                        seed: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{method: (fraction of runs scoring above each threshold, its (2, T) 95% CI)}: rliable's score
    distributions and their stratified-bootstrap intervals."""
    from rliable import library as rly

    checked, reps = _check(scores), _check_reps(reps)
    taus = np.asarray(thresholds, dtype=np.float64)
    if taus.ndim != 1 or taus.size == 0 or not np.isfinite(taus).all():
        raise ConfigError(f"thresholds must be a non-empty 1-D array of finite numbers (got shape {taus.shape})")
    np.random.seed(seed)  # one stream over the methods in order, as rliable draws it
    result = {}
    for name, matrix in checked.items():
        # np.mean(scores > tau) of each resample: an exact count over the same n, so the same float
        values = np.concatenate([(samples.reshape(len(samples), -1, 1) > taus).sum(axis=1) / matrix.size
                                 for samples in _resamples(matrix, reps, width=len(taus))])
        result[name] = (np.asarray(rly.score_distributions(matrix, taus)), _percentile_intervals(values))
    return result


@dataclass(frozen=True)
class Comparison:
    """IQM(x) against IQM(y): both values, their difference and x's relative change, each difference with a 95%
    stratified-bootstrap CI. `relative` is None when a resampled IQM(y) is not positive (a ratio is then
    meaningless)."""

    x: float
    y: float
    difference: Estimate
    relative: Estimate | None


def satterthwaite_interval(centre: float, parts: list[tuple[float, int]],
                           level: float = 0.95) -> tuple[float, float, float | None]:
    """The t interval (95% unless `level` says otherwise) around `centre` of a sum of independent estimates, each
    given as (its variance, its degrees of freedom): variances summed, Welch-Satterthwaite's degrees of freedom;
    (low, high, freedom). For estimates known only by their mean and std (a paper's), where `welch_difference`
    needs the runs."""
    from scipy.stats import t

    total = sum(v for v, _ in parts)
    if total == 0:  # no spread on either side: a point, and no degrees of freedom to speak of
        return centre, centre, None
    freedom = total ** 2 / sum(v ** 2 / f for v, f in parts if v > 0)
    half = float(t.ppf(0.5 + level / 2, freedom)) * math.sqrt(total)
    return centre - half, centre + half, freedom


def welch_difference(x: np.ndarray, y: np.ndarray, level: float = 0.95) -> Estimate:
    """mean(x) - mean(y) with Welch's t CI (95% unless `level` says otherwise, e.g. 1 - 0.05 / k for one of k
    contrasts, Bonferroni's correction), x and y one score per run (e.g. a seed's mean over tasks): the
    small-sample test with the runs as the independent units, where a bootstrap over 3 runs only spans their
    range. No spread on either side: a point. The one-dataset case of `compare_over_seeds`."""
    return compare_over_seeds([(x, y)], paired=False, level=level).difference


@dataclass(frozen=True)
class SeedComparison:
    """Mean(x) against mean(y) over strata (datasets) with the runs as the independent units: each side's level
    the mean over strata of its runs' mean score there (a run's score on a stratum: its mean over that stratum's
    tasks), so it equals rliable's mean aggregate of the pooled matrix; their difference with a 95% t CI; x's
    relative change x / y - 1 with Fieller's 95% CI (None when y's level is not clearly above 0: the ratio's
    interval is then unbounded)."""

    x: float
    y: float
    difference: Estimate
    relative: Estimate | None
    freedom: float | None  # Welch-Satterthwaite degrees of freedom of the difference


def contrast_parts(groups, paired: bool, weight: float = 1.0) -> list[tuple[float, int]]:
    """(variance, degrees of freedom) of each independent piece of mean(x) - weight * mean(y) over strata."""
    k = len(groups)
    if paired:
        return [(np.var(x - weight * y, ddof=1) / len(x) / k ** 2, len(x) - 1) for x, y in groups]
    return [part for x, y in groups for part in ((np.var(x, ddof=1) / len(x) / k ** 2, len(x) - 1),
                                                 (weight ** 2 * np.var(y, ddof=1) / len(y) / k ** 2, len(y) - 1))]


def compare_over_seeds(groups: Sequence[tuple[np.ndarray, np.ndarray]], paired: bool,
                       level: float = 0.95) -> SeedComparison:
    """The seed-level test of a pooled comparison. `groups`: one (x, y) per stratum, each one score per run
    (`paired`: the same runs scored two ways, x[i] and y[i] the same run). The difference of the levels is a sum
    of independent per-stratum estimates, each with its runs' variance (Welch's two-sample one, or the paired
    differences'), so its 95% interval is Student's t with Welch-Satterthwaite's degrees of freedom; over one
    stratum it is Welch's t test (scipy's ttest_ind) or the paired t test (ttest_rel) exactly. The relative
    change's interval is Fieller's for the ratio of the levels (the set of ratios r for which
    mean(x) - r * mean(y) = 0 is not rejected), with the degrees of freedom of that contrast at the estimate.
    Where the bootstrap over 3 seeds spans only their range (~75% coverage), this covers ~95%
    (tests/test_stats.py). `level`: the intervals' confidence, 95% unless given."""
    from scipy.stats import t

    if not 0 < level < 1:
        raise ConfigError(f"a confidence level is between 0 and 1 (got {level})")
    groups = [(np.asarray(x, float), np.asarray(y, float)) for x, y in groups]
    if not groups:
        raise ConfigError("a comparison over seeds needs at least one dataset")
    for x, y in groups:
        if min(len(x), len(y)) < 2:
            raise ConfigError("a comparison over seeds needs two runs or more on each side of every dataset")
        if paired and len(x) != len(y):
            raise ConfigError(f"a paired comparison needs the same runs for both (got {len(x)} and {len(y)})")
    a = float(np.mean([x.mean() for x, _ in groups]))
    b = float(np.mean([y.mean() for _, y in groups]))
    low, high, freedom = satterthwaite_interval(a - b, contrast_parts(groups, paired), level)
    difference = Estimate(a - b, float(low), float(high))
    freedom = None if freedom is None else float(freedom)
    if b <= 0:
        return SeedComparison(a, b, difference, None, freedom)
    q = a / b
    parts = contrast_parts(groups, paired, q)
    total = sum(v for v, _ in parts)
    if total == 0:
        return SeedComparison(a, b, difference, Estimate(q - 1, q - 1, q - 1), freedom)
    crit = float(t.ppf(0.5 + level / 2, total ** 2 / sum(v ** 2 / f for v, f in parts if v > 0))) ** 2
    # Fieller: (a - r b)^2 <= crit * (var_a - 2 r cov + r^2 var_b), a quadratic in r, with each variance and the
    # covariance (paired runs only) of the levels read off their runs.
    k = len(groups)
    var_a = sum(np.var(x, ddof=1) / len(x) for x, _ in groups) / k ** 2
    var_b = sum(np.var(y, ddof=1) / len(y) for _, y in groups) / k ** 2
    cov = sum(np.cov(x, y, ddof=1)[0, 1] / len(x) for x, y in groups) / k ** 2 if paired else 0.0
    qa, qb, qc = b * b - crit * var_b, a * b - crit * cov, a * a - crit * var_a
    if qa <= 0 or qb * qb - qa * qc < 0:  # y's level not clearly above 0: the ratio is unbounded
        return SeedComparison(a, b, difference, None, freedom)
    root = math.sqrt(qb * qb - qa * qc)
    relative = Estimate(q - 1, float((qb - root) / qa - 1), float((qb + root) / qa - 1))
    return SeedComparison(a, b, difference, relative, freedom)


def compare_iqm(x: np.ndarray, y: np.ndarray, paired: bool, reps: int = 2_000, seed: int = 0) -> Comparison:
    """IQM(x) - IQM(y) and IQM(x) / IQM(y) - 1 for (runs, tasks) matrices over the same tasks. Runs are
    resampled within each task; `paired` (the same runs scored two ways, e.g. clean and attacked) resamples the
    same rows of x and y, so what both share cancels; otherwise (two methods' runs) each is resampled on its
    own."""
    from scipy.stats import trim_mean

    checked, reps = _check({"x": x, "y": y}), _check_reps(reps)
    x, y = checked["x"], checked["y"]
    if x.shape[1] != y.shape[1]:
        raise ConfigError("comparing IQMs needs the same tasks (columns) for both")
    if paired and x.shape != y.shape:
        raise ConfigError(f"a paired comparison needs the same runs for both (got {x.shape} and {y.shape})")
    rng = np.random.default_rng(seed)

    def resample(matrix, rows):  # (reps, runs, tasks): per rep and task, runs drawn with replacement
        return np.take_along_axis(matrix[None], rows, axis=1)

    rows_x = rng.integers(0, x.shape[0], (reps, *x.shape))
    rows_y = rows_x if paired else rng.integers(0, y.shape[0], (reps, *y.shape))
    iqm = lambda m: trim_mean(m.reshape(m.shape[0], -1), 0.25, axis=1)  # noqa: E731  per rep
    bx, by = iqm(resample(x, rows_x)), iqm(resample(y, rows_y))
    px, py = float(trim_mean(x.ravel(), 0.25)), float(trim_mean(y.ravel(), 0.25))

    def estimate(point, samples):
        low, high = np.percentile(samples, [2.5, 97.5])
        return Estimate(float(point), float(low), float(high))

    relative = estimate(px / py - 1, bx / by - 1) if py > 0 and (by > 0).all() else None
    return Comparison(px, py, estimate(px - py, bx - by), relative)
