"""TD3+BC training throughput: orad (one process, vmapped seeds, two pinned processes) against d3rlpy.

    .venv/bin/python benchmarks/td3bc_speed.py            # measure and rewrite its section of docs/BENCHMARKS.md

An "update" is one gradient step of the critics (the unit runs are measured in: 500k in the paper); the actor
and targets update every second one, as in TD3+BC. All rows use the same dataset (hopper-standin, 50k
transitions, obs 11 / act 3) and batch 256, 256-256 networks. The arithmetic floor is the FLOPs of one
update from the network shapes over this CPU's measured rate for a 256x256x256 float32 matmul.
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
from common import cpu_name, matmul_gflops, measure_d3rlpy, write_section  # noqa: E402


def measure_orad(seeds: int, steps: int, repeats: int) -> float:
    """Steady-state gradient steps per second summed over `seeds` vmapped seeds (compile excluded)."""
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
    state, _ = jax.block_until_ready(chunk(state, data, n_updates))  # compile + warm-up
    rates = []
    for _ in range(repeats):
        started = time.perf_counter()
        state, _ = jax.block_until_ready(chunk(state, data, n_updates))
        rates.append(steps * seeds / (time.perf_counter() - started))
    return sorted(rates)[len(rates) // 2]


def td3bc_flops_per_update(obs: int, act: int, hidden: int = 256, batch: int = 256) -> float:
    """Matmul FLOPs of one critic update plus half an actor update (backward = 2x forward for weights+inputs)."""
    mlp = lambda i, o: i * hidden + hidden * hidden + hidden * o  # noqa: E731  multiply-adds per sample
    q, pi = mlp(obs + act, 1), mlp(obs, act)
    critic_step = pi + 2 * q + 2 * q * 3  # target actor + target twin forward; twin forward + backward
    actor_step = pi * 3 + q * 3  # actor forward + backward; Q1 forward + backward to the action
    return 2 * batch * (critic_step + actor_step / 2)


def two_pinned_processes(steps: int, repeats: int) -> float:
    """Total updates/s of two processes, each pinned to one core with a single-threaded XLA."""
    env = {**os.environ, "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"}
    cmd = [sys.executable, __file__, "--worker", "--steps", str(steps), "--repeats", str(repeats)]
    procs = [subprocess.Popen(["taskset", "-c", str(cpu), *cmd], stdout=subprocess.PIPE, text=True, env=env)
             for cpu in (0, 1)]
    return sum(json.loads(p.communicate()[0].strip().splitlines()[-1])["updates_per_s"] for p in procs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="gradient steps per timed repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--no-write", action="store_true", help="print only; do not touch docs/BENCHMARKS.md")
    args = parser.parse_args()
    if args.worker:
        print(json.dumps({"updates_per_s": measure_orad(1, args.steps, args.repeats)}))
        return

    import jax

    results = {
        "orad_1_seed": measure_orad(1, args.steps, args.repeats),
        "orad_5_seeds_vmapped": measure_orad(5, args.steps, args.repeats),
        "orad_2_pinned_processes": two_pinned_processes(args.steps, args.repeats),
    }
    peer = measure_d3rlpy("td3bc", args.steps)
    gflops = matmul_gflops()
    flops = td3bc_flops_per_update(11, 3)
    floor = gflops * 1e9 / flops
    print(json.dumps({**results, "d3rlpy": peer, "matmul_gflops": gflops, "floor": floor}, indent=2))
    if args.no_write:
        return

    peer_rate = peer["updates_per_s"] if peer else None
    ratio = lambda r: f"{r / peer_rate:.2f}x" if peer_rate else "n/a"  # noqa: E731
    rows = [
        ("orad TD3+BC, 1 seed, 1 process (2 threads)", results["orad_1_seed"]),
        ("orad TD3+BC, 5 seeds vmapped, 1 process", results["orad_5_seeds_vmapped"]),
        ("orad TD3+BC, 2 processes pinned 1 core each", results["orad_2_pinned_processes"]),
    ]
    lines = [
        f"Machine: {cpu_name()}, {os.cpu_count()} cores; {date.today().isoformat()}; JAX {jax.__version__}"
        + (f"; d3rlpy {peer['version']} on torch {peer['torch']}" if peer else "; d3rlpy venv missing (not run)"),
        "",
        "Command: `.venv/bin/python benchmarks/td3bc_speed.py` (dataset hopper-standin, batch 256, 256-256 nets, "
        f"{args.steps} steps per timed repeat, median of {args.repeats}, compile excluded)",
        "",
        "| configuration | updates/s (total) | vs d3rlpy | of arithmetic floor |",
        "|---|---:|---:|---:|",
    ]
    lines += [f"| {name} | {rate:.0f} | {ratio(rate)} | {rate / floor:.0%} |" for name, rate in rows]
    if peer:
        lines.append(f"| d3rlpy TD3PlusBC (PyTorch, 2 threads) | {peer_rate:.0f} | 1.00x | {peer_rate / floor:.0%} |")
    lines += [
        "",
        f"Arithmetic floor: {flops / 1e6:.0f} MFLOP of matmuls per update (from the network shapes) at the measured "
        f"{gflops:.0f} GFLOP/s of a 256x256x256 float32 matmul on 2 threads = {floor:.0f} updates/s.",
    ]
    write_section(ROOT / "docs" / "BENCHMARKS.md", "td3bc-speed", "TD3+BC training throughput", "\n".join(lines))


if __name__ == "__main__":
    main()
