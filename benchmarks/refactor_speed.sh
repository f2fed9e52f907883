#!/usr/bin/env bash
# Issue 17's speed check: benchmarks/algo_speed.py on this tree and on the tree before the algorithm skeleton
# (commit 40c3f27), in one sitting: new, old, new again (the two new runs show the noise), then the new tree
# once more with the d3rlpy peers (incl. IQL), which rewrites its section of docs/BENCHMARKS.md.
#
#     bash benchmarks/refactor_speed.sh        # needs make install and make peer-venv; ~25 min on 2 cores
set -euo pipefail
cd "$(dirname "$0")/.."
OLD=${OLD_TREE:-/tmp/orad-pre-refactor}
[ -d "$OLD/src/orad" ] || git worktree add -f "$OLD" 40c3f27
run_new() { .venv/bin/python benchmarks/algo_speed.py --algos td3bc,cql,bcq --no-write --no-peer "$@"; }
run_old() { PYTHONPATH="$OLD/src" .venv/bin/python "$OLD/benchmarks/algo_speed.py" --no-write --no-peer "$@"; }
echo "== new (HEAD $(git rev-parse --short HEAD))"; run_new
echo "== old (40c3f27)"; run_old
echo "== new again"; run_new
echo "== new, every algorithm, with d3rlpy (writes docs/BENCHMARKS.md)"; .venv/bin/python benchmarks/algo_speed.py
