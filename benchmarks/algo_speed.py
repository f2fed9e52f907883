"""Training throughput of every algorithm, undefended and with each defense, against d3rlpy, in one run.

    .venv/bin/python benchmarks/algo_speed.py            # measure and rewrite its section of docs/BENCHMARKS.md

An "update" is one gradient step of the critics (runs are measured in these: 500k in the paper). Every row
uses the same dataset (hopper-standin, obs 11 / act 3), batch 256 and 256-256 actor and critic networks, one
process with 2 threads, seed 0; defenses use the paper's training attack (PGD 5 steps of 0.01, eps 0.05; the
critic defense's default attack is the critic attack, the actor defense's the actor attack). Compile time is
excluded; each figure is the median of the repeats. d3rlpy runs in its own virtual environment
(`make peer-venv`) with the settings listed in benchmarks/peer_d3rlpy.py. Each row's fraction sets its rate x
its FLOPs per critic step (as XLA counts them) against the one-process limit of benchmarks/machine_limit.py
(the best float32 GEMM rate of XLA, numpy and PyTorch, probed before and after the rows, the higher used).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from datetime import date
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
import machine_limit  # noqa: E402
from common import cpu_name, flops_per_step, measure_d3rlpy, write_section  # noqa: E402

# Gradient steps per timed repeat: a few seconds each on this machine.
STEPS = {"td3bc": 2000, "cql": 200, "bcq": 200, "iql": 1000}
# Rows: (label, algorithm, config overrides, compared with d3rlpy). d3rlpy's BCQ has a 256-256 VAE, so the
# like-for-like comparison is the second BCQ row; the first is BCQ's own 750-750 VAE (orad's default).
ROWS = [
    ("TD3+BC", "td3bc", {}, True),
    ("CQL", "cql", {}, True),
    ("BCQ (VAE 750-750, default)", "bcq", {}, False),
    ("BCQ (VAE 256-256, as d3rlpy)", "bcq", {"vae_hidden": (256, 256)}, True),
    ("IQL", "iql", {}, True),
]


def measure(name: str, overrides: dict, defense: str, steps: int, repeats: int) -> tuple[float, float]:
    """(critic steps per second, FLOPs per critic step as XLA counts them)."""
    import jax

    from orad.algos import get_algorithm
    from orad.data import load_dataset
    from orad.defenses import DefenseConfig, make_defense
    from orad.training import init_state, make_train_chunk, to_transitions

    dataset, _ = load_dataset("hopper-standin")
    mean, std = dataset.observation_stats()
    data = to_transitions(dataset, mean, std)
    algo = get_algorithm(name)
    config = algo.resolved(algo.config_cls(**overrides), dataset, steps)  # IQL: reward scale, actor decay
    lower, upper = (dataset.observations.min(0) - mean) / std, (dataset.observations.max(0) - mean) / std
    chunk = make_train_chunk(algo, config, make_defense(DefenseConfig(kind=defense), algo, config, lower, upper))
    state = init_state(algo, config, (0,), dataset.obs_dim, dataset.act_dim)
    n_updates = steps // algo.steps_per_update(config)
    flops = flops_per_step(chunk, state, data, algo, config)
    state, _ = jax.block_until_ready(chunk(state, data, n_updates))  # compile + warm-up
    rates = []
    for _ in range(repeats):
        started = time.perf_counter()
        state, _ = jax.block_until_ready(chunk(state, data, n_updates))
        rates.append(steps / (time.perf_counter() - started))
    return sorted(rates)[len(rates) // 2], flops


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scale", type=float, default=1.0, help="multiply the steps per repeat")
    parser.add_argument("--algos", default="td3bc,cql,bcq,iql")
    parser.add_argument("--no-peer", action="store_true", help="skip d3rlpy")
    parser.add_argument("--no-write", action="store_true", help="print only; do not touch docs/BENCHMARKS.md")
    args = parser.parse_args()
    import jax

    names = args.algos.split(",")
    rows = [row for row in ROWS if row[1] in names]
    before = machine_limit.measure(1)
    results: list[dict] = []
    peers: dict[str, dict | None] = {}
    for label, name, overrides, compare in rows:
        steps = max(2, int(STEPS[name] * args.scale)) // 2 * 2
        measured = {d: measure(name, overrides, d, steps, args.repeats) for d in ("none", "critic", "actor")}
        rates = {d: rate for d, (rate, _) in measured.items()}
        rates["flops"] = {d: flops for d, (_, flops) in measured.items()}
        if compare and not args.no_peer:
            peers[name] = measure_d3rlpy(name, max(100, steps // 2))
        results.append({"label": label, "algo": name, **rates, "d3rlpy": peers.get(name) if compare else None})
        print(json.dumps(results[-1]), flush=True)
    limit = before.merged(machine_limit.measure(1))
    print(json.dumps({"limit_gflops": limit.gflops, "readings": limit.readings}))
    if args.no_write:
        return

    peer_info = next((p for p in peers.values() if p), None)
    lines = [
        f"Machine: {cpu_name()}, {os.cpu_count()} cores; {date.today().isoformat()}; JAX {jax.__version__}"
        + (f"; d3rlpy {peer_info['version']} on torch {peer_info['torch']}" if peer_info else "; d3rlpy not run"),
        "",
        f"Command: `.venv/bin/python benchmarks/algo_speed.py` (hopper-standin, batch 256, 256-256 nets, 1 process, "
        f"median of {args.repeats}; steps per repeat: "
        + ", ".join(f"{n} {max(2, int(STEPS[n] * args.scale)) // 2 * 2}" for n in names) + ")",
        "",
        "| algorithm | no defense | critic defense | actor defense | critic cost (target <= 2.5x) "
        "| actor cost (target <= 1.6x) | d3rlpy | vs d3rlpy |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        peer = r["d3rlpy"]["updates_per_s"] if r["d3rlpy"] else None
        versus = f"{r['none'] / peer:.2f}x" if peer else "n/a"
        lines.append(
            f"| {r['label']} | {r['none']:.1f} | {r['critic']:.1f} | {r['actor']:.1f} "
            f"| {r['none'] / r['critic']:.2f}x | {r['none'] / r['actor']:.2f}x "
            f"| {f'{peer:.1f}' if peer else '-'} | {versus} |"
        )
    lines += [
        "",
        f"Fraction of the limit: the FLOPs of one critic step as XLA counts them on the compiled update (matmuls "
        f"and element-wise work) x the row's rate, over the machine's limit: {limit.describe()}. d3rlpy's row uses "
        "orad's FLOP count of the same method.",
        "",
        "| algorithm | GFLOP per step (none / critic / actor) | limit updates/s (none) | no defense | critic defense "
        "| actor defense | d3rlpy |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    kinds = ("none", "critic", "actor")
    for r in results:
        peer = r["d3rlpy"]["updates_per_s"] if r["d3rlpy"] else None
        peer_share = limit.share(peer, r["flops"]["none"]) if peer else "-"
        lines.append(f"| {r['label']} | " + " / ".join(f"{r['flops'][d] / 1e9:.2f}" for d in kinds)
                     + f" | {limit.updates_per_s(r['flops']['none']):.0f} | "
                     + " | ".join(limit.share(r[d], r["flops"][d]) for d in kinds) + f" | {peer_share} |")
    lines += [
        "",
        machine_limit.NOTE,
        "",
        "Updates/s are critic gradient steps per second; cost = undefended rate / defended rate. d3rlpy updates "
        "its actor every step (orad every second step, as the paper does), a small share of CQL's and BCQ's work.",
        "",
        "Why the TD3+BC critic defense costs ~3x: an undefended TD3+BC update is ~23 256x256-layer matrix "
        "products per row (targets, two critic steps, one actor step). The critic defense adds, per critic step, "
        "a 5-step PGD through actor and Q1 (4 products per step: two forward, two input-gradient) and the twin "
        "critics' forward and backward on the B perturbed rows (6): 2 x (20 + 6) = 52 more, so (23 + 52) / 23 = "
        "3.3x by arithmetic alone on a compute-bound CPU. The 2.5x target cannot be met without changing the "
        "method (fewer PGD steps, or one attack shared by both critic steps). The actor defense adds one 5-step "
        "PGD through the actor (10) and the actor on B more rows (3): 1.6x by arithmetic. CQL and BCQ have far "
        "more work per update (30 sampled actions per state; a 750-wide VAE), so the same attack adds less.",
    ]
    write_section(ROOT / "docs" / "BENCHMARKS.md", "algo-speed", "Algorithms and defenses: training throughput",
                  "\n".join(lines))


if __name__ == "__main__":
    main()
