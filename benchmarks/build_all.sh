#!/usr/bin/env bash
# All 15 D4RL-protocol names: a 20k-transition build of each (into /tmp/b15), timed (process start included), validated, sha256.
cd "$(dirname "$0")/.."
export ORAD_HOME=${ORAD_HOME:-/tmp/orad-build-all}
rm -rf /tmp/b15 && mkdir -p /tmp/b15
for env in hopper halfcheetah walker2d; do
  for level in random medium medium-replay medium-expert expert; do
    name=$env-$level
    start=$(date +%s.%N)
    .venv/bin/orad data build $name --transitions 20000 --out /tmp/b15/$name.hdf5 --no-progress --json > /tmp/b15/$name.json 2>/tmp/b15/$name.err || { echo "FAIL $name"; cat /tmp/b15/$name.err; }
    end=$(date +%s.%N)
    ok=$(.venv/bin/orad data validate /tmp/b15/$name.hdf5 > /dev/null 2>&1 && echo valid || echo INVALID)
    printf "%-28s %6.1f s  %s  %s\n" $name $(echo "$end - $start" | bc) $ok $(sha256sum /tmp/b15/$name.hdf5 | cut -c1-12)
  done
done
