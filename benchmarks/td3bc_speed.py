"""TD3+BC training throughput: orad (one process, vmapped seeds, two pinned processes) against d3rlpy.

    .venv/bin/python benchmarks/td3bc_speed.py            # measure and rewrite its section of docs/BENCHMARKS.md

An "update" is one gradient step of the critics (the unit runs are measured in: 500k in the paper); the actor
and targets update every second one, as in TD3+BC. All rows use the same dataset (hopper-standin, 50k
transitions, obs 11 / act 3) and batch 256, 256-256 networks. Each row's fraction sets its updates/s x the
FLOPs of one update (as XLA counts them on the compiled program) against the machine's limit in that row's
thread layout (benchmarks/machine_limit.py: the best float32 GEMM rate, probed before and after the rows).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
import machine_limit  # noqa: E402
from common import cpu_name, flops_per_step, measure_d3rlpy, write_section  # noqa: E402


def measure_orad(seeds: int, steps: int, repeats: int) -> tuple[float, float]:
    """(steady-state gradient steps per second summed over `seeds` vmapped seeds, compile excluded; XLA's FLOPs
    of one seed's gradient step)."""
    import jax

    from orad.algos import get_algorithm
    from orad.data import load_dataset
    from orad.training import init_state, make_train_chunk, to_transitions

    dataset, _ = load_dataset("hopper-standin")
    data = to_transitions(dataset, *dataset.observation_stats())
    algo = get_algorithm("td3bc")
    config = algo.config_cls()
    state = init_state(algo, config, tuple(range(seeds)), dataset.obs_dim, dataset.act_dim)
    chunk = make_train_chunk(algo, config)
    n_updates = steps // algo.steps_per_update(config)
    flops = flops_per_step(chunk, state, data, algo, config) / seeds
    state, _ = jax.block_until_ready(chunk(state, data, n_updates))  # compile + warm-up
    rates = []
    for _ in range(repeats):
        started = time.perf_counter()
        state, _ = jax.block_until_ready(chunk(state, data, n_updates))
        rates.append(steps * seeds / (time.perf_counter() - started))
    return sorted(rates)[len(rates) // 2], flops


def two_pinned_processes(steps: int, repeats: int) -> float:
    """Total updates/s of two processes, each pinned to one core with a single-threaded XLA."""
    env = {**os.environ, "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"}
    cmd = [sys.executable, __file__, "--worker", "--steps", str(steps), "--repeats", str(repeats)]
    procs = [subprocess.Popen(["taskset", "-c", str(cpu), *cmd], stdout=subprocess.PIPE, text=True, env=env)
             for cpu in (0, 1)]
    return sum(json.loads(p.communicate()[0].strip().splitlines()[-1])["updates_per_s"] for p in procs)


def limits() -> dict[int, "machine_limit.Limit"]:
    """The machine's limit for both layouts the rows use: this process (2 threads) and 2 pinned processes."""
    return {1: machine_limit.measure(1), 2: machine_limit.measure(2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="gradient steps per timed repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--no-write", action="store_true", help="print only; do not touch docs/BENCHMARKS.md")
    args = parser.parse_args()
    if args.worker:
        print(json.dumps({"updates_per_s": measure_orad(1, args.steps, args.repeats)[0]}))
        return

    import jax

    before = limits()
    one, flops = measure_orad(1, args.steps, args.repeats)
    vmapped, vmapped_flops = measure_orad(5, args.steps, args.repeats)
    results = {"orad_1_seed": one, "orad_5_seeds_vmapped": vmapped,
               "orad_2_pinned_processes": two_pinned_processes(args.steps, args.repeats)}
    peer = measure_d3rlpy("td3bc", args.steps)
    after = limits()
    limit = {layout: before[layout].merged(after[layout]) for layout in before}
    print(json.dumps({**results, "d3rlpy": peer, "flops_per_update": flops, "vmapped_flops_per_seed": vmapped_flops,
                      "limit_gflops": {k: v.gflops for k, v in limit.items()}}, indent=2))
    if args.no_write:
        return

    peer_rate = peer["updates_per_s"] if peer else None
    ratio = lambda r: f"{r / peer_rate:.2f}x" if peer_rate else "n/a"  # noqa: E731
    rows = [  # (name, updates/s, limit layout)
        ("orad TD3+BC, 1 seed, 1 process (2 threads)", results["orad_1_seed"], 1),
        ("orad TD3+BC, 5 seeds vmapped, 1 process", results["orad_5_seeds_vmapped"], 1),
        ("orad TD3+BC, 2 processes pinned 1 core each", results["orad_2_pinned_processes"], 2),
    ]
    if peer:
        rows.append(("d3rlpy TD3PlusBC (PyTorch, 2 threads)", peer_rate, 1))
    lines = [
        f"Machine: {cpu_name()}, {os.cpu_count()} cores; {date.today().isoformat()}; JAX {jax.__version__}"
        + (f"; d3rlpy {peer['version']} on torch {peer['torch']}" if peer else "; d3rlpy venv missing (not run)"),
        "",
        "Command: `.venv/bin/python benchmarks/td3bc_speed.py` (dataset hopper-standin, batch 256, 256-256 nets, "
        f"{args.steps} steps per timed repeat, median of {args.repeats}, compile excluded)",
        "",
        "| configuration | updates/s (total) | vs d3rlpy | limit (layout) | of the limit |",
        "|---|---:|---:|---|---:|",
    ]
    lines += [f"| {name} | {rate:.0f} | {ratio(rate)} | {limit[layout].updates_per_s(flops):.0f} "
              f"({limit[layout].layout}) | {limit[layout].share(rate, flops)} |" for name, rate, layout in rows]
    lines += [
        "",
        f"FLOPs per update: {flops / 1e6:.0f} MFLOP as XLA counts them on the compiled 1-seed update (matmuls and "
        f"element-wise work; the 5-seed program: {vmapped_flops / 1e6:.0f} MFLOP per seed). d3rlpy's row uses the "
        "same count (the same method). Limits, the best float32 GEMM rate of each layout "
        "(`benchmarks/machine_limit.py`, probed before and after the rows, the higher used):",
        "",
        *[f"- {lim.describe()}" for lim in limit.values()],
        "",
        machine_limit.NOTE,
    ]
    write_section(ROOT / "docs" / "BENCHMARKS.md", "td3bc-speed", "TD3+BC training throughput", "\n".join(lines))


if __name__ == "__main__":
    main()
