#!/usr/bin/env bash
# Issue 20's campaign: the paper-cpu preset, run in the background for as long as it takes, across sessions
# and machines.
#   bash benchmarks/paper_cpu.sh [CORES]   # run or resume it; default CORES=1: one pinned worker on the last core
#   bash benchmarks/paper_cpu.sh publish   # before a commit: copy the store to docs/results/paper-cpu and
#                                          # regenerate the report there from that copy alone
# The live store is runs/sweeps/paper-cpu/results.sqlite, run directories beside it (never committed). `publish`
# writes a consistent copy (SQLite's online backup, safe while the sweep writes) to
# docs/results/paper-cpu/results.sqlite and then the report made from it, so the committed store and report
# always belong together (`make check-results`, run by CI, regenerates the report and compares it byte for
# byte), and beside them docs/results/paper-cpu/in_flight/: the runs in flight whose training is done (policy,
# records, Q_R fit in progress; src/orad/experiments/carry.py). On a machine without the live store, the sweep
# starts from the committed copy: finished runs are kept, carried runs go on with their policy and fit, other
# runs in flight start again from step 0, and their stored evaluations are made again unless they are of the very
# policy the new training gives (each evaluation names its policy's digest).
set -u
cd "$(dirname "$0")/.."
live=runs/sweeps/paper-cpu/results.sqlite
folder=docs/results/paper-cpu
copy=$folder/results.sqlite
mkdir -p "$(dirname "$live")" "$folder"

if [ "${1:-}" = publish ]; then
  [ -f "$live" ] || { echo "no live store at $live: nothing to publish" >&2; exit 2; }
  .venv/bin/python - "$live" "$copy" <<'PY' || exit 1
import os, sqlite3, sys
live, copy = sys.argv[1:]
src, dst = sqlite3.connect(live, timeout=60), sqlite3.connect(copy + ".tmp")
src.backup(dst)
dst.execute("PRAGMA journal_mode=DELETE")
dst.close(); src.close()
os.replace(copy + ".tmp", copy)
PY
  # runs in flight whose training is done travel with the store (orad/experiments/carry.py)
  .venv/bin/python -m orad.experiments.carry pack "$copy" "$(dirname "$live")/runs" "$folder/in_flight" || exit 1
  # every defense at the preset's lambda 1: the lambda panel is beside it (lambda.md), it must not choose it
  .venv/bin/orad report "$copy" --out "$folder" --lambda 1 || exit 1
  .venv/bin/python - "$copy" <<'PY'
import sys
from orad.experiments.store import Store
store = Store(sys.argv[1], read_only=True)
counts, evals = store.counts(), len(store.evals())
done, total = counts["done"], sum(counts.values())
print(f"for the README's status line: **{done} of {total} runs** done, with **{evals} evaluations**")
PY
  exit 0
fi

cores=${1:-1}
case "$cores" in ''|*[!0-9]*) echo "usage: bash benchmarks/paper_cpu.sh [CORES | publish]" >&2; exit 2;; esac
if [ ! -f "$live" ] && [ -f "$copy" ]; then
  cp "$copy" "$live"; echo "live store started from $copy"
  .venv/bin/python -m orad.experiments.carry unpack "$folder/in_flight" "$(dirname "$live")/runs" || exit 1
fi
last=$(( $(nproc) - 1 )); first=$(( last - cores + 1 ))
# The order (it changes no number): the halfcheetah-expert actor-defense cell, started 2026-12-18, then every
# TD3+BC run on walker2d (the paper's Table 1 and the lambda panel), then the rest in the preset's order.
exec taskset -c "$first-$last" .venv/bin/orad sweep paper-cpu --workers "$cores" --store "$live" \
  --first 'td3bc+actor*/halfcheetah-expert/*' --first 'td3bc*/walker2d-*'
