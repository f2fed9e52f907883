#!/usr/bin/env bash
# A d3rlpy TD3+BC policy and an orad TD3+BC policy, trained on the same orad dataset for the same steps, attacked
# side by side by `orad attack` (the d3rlpy one through its ONNX export). Needs `make install` and
# `make peer-venv`; writes runs/peer_attack/ and prints both tables.
#
#     bash benchmarks/peer_attack.sh [DATASET] [STEPS] [EPISODES]     # defaults: hopper-medium-replay 30000 10
set -euo pipefail
cd "$(dirname "$0")/.."
DATASET=${1:-hopper-medium-replay}
STEPS=${2:-30000}
EPISODES=${3:-10}
ENV=${DATASET%%-*}
OUT=runs/peer_attack/$DATASET-$STEPS
ATTACKS=clean,random,actor,robust_critic,zero_order_actor
mkdir -p "$OUT"

.venv/bin/orad data build "$DATASET" --no-progress
.venv/bin/python -c "import sys; from orad.data import load_dataset; from orad.data.npz import write; \
write(sys.argv[1], load_dataset(sys.argv[2])[0])" "$OUT/data.npz" "$DATASET"

# d3rlpy 2.8.1, TD3+BC as its D4RL reproduction script (standardized observations), seed 0, exported to ONNX
[ -f "$OUT/d3rlpy_td3bc_$ENV.onnx" ] || .venv-d3rlpy/bin/python tests/data/onnx/make_onnx_fixtures.py \
    --data "$OUT/data.npz" --out "$OUT" --steps "$STEPS" --name "$ENV" --only-d3rlpy
# orad TD3+BC, its defaults (the authors' hyperparameters), seed 0
.venv/bin/orad train --algo td3bc --dataset "$DATASET" --steps "$STEPS" --seed 0 --out "$OUT/orad" --quiet

.venv/bin/orad attack --policy "$OUT/d3rlpy_td3bc_$ENV.onnx" --env "$ENV" --dataset "$DATASET" \
    --attacks "$ATTACKS" --eps 0.05,0.1 --episodes "$EPISODES" --out "$OUT/d3rlpy_attacks" --json \
    > "$OUT/d3rlpy.json"
.venv/bin/orad attack "$OUT/orad" --attacks "$ATTACKS" --eps 0.05,0.1 --episodes "$EPISODES" --json \
    > "$OUT/orad.json"
.venv/bin/python - "$OUT" <<'EOF'
import json, sys
out = sys.argv[1]
rows = {name: json.load(open(f"{out}/{name}.json"))["results"] for name in ("d3rlpy", "orad")}
print(f"| attack | eps | d3rlpy TD3+BC | orad TD3+BC |")
print("|---|---:|---:|---:|")
for a, b in zip(rows["d3rlpy"], rows["orad"]):
    assert (a["attack"], a["eps"]) == (b["attack"], b["eps"])
    cell = lambda r: f"{r['normalized_mean']:.1f} +- {r['normalized_std']:.1f}" + (
        "" if r["attack"] == "clean" else f" ({100 * r['change_vs_clean']:+.0f}%)")
    print(f"| {a['attack']} | {a['eps']:g} | {cell(a)} | {cell(b)} |")
EOF
