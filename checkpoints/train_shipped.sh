#!/usr/bin/env bash
# How the shipped checkpoints were trained: one model per height, tuned preset. Each run
# stops at the first greedy validation game (every 1,000 moves) that reaches the solver's
# optimum after at least 1,000 gradient updates; a run that has not got there within
# 150,000 moves is dropped and the next seed is tried (seeds 0, 1, 2, ...).
# Several copies may run at once (e.g. one per core, heights in opposite orders): a height
# is claimed by creating runs/claim-NN, and skipped when its checkpoint already exists.
# Usage: checkpoints/train_shipped.sh [HEIGHTS...]   (default 3..18)
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p runs
heights=("$@")
[ ${#heights[@]} -eq 0 ] && heights=($(seq 3 18))
for n in "${heights[@]}"; do
  nn=$(printf %02d "$n")
  [ -e "checkpoints/dqn-levels-$nn.safetensors" ] && continue
  mkdir "runs/claim-$nn" 2>/dev/null || continue
  for seed in 0 1 2 3 4 5; do
    out="runs/shipped-levels-$nn-seed$seed.safetensors"
    summary=$(.venv/bin/jenga-viz train --levels "$n" --preset tuned --seed "$seed" --steps 150000 \
      --eval-every 1000 --stop-at-optimum --out "$out" --metrics "runs/shipped-levels-$nn-seed$seed.csv" \
      --no-progress --json)
    echo "$summary" | tee -a runs/shipped.jsonl
    if echo "$summary" | grep -q '"reached_optimum": true'; then
      mv "$out" "checkpoints/dqn-levels-$nn.safetensors"
      break
    fi
  done
done
