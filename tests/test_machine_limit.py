"""The benchmarks' arithmetic limit (benchmarks/machine_limit.py): its FLOP accounting on products whose FLOPs
are known exactly, that it bounds such a product measured as a row, and the pinned-process layout."""

import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import machine_limit  # noqa: E402
from machine_limit import Limit, gemm_flops, xla_flops  # noqa: E402


def test_xla_counts_a_product_as_two_flops_per_multiply_add():
    a, b = jnp.ones((64, 96)), jnp.ones((96, 128))
    assert gemm_flops(64, 96, 128) == 2 * 64 * 96 * 128
    assert xla_flops(lambda a, b: a @ b, a, b) == gemm_flops(64, 96, 128)
    # A batched product (what vmapped seeds compile to) counts each member's product.
    a5, b5 = jnp.ones((5, 64, 96)), jnp.ones((5, 96, 128))
    assert xla_flops(lambda a, b: a @ b, a5, b5) == 5 * gemm_flops(64, 96, 128)


def test_the_limit_bounds_a_product_of_known_flops_measured_as_a_row():
    limit = machine_limit.measure(1, sizes=(256, 384), peer=False)
    assert limit.processes == 1 and limit.readings == [limit.gflops]
    assert limit.best.split()[0] in ("xla", "numpy") and limit.best.split()[1] in ("256^3", "384^3")
    assert set(limit.by_library) == {"xla", "numpy"} and max(limit.by_library.values()) == limit.gflops
    # The row: 20 chained 384^3 products, timed as the benchmarks time updates (best of 5, compile excluded),
    # its FLOPs counted by XLA as the benchmarks count an update's.
    n, reps = 384, 20
    x, w = jnp.full((n, n), 0.01), jnp.full((n, n), 0.01)
    step = lambda x, w: (x @ w) * 0.5  # noqa: E731
    flops_per_update = xla_flops(step, x, w)
    assert flops_per_update == gemm_flops(n, n, n) + n * n  # the product and the scaling
    loop = jax.jit(lambda x, w: jax.lax.fori_loop(0, reps, lambda i, x: step(x, w), x))
    loop(x, w).block_until_ready()

    def row_rate():
        best = float("inf")
        for _ in range(5):
            started = time.perf_counter()
            loop(x, w).block_until_ready()
            best = min(best, time.perf_counter() - started)
        return reps / best

    # Row and XLA probe of the same size, taken in pairs: the other cores' load (a test run beside this one) moves
    # both members of a pair alike, but not the pairs alike (a probe that finds the other core idle for a moment
    # can read 2x its neighbours). So each row is set against its own pair's probe, and the median pair is read.
    # The row is the probe's own program, so it must come out at ~100% of that probe's rate: a FLOP count off by
    # 2x (multiply-adds for FLOPs, say) or a rate in the wrong unit lands near 50% or 200%.
    rates, probes = [], []
    for _ in range(7):
        rates.append(row_rate())
        probes.append(next(p["gflops"] for p in machine_limit.probe((n,), ("xla",))))
    ratios = sorted(r * flops_per_update / (p * 1e9) for r, p in zip(rates, probes))
    same_size = ratios[len(ratios) // 2]
    print(f"row at {same_size:.0%} of the same-size probe (median pair); limit: {limit.describe()}")
    assert 0.65 < same_size < 1.5, (rates, probes, flops_per_update)
    rate = max(rates)
    cell = limit.share(rate, flops_per_update)
    assert cell.endswith(" (!)") == (rate * flops_per_update > limit.gflops * 1e9)


def test_a_share_above_the_limit_is_flagged():
    limit = Limit(processes=1, gflops=100.0, best="xla 2048^3", readings=[100.0])
    assert limit.share(40, 2e9) == "80%"
    assert limit.share(50, 2e9) == "100%"
    assert limit.share(60, 2e9) == "120% (!)"
    assert limit.updates_per_s(2e9) == 50
    later = Limit(processes=1, gflops=120.0, best="numpy 1024^3", readings=[120.0])
    merged = limit.merged(later)
    assert (merged.gflops, merged.best, merged.readings) == (120.0, "numpy 1024^3", [100.0, 120.0])
    with pytest.raises(AssertionError):
        limit.merged(Limit(processes=2, gflops=1.0, best="", readings=[1.0]))


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 cores")
def test_the_pinned_layout_sums_one_single_threaded_probe_per_core():
    limit = machine_limit.measure(2, sizes=(256,))
    assert limit.processes == 2 and len(limit.per_process) == 2
    cpus = [p["cpus"] for p in limit.per_process]
    assert all(len(c) == 1 for c in cpus) and cpus[0] != cpus[1]
    assert limit.gflops == pytest.approx(sum(p["gflops"] for p in limit.per_process))
    assert all(p["gflops"] > 0 for p in limit.per_process)
    # One library's own sum cannot beat the sum of each process's best library.
    assert max(limit.by_library.values()) <= limit.gflops * (1 + 1e-12)
    with pytest.raises(ValueError, match="need"):
        machine_limit.measure(len(os.sched_getaffinity(0)) + 1, sizes=(256,))
