"""How fast Q_R's fit runs against what one core can do: can the robust critic attack be made cheaper?

    taskset -c 0 env XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
        .venv/bin/python benchmarks/qr_fit_speed.py [RUN_DIR]

One pinned core, single-threaded XLA: the layout of a sweep worker. The fit of the default settings (the
authors' 150k TD steps, twin critics, the action-smoothness term's inner PGD of 5 steps) is timed over STEPS
steps (compile excluded, best of 2) beside two variants that drop a part of its work, to show where the time
goes: no inner PGD (action_steps 0) and one critic. Each program's FLOPs per TD step are XLA's own count (its loop bodies
counted as often as they run: see flops_per_step), so its rate in GFLOP/s is set against the best float32 GEMM rate of the same core in the same run
(machine_limit.py). RUN_DIR: a trained policy (default: attack_speed.py's TD3+BC policy, trained if missing).
"""

from __future__ import annotations

import os
import sys
import time
from datetime import date
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
import machine_limit  # noqa: E402
from common import cpu_name, write_section  # noqa: E402

STEPS = 1500


def flops_per_step(config, state, transitions, next_actions) -> float:
    """FLOPs of one TD step as XLA counts them. XLA counts a loop's body once, so the scan over steps is given
    one step, and the inner PGD loop is counted from programs with 0 and 1 PGD steps:
    flops(0) + action_steps x (flops(1) - flops(0))."""
    import dataclasses

    import jax

    from orad.robust_critic import fit_chunk

    seeds = jax.tree.leaves(state)[0].shape[0]
    one_step = jax.random.split(jax.random.key(1), seeds).reshape(seeds, 1)

    def counted(steps):
        chunk = fit_chunk(dataclasses.replace(config, action_steps=steps))
        analysis = chunk.lower(state, transitions, next_actions, one_step).compile().cost_analysis()
        return float((analysis[0] if isinstance(analysis, list) else analysis)["flops"])

    without = counted(0)
    return without + config.action_steps * (counted(1) - without) if config.action_steps else without


def main() -> None:
    import jax

    import orad
    from orad.robust_critic import RobustCriticConfig, collect, fit_chunk, fit_inputs

    if len(sys.argv) > 1:
        run = Path(sys.argv[1])
    else:
        run = ROOT / "runs" / "bench" / "attack-policy-10k"
        orad.train(orad.TrainConfig(dataset="hopper-standin", steps=10_000, seeds=(0,)), run, progress=False,
                   log=lambda _: None)
    policy = orad.load_policy(run)
    buffers = collect(policy, RobustCriticConfig(), seed=0)
    before = machine_limit.measure(1, peer=False)

    rows = []
    variants = [("default (2 critics, PGD 5 steps)", {}), ("no inner PGD (action_steps 0)", {"action_steps": 0}),
                ("one critic", {"critics": 1})]
    for name, changes in variants:
        config = RobustCriticConfig(**changes)
        state, transitions, next_actions = fit_inputs(policy, buffers, config, seed=0)
        chunk = fit_chunk(config)
        flops = flops_per_step(config, state, transitions, next_actions)
        seeds = len(policy.seeds)  # every seed fits at once (vmapped): the rate is the step rate of all of them
        keys = jax.random.split(jax.random.key(2), seeds * STEPS).reshape(seeds, STEPS)
        jax.block_until_ready(chunk(state, transitions, next_actions, keys))  # compile
        best = float("inf")
        for _ in range(2):
            started = time.perf_counter()
            jax.block_until_ready(chunk(state, transitions, next_actions, keys))
            best = min(best, time.perf_counter() - started)
        rows.append((name, STEPS / best, flops))
        print(f"{name}: {STEPS / best:.1f} TD steps/s, {flops / 1e9:.3f} GFLOP a step", flush=True)
    limit = before.merged(machine_limit.measure(1, peer=False))

    default_rate = rows[0][1]
    table = ["| program | TD steps/s | GFLOP per step (XLA) | GFLOP/s | share of the GEMM limit | 150k steps |",
             "|---|---:|---:|---:|---:|---:|"]
    for name, rate, flops in rows:
        table.append(f"| {name} | {rate:.1f} | {flops / 1e9:.3f} | {rate * flops / 1e9:.0f} | "
                     f"{limit.share(rate, flops)} | {150_000 / rate / 60:.1f} min |")
    body = "\n".join([
        "Command: `taskset -c 0 .venv/bin/python benchmarks/qr_fit_speed.py` with "
        f"single-threaded XLA (one sweep worker's layout); {STEPS} TD steps per program, compile excluded, best "
        f"of 2. Machine: {cpu_name()}, {len(os.sched_getaffinity(0))} core(s) for this process; {date.today()}.",
        "", *table, "",
        f"GEMM limit of this layout: {limit.describe()}.", "",
        f"The default fit runs at {default_rate:.1f} TD steps/s: {150_000 / default_rate / 60:.0f} min for the "
        f"authors' 150k steps, at {limit.share(default_rate, rows[0][2])} of this core's GEMM limit. Without the "
        f"inner PGD a step is {rows[1][1] / default_rate:.2f}x as fast, with one critic {rows[2][1] / default_rate:.2f}x: "
        "those are the parts a cheaper fit would have to drop, and dropping them changes the attack.",
    ])
    write_section(ROOT / "docs" / "BENCHMARKS.md", "qr-fit-speed", "Robust critic: Q_R's fit against the core's limit",
                  body)
    print(body)


if __name__ == "__main__":
    main()
