"""Attacked evaluation time against clean evaluation, and the robust critic's fitting time.

    .venv/bin/python benchmarks/attack_speed.py

10 episodes x up to 1000 steps (Hopper-v5, a TD3+BC policy trained 10k steps on hopper-standin, one seed),
PGD 5 steps, eps 0.05 (the zero-order attacks: their default samples instead of gradients). Target: every
attack at most 2x the clean evaluation time. Attacks change how long
episodes last, so the ratio is taken per batched environment step (all 10 episodes step together). The robust critic's examination (10k transitions) and fit (20k TD steps, the
defaults) are timed separately, for this policy and for a BCQ one: they happen once per policy and are cached.
"""

from __future__ import annotations

import json
import os
import sys
import time
from datetime import date
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cpu_name, write_section  # noqa: E402

ROUNDS = 3


def verdict(ratio: float) -> str:
    return "met" if ratio <= 2 else f"**missed** ({ratio:.2f}x)"


def main() -> None:
    import orad
    from orad.attacks import REGISTRY
    from orad.robust_critic import RobustCriticConfig, collect, fit, robust_q

    run = ROOT / "runs" / "bench" / "attack-policy-10k"
    orad.train(orad.TrainConfig(dataset="hopper-standin", steps=10_000, seeds=(0,)), run, progress=False,
               log=lambda _: None)
    policy = orad.load_policy(run)
    config = RobustCriticConfig(fit_steps=20_000)  # the size BENCHMARKS.md reports (the default 150k: ~10x as long)

    def examine_and_fit(policy):
        started = time.perf_counter()
        buffers = collect(policy, config, seed=0)
        collect_s = time.perf_counter() - started
        started = time.perf_counter()
        result = fit(policy, buffers, config, seed=0)
        return result.params, result.relative_td_error, collect_s, time.perf_counter() - started

    params, relative, collect_s, fit_s = examine_and_fit(policy)
    robust = (robust_q(config), params)
    # BCQ's selector (10 VAE candidates) is the dearest policy to query for the fit's next actions pi(s').
    bcq_run = ROOT / "runs" / "bench" / "attack-policy-bcq-2k"
    orad.train(orad.TrainConfig(dataset="hopper-standin", algo="bcq", steps=2000, seeds=(0,)), bcq_run,
               progress=False, log=lambda _: None)
    _, bcq_relative, bcq_collect_s, bcq_fit_s = examine_and_fit(orad.load_policy(bcq_run))

    attacks = ("clean", *REGISTRY)
    lengths, steps, timings = {}, {}, {a: [] for a in attacks}
    for attack in attacks:
        orad.evaluate(policy, episodes=10, attack=attack, auxiliary=robust, max_steps=20)  # compile
    # Rounds interleave the attacks, so a drift of the shared machine's speed spreads over all rows alike.
    for _ in range(ROUNDS):
        for attack in attacks:
            started = time.perf_counter()
            result = orad.evaluate(policy, episodes=10, attack=attack, auxiliary=robust)
            timings[attack].append(time.perf_counter() - started)
            lengths[attack] = float(result.lengths.mean())
            steps[attack] = int(result.lengths.max())  # batched steps: the loop runs until the longest episode ends
    times = {a: sorted(t)[len(t) // 2] for a, t in timings.items()}
    print(json.dumps({"times": times, "timings": timings, "lengths": lengths, "collect_s": collect_s, "fit_s": fit_s,
                      "bcq_collect_s": bcq_collect_s, "bcq_fit_s": bcq_fit_s}, indent=2))
    lines = [
        f"Machine: {cpu_name()}, {os.cpu_count()} cores; {date.today().isoformat()}",
        "",
        "Command: `.venv/bin/python benchmarks/attack_speed.py` (10 episodes x up to 1000 steps, 1 seed, "
        f"eps 0.05, PGD 5 steps of 0.01, compile excluded; median of {ROUNDS} interleaved rounds)",
        "",
        "| evaluation | seconds | episodes/s | mean episode length | ms per batched step | vs clean (per step) "
        "| target <= 2x |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    per_step = {a: 1000 * times[a] / steps[a] for a in times}
    verdict_of = {a: "-" if a == "clean" else verdict(per_step[a] / per_step["clean"]) for a in times}
    for attack, seconds in times.items():
        lines.append(f"| {attack} | {seconds:.2f} | {10 / seconds:.2f} | {lengths[attack]:.0f} | {per_step[attack]:.2f} "
                     f"| {per_step[attack] / per_step['clean']:.2f}x | {verdict_of[attack]} |")
    lines += [
        "",
        f"Robust critic Q_R, once per policy (cached): examination {config.transitions} transitions "
        f"{collect_s:.1f} s, fit {config.fit_steps} TD steps with the action-smoothness PGD {fit_s:.1f} s "
        f"(relative TD error {relative[0, 0]:.3g} -> {relative[0, -1]:.3g}), compile included. The same for a BCQ "
        f"policy (2k steps): examination {bcq_collect_s:.1f} s, fit {bcq_fit_s:.1f} s (relative TD error "
        f"{bcq_relative[0, 0]:.3g} -> {bcq_relative[0, -1]:.3g}).",
    ]
    write_section(ROOT / "docs" / "BENCHMARKS.md", "attack-speed", "Attacked evaluation", "\n".join(lines))


if __name__ == "__main__":
    main()
