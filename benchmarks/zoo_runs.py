"""The CPU time of the zoo's online SAC runs, from their own logs: rewrites the zoo-runs section of
docs/BENCHMARKS.md.

    .venv/bin/python benchmarks/zoo_runs.py [RUN_OR_BUNDLE ...]     # default: every bundle in zoo-training/

A run's time is the sum of its training loops' durations (each `metrics.jsonl` row covers `steps_per_loop`
environment steps at its `steps_per_s`), so the gaps between sessions and warm-start refills are not counted
(a loop paused mid-way, slower than a fifth of the run's median rate, counts at the median rate);
each run was pinned to one core with single-threaded XLA. The snapshot returns are the 5-episode stochastic
scores the run logs every 10k steps (the zoo's 100-episode scores are in src/orad/zoo/manifest.json).

A run directory does not outlive its session, so rows of runs not given on this command line are kept from the
section as it stands, and marked as measured earlier (a run's bundle in git history holds its logs only up to
that bundle's checkpoint).
"""

from __future__ import annotations

import datetime
import json
import re
import sys
from pathlib import Path

from common import ROOT, cpu_name, write_section

from orad.fileio import read_jsonl


def summarize(run: Path) -> dict:
    config = json.loads((run / "config.json").read_text())
    metrics = [r for r in read_jsonl(run / "metrics.jsonl") if r.get("steps_per_s")]
    snapshots = read_jsonl(run / "snapshots.jsonl")
    loop = config.get("steps_per_loop", 1000)
    rates = sorted(r["steps_per_s"] for r in metrics)
    median = rates[len(rates) // 2] if rates else 0.0
    # A loop far slower than the run's median was paused (SIGSTOP beside a benchmark, a suspended machine): it
    # counts at the median rate instead of its wall-clock.
    seconds = sum(loop / max(r["steps_per_s"], 0.2 * median) for r in metrics)
    best = max(snapshots, key=lambda s: s["return_mean"]) if snapshots else None
    return {"run": run.name, "env": config["env"], "seed": config["seed"], "steps": metrics[-1]["step"] if metrics else 0,
            "total_steps": config["total_steps"], "core_hours": seconds / 3600,
            "steps_per_s": metrics[-1]["step"] / seconds if seconds else 0.0,
            "last": snapshots[-1] if snapshots else None, "best": best}


SECTION = ROOT / "docs" / "BENCHMARKS.md"


def earlier_rows(names: set[str]) -> list[str]:
    """Table rows of the current zoo-runs section for runs other than `names` (first cell = run name)."""
    text = SECTION.read_text() if SECTION.exists() else ""
    match = re.search(r"<!-- begin zoo-runs -->(.*?)<!-- end zoo-runs -->", text, re.S)
    rows = []
    for line in (match.group(1) if match else "").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and cells[0] not in ("run", *names) and not cells[0].startswith("-"):
            name = cells[0] if cells[0].endswith("(earlier)") else cells[0] + " (earlier)"
            rows.append("| " + " | ".join([name, *cells[1:]]) + " |")
    return rows


def main() -> int:
    runs = [Path(p) for p in sys.argv[1:]] or sorted(p for p in (ROOT / "zoo-training").iterdir() if p.is_dir())
    rows = [summarize(run) for run in runs]
    kept = earlier_rows({r["run"] for r in rows} | {r["run"] + " (earlier)" for r in rows})
    lines = [
        f"Command: `.venv/bin/python benchmarks/zoo_runs.py{''.join(' ' + a for a in sys.argv[1:])}`; "
        f"{datetime.date.today()}; read from the runs' logs "
        f"(this machine: {cpu_name()}; the runs span sessions on Intel and AMD 2-core machines). Time is the sum "
        "of the training loops (gaps between sessions and warm-start refills excluded), one pinned core each, "
        "beside other work on the second core.",
        "",
        "| run | environment | seed | steps (of) | core-hours | steps/s | last snapshot | best snapshot |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        last = f"{r['last']['return_mean']:.0f} @ {r['last']['step'] // 1000}k" if r["last"] else "-"
        best = f"{r['best']['return_mean']:.0f} @ {r['best']['step'] // 1000}k" if r["best"] else "-"
        lines.append(f"| {r['run']} | {r['env']} | {r['seed']} | {r['steps']:,} ({r['total_steps']:,}) | "
                     f"{r['core_hours']:.1f} | {r['steps_per_s']:.0f} | {last} | {best} |")
    lines += kept
    total = sum(r["core_hours"] for r in rows) + sum(float(k.split("|")[5]) for k in kept)
    lines += ["", f"Total: {total:.1f} core-hours for the runs above (zoo v2's three behaviour policies)."]
    if kept:
        lines += ["", "Rows marked (earlier) were read from run directories of an earlier session, kept as they stood."]
    write_section(SECTION, "zoo-runs", "Zoo runs (`orad zoo train ENV`): CPU time",
                  "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
