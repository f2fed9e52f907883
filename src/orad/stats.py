"""Reliable aggregate statistics of normalized scores (Agarwal et al., 2021), on top of rliable.

Scores are given per method as a (runs, tasks) matrix of normalized scores: one row per seed, one column per
task (an environment x dataset, possibly under one attack). The aggregates are the paper's:

    IQM     mean of the middle 50% of all runs x tasks scores (scipy's trim_mean(x, 0.25) on the flattened matrix)
    mean, median   of the per-task means (median) / of all scores (mean), as rliable defines them
    CIs     95% percentile intervals of a stratified bootstrap: runs are resampled within each task

rliable draws its bootstrap samples from numpy's global RNG; every function here seeds it (`seed`), so the
same scores always give the same intervals.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from orad.errors import ConfigError

METRICS = ("iqm", "mean", "median")


@dataclass(frozen=True)
class Estimate:
    """A point estimate with its 95% bootstrap confidence interval."""

    value: float
    low: float
    high: float

    def as_dict(self) -> dict:
        return {"value": self.value, "low": self.low, "high": self.high}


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


def aggregate(scores: Mapping[str, np.ndarray], metrics: Sequence[str] = METRICS, reps: int = 50_000,
              seed: int = 0) -> dict[str, dict[str, Estimate]]:
    """{method: {metric: Estimate}} for (runs, tasks) score matrices, with stratified-bootstrap 95% CIs."""
    from rliable import library as rly

    checked = _check(scores)
    functions = _aggregate_functions()
    unknown = [m for m in metrics if m not in functions]
    if unknown:
        raise ConfigError(f"unknown metric(s) {', '.join(unknown)}; valid: {', '.join(METRICS)}")
    chosen = [functions[m] for m in metrics]

    def all_metrics(matrix):
        return np.array([f(matrix) for f in chosen])

    np.random.seed(seed)
    points, intervals = rly.get_interval_estimates(checked, all_metrics, reps=reps)
    return {
        name: {m: Estimate(float(points[name][i]), float(intervals[name][0, i]), float(intervals[name][1, i]))
               for i, m in enumerate(metrics)}
        for name in checked
    }


def probability_of_improvement(x: np.ndarray, y: np.ndarray, reps: int = 2_000, seed: int = 0) -> Estimate:
    """P(X > Y): the probability that a run of method X beats a run of method Y on a random task (ties count
    half), averaged over tasks; both (runs, tasks) with the same tasks."""
    from rliable import library as rly
    from rliable import metrics as rly_metrics

    checked = _check({"x": x, "y": y})
    if checked["x"].shape[1] != checked["y"].shape[1]:
        raise ConfigError("probability of improvement needs the same tasks (columns) for both methods")
    np.random.seed(seed)
    points, intervals = rly.get_interval_estimates({"pair": (checked["x"], checked["y"])},
                                                   rly_metrics.probability_of_improvement, reps=reps)
    point, interval = np.ravel(points["pair"]), np.ravel(intervals["pair"])
    return Estimate(float(point[0]), float(interval[0]), float(interval[1]))


def performance_profile(scores: Mapping[str, np.ndarray], thresholds: np.ndarray, reps: int = 2_000,
                        seed: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{method: (fraction of runs scoring above each threshold, its (2, T) 95% CI)}."""
    from rliable import library as rly

    checked = _check(scores)
    np.random.seed(seed)
    profiles, cis = rly.create_performance_profile(checked, np.asarray(thresholds, dtype=np.float64), reps=reps)
    return {name: (np.asarray(profiles[name]), np.asarray(cis[name])) for name in checked}


@dataclass(frozen=True)
class Comparison:
    """IQM(x) against IQM(y): both values, their difference and x's relative change, each difference with a 95%
    stratified-bootstrap CI. `relative` is None when a resampled IQM(y) is not positive (a ratio is then
    meaningless)."""

    x: float
    y: float
    difference: Estimate
    relative: Estimate | None


def compare_iqm(x: np.ndarray, y: np.ndarray, paired: bool, reps: int = 2_000, seed: int = 0) -> Comparison:
    """IQM(x) - IQM(y) and IQM(x) / IQM(y) - 1 for (runs, tasks) matrices over the same tasks. Runs are
    resampled within each task; `paired` (the same runs scored two ways, e.g. clean and attacked) resamples the
    same rows of x and y, so what both share cancels; otherwise (two methods' runs) each is resampled on its
    own."""
    from scipy.stats import trim_mean

    checked = _check({"x": x, "y": y})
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
