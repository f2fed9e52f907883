"""Runs in flight travel between machines with their store: the trained policy and the Q_R fit in progress.

A sweep resumed on another machine from a copy of its store (benchmarks/paper_cpu.sh, one session after
another) finds no run directories: its runs in flight would train again from step 0 and fit their Q_R from the
start, up to ~2 h a run on a slow CPU. `pack` copies, of each run in flight whose training is done, what its
evaluations need (policy, records, the Q_R fit's state and examination: a few MB, never a training checkpoint
or data) into a folder committed beside the store; `unpack` puts them back under the new machine's run
directories, where the sweep goes on with that policy (its stored evaluations name its digest, so they are
kept). A run still training is not carried: its checkpoint goes with its machine's build of the dataset, whose
bytes another CPU type makes otherwise.

    python -m orad.experiments.carry pack STORE RUNS FOLDER     # FOLDER is replaced by the runs in flight now
    python -m orad.experiments.carry unpack FOLDER RUNS         # each run directory not already in RUNS
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from orad.experiments.store import Store
from orad.rundir import RunDir

# What a finished training leaves that its evaluations read: the policy, the result, the learning curve.
KEPT = ("run.json", "result.json", "policy.msgpack", "metrics.jsonl", "config.toml")


def pack(store_path: str | Path, runs: str | Path, folder: str | Path) -> list[tuple[str, int]]:
    """Replace `folder` by a copy of each run in flight (status running in the store) whose training is done;
    returns (label, bytes) of each run carried."""
    runs, folder = Path(runs), Path(folder)
    shutil.rmtree(folder, ignore_errors=True)
    carried = []
    for run in Store(store_path, read_only=True).runs():
        source = runs / run["key"]
        if run["status"] != "running" or not RunDir.at(source).finished:
            continue
        target = folder / run["key"]
        target.mkdir(parents=True)
        for name in KEPT:
            if (source / name).is_file():
                shutil.copy2(source / name, target / name)
        if (source / "robust_critic").is_dir():  # files are replaced atomically: each copy is a whole version
            shutil.copytree(source / "robust_critic", target / "robust_critic",
                            ignore=shutil.ignore_patterns(".*.tmp-*"))
        carried.append((run["label"], sum(f.stat().st_size for f in target.rglob("*") if f.is_file())))
    return carried


def unpack(folder: str | Path, runs: str | Path) -> list[Path]:
    """Copy each carried run directory in `folder` into `runs`, unless `runs` has one of that run already (this
    machine's own, which is newer); returns the directories made."""
    folder, runs = Path(folder), Path(runs)
    made = []
    for carried in sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []:
        target = runs / carried.name
        if not target.exists():
            runs.mkdir(parents=True, exist_ok=True)
            shutil.copytree(carried, target)
            made.append(target)
    return made


def main(argv: list[str]) -> int:
    if len(argv) == 4 and argv[0] == "pack":
        for label, size in pack(*argv[1:]):
            print(f"carried {label} ({size / 1e6:.1f} MB) to {argv[3]}")
        return 0
    if len(argv) == 3 and argv[0] == "unpack":
        for target in unpack(*argv[1:]):
            print(f"resumes {target} (carried from the machine before)")
        return 0
    print(__doc__.strip().splitlines()[-2].strip() + "\n" + __doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
