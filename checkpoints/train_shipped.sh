#!/usr/bin/env bash
# How the shipped checkpoints were trained: one model per height, tuned preset.
#  1. seed 0 from scratch, up to 150,000 moves, stopping at the first greedy validation game
#     (every 1,000 moves) that reaches the solver's optimum after at least 1,000 updates;
#  2. if it did not get there, --resume that run at a lower learning rate (2e-4) up to
#     400,000 moves, same stopping rule (this is how 17 and 18 levels were finished);
#  3. if still not, the next seed, and so on.
# Several copies may run at once (e.g. heights in opposite orders): a height is claimed by
# creating runs/claim-NN, and skipped when its checkpoint already exists.
# Usage: checkpoints/train_shipped.sh [HEIGHTS...]   (default 3..18)
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p runs
heights=("$@")
[ ${#heights[@]} -eq 0 ] && heights=($(seq 3 18))
train() {  # train OUT ARGS... ; succeeds when the run reached the optimum
  local out=$1; shift
  local summary
  summary=$(.venv/bin/jenga-viz train --levels "$n" --preset tuned --eval-every 1000 --stop-at-optimum \
    --out "$out" --metrics "${out%.safetensors}.csv" --no-progress --json "$@")
  echo "$summary" | tee -a runs/shipped.jsonl
  echo "$summary" | grep -q '"reached_optimum": true'
}
for n in "${heights[@]}"; do
  nn=$(printf %02d "$n")
  [ -e "checkpoints/dqn-levels-$nn.safetensors" ] && continue
  mkdir "runs/claim-$nn" 2>/dev/null || continue
  for seed in 0 1 2 3; do
    out="runs/shipped-levels-$nn-seed$seed.safetensors"
    if train "$out" --seed "$seed" --steps 150000 || train "$out" --seed "$seed" --steps 400000 --lr 2e-4 --resume; then
      mv "$out" "checkpoints/dqn-levels-$nn.safetensors"
      break
    fi
  done
done
