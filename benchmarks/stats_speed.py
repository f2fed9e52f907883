"""orad's bootstrap intervals against rliable's own, same inputs, same run, and the report's wall-clock.

    taskset -c 0 .venv/bin/python benchmarks/stats_speed.py ["conditions"]   # e.g. "core shared with a sweep"

orad.stats draws rliable's resamples and evaluates each statistic on stacks of them (tests/test_stats.py checks
that every interval equals rliable's to the last bit); rliable evaluates one resample at a time in Python. Inputs
are report-sized: 3 runs x 9 tasks (one method over the nine paper-cpu datasets), 2000 resamples (`orad report`'s
default), the three aggregates (IQM, mean, median), the probability of improvement of one method over another and
a 101-threshold performance profile. Each row checks its result against rliable's before it is reported. Last row:
`orad report` of the committed quick store (the slowest report CI regenerates), this code only.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cpu_name, write_section  # noqa: E402

REPS, RUNS, TASKS = 2_000, 3, 9


def best_of(fn, rounds: int = 2) -> tuple[float, object]:
    times, out = [], None
    for _ in range(rounds):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return min(times), out


def main() -> None:
    from rliable import library as rly
    from rliable import metrics as rly_metrics

    from orad import stats

    rng = np.random.default_rng(0)
    x, y = rng.normal(60, 20, (RUNS, TASKS)), rng.normal(55, 20, (RUNS, TASKS))
    thresholds = np.linspace(0, 150, 101)
    functions = [rly_metrics.aggregate_iqm, rly_metrics.aggregate_mean, rly_metrics.aggregate_median]

    def rliable_aggregate():
        np.random.seed(0)
        return rly.get_interval_estimates({"m": x}, lambda m: np.array([f(m) for f in functions]), reps=REPS)[1]["m"]

    def rliable_improvement():
        np.random.seed(0)
        return np.ravel(rly.get_interval_estimates({"p": (x, y)}, rly_metrics.probability_of_improvement,
                                                   reps=REPS)[1]["p"])

    def rliable_profile():
        np.random.seed(0)
        return rly.create_performance_profile({"m": x}, thresholds, reps=REPS)[1]["m"]

    def orad_aggregate():
        a = stats.aggregate({"m": x}, reps=REPS)["m"]
        return np.array([[a[k].low for k in stats.METRICS], [a[k].high for k in stats.METRICS]])

    def orad_improvement():
        e = stats.probability_of_improvement(x, y, reps=REPS)
        return np.array([e.low, e.high])

    def orad_profile():
        return stats.performance_profile({"m": x}, thresholds, reps=REPS)["m"][1]

    rows = []
    for name, peer, ours in [("IQM, mean, median (one call)", rliable_aggregate, orad_aggregate),
                             ("probability of improvement", rliable_improvement, orad_improvement),
                             ("performance profile, 101 thresholds", rliable_profile, orad_profile)]:
        peer_s, expected = best_of(peer)
        ours_s, got = best_of(ours)
        if not np.array_equal(np.asarray(expected), np.asarray(got)):
            raise SystemExit(f"{name}: orad's intervals differ from rliable's: {got} vs {expected}")
        rows.append(f"| {name} | {peer_s * 1e3:.0f} ms | {ours_s * 1e3:.1f} ms | {peer_s / ours_s:.0f}x | identical |")

    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "orad.cli", "report", "docs/results/quick/results.sqlite", "--out", out],
                       cwd=ROOT, check=True, capture_output=True)
        report_s = time.perf_counter() - start

    body = "\n".join([
        f"Command: `taskset -c 0 .venv/bin/python benchmarks/stats_speed.py`. Machine: {cpu_name()}, one core for "
        f"this process; {date.today().isoformat()}. Inputs: {RUNS} runs x {TASKS} tasks, {REPS} resamples; best "
        f"of 2.{' Conditions: ' + ' '.join(sys.argv[1:]) + '.' if sys.argv[1:] else ''}",
        "",
        "| interval | rliable | orad.stats | speed-up | intervals |",
        "|---|---:|---:|---:|---|",
        *rows,
        "",
        f"`orad report docs/results/quick/results.sqlite` with orad.stats: **{report_s:.0f} s** (process start, "
        "imports and figures included).",
    ])
    write_section(ROOT / "docs" / "BENCHMARKS.md", "stats-speed", "Bootstrap intervals: orad.stats against rliable",
                  body)
    print(body)


if __name__ == "__main__":
    main()
