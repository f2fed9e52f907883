"""How often 95% intervals over 3 seeds cover the truth: the percentile bootstrap orad's reports use (rliable's
method) against Welch's t interval, on normal draws. The numbers behind the readings' rule (docs/results/
paper-cpu/README.md) and FIDELITY.md's record of it.

    .venv/bin/python benchmarks/interval_coverage.py
"""

import numpy as np

from orad import stats


def main(trials: int = 2000) -> None:
    rng = np.random.default_rng(0)
    one = []  # a 3-seed mean's bootstrap CI covering the true mean 0
    for _ in range(trials):
        estimate = stats.aggregate({"m": rng.normal(0.0, 1.0, (3, 1))}, reps=300)["m"]["mean"]
        one.append(estimate.low <= 0.0 <= estimate.high)
    welch, bootstrap = [], []  # a difference of two 3-seed means (true difference 3, unequal spreads)
    for trial in range(trials):
        x, y = rng.normal(10.0, 4.0, 3), rng.normal(7.0, 1.0, 3)
        w = stats.welch_difference(x, y)
        b = stats.compare_iqm(x[:, None], y[:, None], paired=False, reps=300, seed=trial).difference
        welch.append(w.low <= 3.0 <= w.high)
        bootstrap.append(b.low <= 3.0 <= b.high)
    print(f"{trials} normal draws per row, nominal 95%:")
    print(f"  bootstrap CI of a 3-seed mean:            {np.mean(one):.1%}")
    print(f"  bootstrap CI of a 3 + 3 seed difference:  {np.mean(bootstrap):.1%}")
    print(f"  Welch's CI of a 3 + 3 seed difference:    {np.mean(welch):.1%}")


if __name__ == "__main__":
    main()
