"""Peak memory (RSS) of training and of a large dataset build, each in a fresh process.

    .venv/bin/python benchmarks/memory.py                 # measure and rewrite its section of docs/BENCHMARKS.md

Training: TD3+BC for 2000 steps on hopper-medium-replay (400k transitions) with 1 and with 5 seeds (one
vmapped program): the dataset lives once on the device and is shared by the seeds, so 4 more seeds should add
their networks and optimizer states (a few MB), not 4 more copies of the data. Build: `orad data build
hopper-random --transitions 2000000`. Peak RSS is the child's ru_maxrss (Linux: KiB).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from datetime import date
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cpu_name, write_section  # noqa: E402

ORAD = [sys.executable, "-m", "orad.cli"]
PEAK = ("import resource, subprocess, sys; done = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL); "
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, done.returncode)")


def peak_rss_mib(command: list[str]) -> float:
    """Peak RSS of `command` run alone in a fresh child (ru_maxrss of a child holds only that child)."""
    out = subprocess.run([sys.executable, "-c", PEAK, *command], capture_output=True, text=True, check=True)
    kib, code = out.stdout.split()
    if code != "0":
        raise RuntimeError(f"{' '.join(command)} failed ({code}): {out.stderr[-2000:]}")
    return int(kib) / 1024


def dataset_mib(name: str) -> float:
    from orad.data import load_dataset

    dataset, _ = load_dataset(name)
    arrays = (dataset.observations, dataset.actions, dataset.rewards, dataset.next_observations, dataset.terminals,
              dataset.timeouts)
    return sum(a.nbytes for a in arrays) / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--build-transitions", type=int, default=2_000_000)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    dataset = "hopper-medium-replay"
    subprocess.run([*ORAD, "data", "build", dataset], check=True, stdout=subprocess.DEVNULL)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seeds in ("0", "0,1,2,3,4"):
            rss = peak_rss_mib([*ORAD, "train", "--dataset", dataset, "--steps", "2000", "--seeds", seeds,
                                "--out", f"{tmp}/run{len(seeds)}", "--no-progress", "--quiet"])
            rows.append((f"train TD3+BC, {dataset}, {len(seeds.split(','))} seed(s)", rss))
            print(rows[-1], flush=True)
        rss = peak_rss_mib([*ORAD, "data", "build", "hopper-random", "--transitions", str(args.build_transitions),
                            "--out", f"{tmp}/big.hdf5", "--no-progress"])
        rows.append((f"data build hopper-random, {args.build_transitions:,} transitions", rss))
        print(rows[-1], flush=True)
        size = os.path.getsize(f"{tmp}/big.hdf5") / 2**20
    data = dataset_mib(dataset)
    if args.no_write:
        return
    lines = [f"Machine: {cpu_name()}, {os.cpu_count()} cores; {date.today().isoformat()}", "",
             "Command: `.venv/bin/python benchmarks/memory.py` (each row a fresh process; peak RSS)", "",
             "| process | peak RSS |", "|---|---:|"]
    lines += [f"| {label} | {rss:.0f} MiB |" for label, rss in rows]
    lines += ["", f"The {dataset} arrays take {data:.0f} MiB; 5 seeds instead of 1 add {rows[1][1] - rows[0][1]:.0f} "
              f"MiB (no copy of the data per seed). The {args.build_transitions:,}-transition file is {size:.0f} MiB "
              f"on disk."]
    write_section(ROOT / "docs" / "BENCHMARKS.md", "memory", "Memory", "\n".join(lines))


if __name__ == "__main__":
    main()
