"""Check that retrained runs are the runs the store's evaluations were made with.

The committed store keeps evaluations, not policies (run directories are not committed). A new machine that
re-evaluates it (e.g. with a fixed attack) must first retrain each run; this script evaluates every retrained
run clean, exactly as the sweep did (same episodes, same environment seeds), and compares the scores with the
stored clean evaluation. Identical scores mean the retrained policy acts as the original did on every
evaluated step, so new attacked evaluations are of the same policy.

    python docs/results/quick/check_retrained.py runs/sweeps/quick/results.sqlite
"""

from __future__ import annotations

import json
import sqlite3
import sys
from pathlib import Path

import numpy as np

import orad


def main(store_path: str) -> int:
    db = sqlite3.connect(store_path)
    runs = db.execute("SELECT key, label, run_dir FROM runs").fetchall()
    checked, mismatched = 0, []
    for key, label, run_dir in runs:
        directory = Path(store_path).parent / "runs" / key
        if not (directory / "policy.msgpack").is_file():
            continue
        row = db.execute("SELECT episodes, normalized FROM evals WHERE run_key=? AND attack='clean'", (key,)).fetchone()
        if row is None:
            continue
        stored = np.asarray(json.loads(row[1]))
        now = orad.evaluate(orad.load_policy(directory), episodes=row[0]).normalized.ravel()
        same = np.array_equal(stored, now)
        checked += 1
        if not same:
            mismatched.append(label)
        print(f"{'same' if same else 'DIFFERENT'}  {label}: stored {stored.mean():.4f}, retrained {now.mean():.4f}"
              f" (max |diff| {np.abs(stored - now).max():.2e})")
    print(f"{checked} retrained runs checked, {len(mismatched)} differ")
    return 1 if mismatched else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
