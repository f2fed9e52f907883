#!/usr/bin/env bash
# All 15 D4RL-protocol names built and validated, each a new `orad data build` process (start-up included in
# its time). Run it in a fresh clone after `make install` to check that a new user gets every dataset.
#   bash benchmarks/build_all.sh            # full size, into a fresh $ORAD_HOME (default /tmp/orad-build-all)
#   TRANSITIONS=20000 bash benchmarks/build_all.sh   # a quick 20k-transition variant of each, into /tmp/b15
# Prints one line per name: seconds, `orad data validate` verdict, transitions, sha256 prefix.
cd "$(dirname "$0")/.."
export ORAD_HOME=${ORAD_HOME:-/tmp/orad-build-all}
for env in hopper halfcheetah walker2d; do
  for level in random medium medium-replay medium-expert expert; do
    name=$env-$level
    if [ -n "${TRANSITIONS:-}" ]; then
      mkdir -p /tmp/b15; target=/tmp/b15/$name.hdf5
      args=(--transitions "$TRANSITIONS" --out "$target" --force)
    else
      target=$name; args=()
    fi
    start=$(date +%s.%N)
    .venv/bin/orad data build $name "${args[@]}" --no-progress --json > /tmp/build-$name.json 2>/tmp/build-$name.err \
      || { echo "FAIL $name"; cat /tmp/build-$name.err; continue; }
    end=$(date +%s.%N)
    verdict=$(.venv/bin/orad data validate "$target" --json 2>/dev/null | .venv/bin/python -c "
import json, sys; d = json.load(sys.stdin); print('valid' if d['valid'] else 'INVALID', d['transitions'] if 'transitions' in d else '')")
    path=$(.venv/bin/python -c "import json; print(json.load(open('/tmp/build-$name.json'))['path'])")
    printf "%-28s %7.1f s  %s  %s\n" $name $(echo "$end - $start" | bc) "$verdict" $(sha256sum "$path" | cut -c1-12)
  done
done
