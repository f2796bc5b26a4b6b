#!/usr/bin/env bash
# How the shipped checkpoints were trained (one model per height, tuned preset, seed 0):
# each run stops at the first greedy validation game that reaches the solver's optimum.
# Usage: checkpoints/train_shipped.sh [HEIGHTS...]   (default 3..18)
set -euo pipefail
cd "$(dirname "$0")/.."
heights=("$@")
[ ${#heights[@]} -eq 0 ] && heights=($(seq 3 18))
for n in "${heights[@]}"; do
  nn=$(printf %02d "$n")
  .venv/bin/jenga-viz train --levels "$n" --preset tuned --seed "${SEED:-0}" --steps 600000 \
    --stop-at-optimum --out "checkpoints/dqn-levels-$nn.safetensors" \
    --metrics "runs/shipped-levels-$nn.csv" --no-progress --json
done
