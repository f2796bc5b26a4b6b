#!/usr/bin/env bash
# How the shipped checkpoints were trained.
#
# Solo (checkpoints/dqn-levels-NN.safetensors): one model per height, tuned preset.
#  1. seed 0 from scratch, up to 150,000 moves, stopping at the first greedy validation game
#     (every 1,000 moves) that reaches the solver's optimum after at least 1,000 updates;
#  2. if it did not get there, --resume that run at a lower learning rate (2e-4) up to
#     400,000 moves, same stopping rule (this is how 16, 17 and 18 levels were finished);
#  3. if still not, the next seed, and so on.
#  They were trained in checkpoint format 1 by the earlier trainer and rewritten in format 2
#  (the same weights, new metadata) by scripts/convert_checkpoints_v1.py. The unified trainer
#  made those from-scratch runs move for move (e.g. 10 levels, seed 0: 36,000 moves, 1,061
#  updates) until its update stopped back-propagating through the next positions and Adam
#  ran fused (the same algorithm in another floating-point order), so a rerun now takes
#  other paths to the optimum. A --resume also restores the optimizer state when the
#  checkpoint holds one (format 1 files held none, so step 2 restarted Adam's moments).
#
# Versus (checkpoints/versus.safetensors, metrics checkpoints/versus.csv): one model for every
#  height 6..18, tuned preset, seed 0, 896,000 moves (the preset's default; 14,000 batched
#  steps of 64 games), validated and checkpointed every 32,000 moves.
#
# Pybullet (checkpoints/dqn-pybullet-levels-NN.safetensors, 10 and 18 levels): the shipped rules agent
#  fine-tuned on pybullet (teleport moves, seeded block variation), tuned preset, seed 0, 2 worker
#  processes (one per core), validated every E moves with greedy games on pybullet towers of physics
#  seeds 500000 and 500001, keeping the best (NAME-best.safetensors). 10 levels: lr 1e-4, the preset's
#  exploration (0.5 -> 0.02), 2,000 moves, E = 250. 18 levels: lr 1e-5, exploration 0.05 -> 0.02,
#  1,200 moves, E = 400 (with lr 1e-4 the 18-level agent got worse on pybullet: validations 77, 68 at
#  the preset's exploration, 95, 83 at 0.05). Then both the fine-tuned and the rules agent play
#  `jenga-viz eval --physics pybullet --episodes 5 --seed 100` (seeds 100-104: neither training,
#  whose towers use seeds >= 1,000,000, nor validation used them); the fine-tuned agent is shipped
#  only where its mean is >= the rules agent's, its weights and metadata only (scripts/ship_checkpoint.py,
#  which records both evaluations in it).
#
# Several copies may run at once (e.g. heights in opposite orders): a height is claimed by
# creating runs/claim-NN, and skipped when its checkpoint already exists.
# Usage: checkpoints/train_shipped.sh [HEIGHTS...]   (default 3..18)
#        checkpoints/train_shipped.sh versus
#        checkpoints/train_shipped.sh pybullet [HEIGHTS...]   (default 10 18)
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p runs
if [ "${1:-}" = versus ]; then
  [ -e checkpoints/versus.safetensors ] && { echo "checkpoints/versus.safetensors exists: move it away first"; exit 1; }
  .venv/bin/jenga-viz train --mode versus --levels 18 --preset tuned --seed 0 \
    --out runs/versus-seed0.safetensors --no-progress --json | tee -a runs/shipped.jsonl
  mv runs/versus-seed0.safetensors checkpoints/versus.safetensors
  mv runs/versus-seed0.csv checkpoints/versus.csv
  exit 0
fi
if [ "${1:-}" = pybullet ]; then
  shift
  heights=("$@")
  [ ${#heights[@]} -eq 0 ] && heights=(10 18)
  for n in "${heights[@]}"; do
    nn=$(printf %02d "$n")
    [ -e "checkpoints/dqn-pybullet-levels-$nn.safetensors" ] && continue
    if [ "$n" -ge 14 ]; then
      opts=(--lr 1e-5 --eps-start 0.05 --eps-end 0.02 --steps 1200 --eval-every 400)
    else
      opts=(--lr 1e-4 --steps 2000 --eval-every 250)
    fi
    .venv/bin/jenga-viz train --physics pybullet --levels "$n" --init "checkpoints/dqn-levels-$nn.safetensors" \
      "${opts[@]}" --seed 0 --out "runs/pybullet-levels-$nn.safetensors" --no-progress --json | tee -a runs/shipped.jsonl
    for who in pybullet rules; do
      ckpt="runs/pybullet-levels-$nn-best.safetensors"
      [ "$who" = rules ] && ckpt="checkpoints/dqn-levels-$nn.safetensors"
      .venv/bin/jenga-viz eval --physics pybullet --levels "$n" --episodes 5 --seed 100 --checkpoint "$ckpt" --json \
        > "runs/eval-$who-$nn.json"
    done
    if .venv/bin/python -c "import json,sys; a,b=(json.load(open(f'runs/eval-{w}-$nn.json'))['mean_moves'] for w in ('pybullet','rules')); print(f'$n levels: pybullet {a} vs rules {b}'); sys.exit(a < b)"; then
      .venv/bin/python scripts/ship_checkpoint.py "runs/pybullet-levels-$nn-best.safetensors" \
        "checkpoints/dqn-pybullet-levels-$nn.safetensors" --from "checkpoints/dqn-levels-$nn.safetensors" \
        --eval "runs/eval-pybullet-$nn.json" "runs/eval-rules-$nn.json"
    fi
  done
  exit 0
fi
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
