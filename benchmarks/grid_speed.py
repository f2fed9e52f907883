"""The GPU path: many (lambda, seed) members of a TD3+BC grid as one vmapped program, and what that projects
for the `paper` preset's TD3+BC grid on this device.

    .venv/bin/python benchmarks/grid_speed.py                 # this machine (CPU); rewrites its section
    python benchmarks/grid_speed.py --widths 1,5,25,125       # on a GPU machine (JAX with CUDA)

For each defense (none, critic, actor) and each vmapped width W it times one compiled chunk of TD3+BC
updates for W members (lambda 1 for every member: the cost does not depend on the value) on hopper-standin
(batch 256, 256-256 nets) and reports updates/s per member and in total. The projection: the paper's TD3+BC
grid is 9 datasets x (5 seeds undefended + 5 lambdas x 5 seeds per defense) x 500k steps, i.e. per dataset one
5-wide undefended program and two 25-wide defended ones, run one after another on one device:
    hours = 9 x 500k x (1 / r_none(5) + 1 / r_critic(25) + 1 / r_actor(25)) / 3600
with r(W) the per-member rate at width W (the nearest measured width at or below, when W was not measured).
On a CPU each cell also gives the total rate's fraction of the one-process limit (benchmarks/machine_limit.py:
the best float32 GEMM rate, probed before and after, the higher used) at XLA's FLOP count of the W-wide program.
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
from common import cpu_name, flops_per_step, write_section  # noqa: E402

PAPER = {"datasets": 9, "steps": 500_000, "widths": {"none": 5, "critic": 25, "actor": 25}}


def measure(defense: str, width: int, steps: int, repeats: int) -> tuple[float, float]:
    """(critic gradient steps per second of ONE member when `width` members train in one program, XLA's FLOPs of
    one member's step in that program)."""
    import jax
    import jax.numpy as jnp

    from orad.algos import get_algorithm
    from orad.data import load_dataset
    from orad.defenses import DefenseConfig, make_defense
    from orad.training import init_state, make_train_chunk, to_transitions

    dataset, _ = load_dataset("hopper-standin")
    mean, std = dataset.observation_stats()
    data = to_transitions(dataset, mean, std)
    algo = get_algorithm("td3bc")
    config = algo.config_cls()
    lower, upper = (dataset.observations.min(0) - mean) / std, (dataset.observations.max(0) - mean) / std
    chunk = make_train_chunk(algo, config, make_defense(DefenseConfig(kind=defense), algo, config, lower, upper))
    state = init_state(algo, config, tuple(range(width)), dataset.obs_dim, dataset.act_dim)
    lams = jnp.ones((width,), jnp.float32)
    n_updates = steps // algo.steps_per_update(config)
    flops = flops_per_step(chunk, state, data, algo, config, lams) / width
    state, _ = jax.block_until_ready(chunk(state, data, n_updates, lams))  # compile + warm-up
    rates = []
    for _ in range(repeats):
        started = time.perf_counter()
        state, _ = jax.block_until_ready(chunk(state, data, n_updates, lams))
        rates.append(steps / (time.perf_counter() - started))
    return sorted(rates)[len(rates) // 2], flops


def projected_hours(rates: dict[str, dict[int, float]]) -> float | None:
    total = 0.0
    for defense, width in PAPER["widths"].items():
        measured = [w for w in rates[defense] if w <= width]
        if not measured:
            return None
        total += PAPER["steps"] / rates[defense][max(measured)]
    return PAPER["datasets"] * total / 3600


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--widths", default="1,5,25", help="vmapped widths to measure")
    parser.add_argument("--steps", type=int, default=200, help="critic steps per timed chunk")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    import jax

    widths = [int(w) for w in args.widths.split(",")]
    on_cpu = jax.devices()[0].platform == "cpu"
    before = machine_limit.measure(1) if on_cpu else None
    rates: dict[str, dict[int, float]] = {d: {} for d in PAPER["widths"]}
    flops: dict[str, dict[int, float]] = {d: {} for d in PAPER["widths"]}
    for defense in rates:
        for width in widths:
            rates[defense][width], flops[defense][width] = measure(defense, width, args.steps, args.repeats)
            print(json.dumps({"defense": defense, "width": width, "per_member": rates[defense][width],
                              "total": width * rates[defense][width], "flops": flops[defense][width]}), flush=True)
    limit = before.merged(machine_limit.measure(1)) if on_cpu else None
    hours = projected_hours(rates)
    print(json.dumps({"projected_paper_td3bc_grid_hours": hours}))
    if args.no_write:
        return
    device = jax.devices()[0]
    where = f"{device.device_kind} ({device.platform})" if device.platform != "cpu" else \
        f"{cpu_name()}, {os.cpu_count()} cores (CPU)"
    lines = [f"Device: {where}; {date.today().isoformat()}; JAX {jax.__version__}", "",
             f"Command: `python benchmarks/grid_speed.py --widths {args.widths} --steps {args.steps}` (TD3+BC, "
             "hopper-standin, batch 256, 256-256 nets; members = (lambda, seed) in one vmapped program)", "",
             "| defense | " + " | ".join(f"width {w}: per member / total" + (" (of the limit)" if limit else "")
                                        for w in widths) + " |",
             "|---|" + "---:|" * len(widths)]
    share = (lambda d, w: f" ({limit.share(w * rates[d][w], flops[d][w])})") if limit else (lambda d, w: "")
    for defense, by_width in rates.items():
        lines.append(f"| {defense} | " + " | ".join(
            f"{by_width[w]:.1f} / {w * by_width[w]:.0f}{share(defense, w)}" for w in widths) + " |")
    if limit:
        lines += ["", "In brackets: the total's fraction of the limit, at XLA's FLOPs per member step ("
                  + ", ".join(f"{d} {flops[d][widths[0]] / 1e9:.2f} GFLOP" for d in rates)
                  + f" at width {widths[0]}). Limit: {limit.describe()}.", "", machine_limit.NOTE]
    lines += ["", f"Projected wall-clock of the `paper` preset's TD3+BC grid (495 runs x 500k steps) on this device: "
              f"**{hours:.1f} h** (target on one H100: under 1 h; the paper: 3.05 h for one run)." if hours else
              "Projection needs widths up to 5 and 25."]
    write_section(ROOT / "docs" / "BENCHMARKS.md", "grid-speed", "Lambda x seed grids as one program (the GPU path)",
                  "\n".join(lines))


if __name__ == "__main__":
    main()
