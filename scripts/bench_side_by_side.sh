#!/usr/bin/env bash
# Two checkouts' benchmarks in turn, with one Python: bench rules, the timing part of bench
# physics and bench train --levels 10, ROUNDS times (default 3), JSON files in OUT.
#   scripts/bench_side_by_side.sh /path/to/old-checkout /path/to/new-checkout OUT [ROUNDS]
# (git worktree add /path/to/old-checkout COMMIT makes the old one.) Never run two at once.
set -euo pipefail
old=$(realpath "$1"); new=$(realpath "$2"); out=$3; rounds=${4:-3}
python=${PYTHON:-$(dirname "$0")/../.venv/bin/python}
python=$(realpath "$python")
mkdir -p "$out"
run() {  # side dir name args...
  local side=$1 dir=$2 name=$3; shift 3
  echo "$side $name $(date +%T) load $(cut -d' ' -f1-3 /proc/loadavg)" >> "$out/load"
  (cd "$dir" && PYTHONPATH="$dir" "$python" -m jenga_viz.cli bench "$@" --json 2>/dev/null) > "$out/$name-$side-$round.json"
}
for round in $(seq 1 "$rounds"); do
  for side in old new; do
    if [ "$side" = old ]; then dir=$old; else dir=$new; fi
    run "$side" "$dir" rules rules --repeats 5
    run "$side" "$dir" physics physics --games 0 --safe-games 0 --longest-games 0
    run "$side" "$dir" train train --levels 10 --repeats 3
  done
done
echo "done $(date +%T)" >> "$out/load"
