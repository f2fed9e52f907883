#!/usr/bin/env bash
# Issue 20's campaign: the paper-cpu preset, run in the background for as long as it takes, across sessions
# and machines.
#   bash benchmarks/paper_cpu.sh [CORES]        # default CORES=1: one pinned worker on the last core
# The live store is runs/sweeps/paper-cpu/results.sqlite, run directories beside it (never committed). Every
# 10 minutes a consistent copy (SQLite's online backup) is written to docs/results/paper-cpu/results.sqlite:
# that copy is what gets committed. On a machine without the live store, the sweep starts from the copy:
# finished runs and every stored evaluation are kept, runs that were in flight start again from step 0.
set -u
cd "$(dirname "$0")/.."
cores=${1:-1}
live=runs/sweeps/paper-cpu/results.sqlite
copy=docs/results/paper-cpu/results.sqlite
mkdir -p "$(dirname "$live")" "$(dirname "$copy")"
if [ ! -f "$live" ] && [ -f "$copy" ]; then cp "$copy" "$live"; echo "live store started from $copy"; fi
last=$(( $(nproc) - 1 )); first=$(( last - cores + 1 ))
snapshot() {
  .venv/bin/python - "$live" "$copy" <<'PY'
import os, sqlite3, sys
live, copy = sys.argv[1:]
if os.path.exists(live):
    src, dst = sqlite3.connect(live, timeout=60), sqlite3.connect(copy + ".tmp")
    src.backup(dst)
    dst.execute("PRAGMA journal_mode=DELETE")
    dst.close(); src.close()
    os.replace(copy + ".tmp", copy)
PY
}
taskset -c "$first-$last" .venv/bin/orad sweep paper-cpu --workers "$cores" --store "$live" &
sweep=$!
trap 'kill $sweep 2>/dev/null; snapshot; exit' INT TERM
while kill -0 $sweep 2>/dev/null; do
  for _ in $(seq 60); do kill -0 $sweep 2>/dev/null || break; sleep 10; done
  snapshot
  echo "snapshot $(date -u +%FT%TZ): $copy"
done
wait $sweep; status=$?
snapshot
echo "sweep exited with status $status"
