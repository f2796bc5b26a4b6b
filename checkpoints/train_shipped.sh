#!/usr/bin/env bash
# How the shipped checkpoints were trained.
#
# Solo (checkpoints/dqn-levels-NN.safetensors): one model per height, tuned preset (the shared
#  per-level head, half the games from random reachable positions):
#  1. seed 0 from scratch, up to 150,000 moves, stopping at the first validation (every 2,000 moves)
#     whose fresh-tower game makes the solver's optimum and which plays all 200 of its random
#     validation positions to the optimum;
#  2. the bar for shipping: `jenga-viz eval` makes the optimum from the fresh tower and, with
#     `--start random --positions 500` (seed 0, positions no validation used), plays >= 99 % of them
#     to the optimum with a mean shortfall <= 0.02 moves; if not, the run goes on (no stop, to
#     300,000 moves) and is checked again; if still not, the next seed;
#  3. scripts/ship_checkpoint.py copies the weights and metadata, with both evaluations recorded.
# Versus (checkpoints/versus.safetensors, metrics checkpoints/versus.csv): one model for every
#  height 6..18, tuned preset, seed 0, 896,000 moves (the preset's default; 14,000 batched
#  steps of 64 games), validated and checkpointed every 32,000 moves.
#
# Pybullet (checkpoints/dqn-pybullet-levels-NN.safetensors):
#  10 levels: trained on pybullet from scratch (`init: none`), physics preset, seed 1, 10,000 moves,
#   validated every 500 moves on pybullet towers of physics seeds 500000 and 500001, keeping the best
#   (NAME-best.safetensors). Shipped where it plays `jenga-viz eval --physics pybullet --episodes 5
#   --seed 400` (seeds neither training, >= 1,000,000, nor validation used) to the optimum and, on the
#   rules, >= 99 % of 500 random positions to the optimum (both recorded in it).
#  18 levels: the shipped rules agent fine-tuned on pybullet (teleport moves, seeded block variation),
#   tuned preset, seed 0, lr 1e-5, exploration 0.05 -> 0.02, 1,200 moves, validated every 400 moves
#   (with lr 1e-4 the 18-level agent got worse on pybullet). Then both the fine-tuned and the rules agent
#   play `jenga-viz eval --physics pybullet --episodes 5 --seed 100`; the fine-tuned agent is shipped
#   only where its mean is >= the rules agent's and it keeps the random-position bar on the rules.
#
# Several copies may run at once (e.g. heights in opposite orders): a height is claimed by
# creating runs/claim-NN, and skipped once runs/shipped-NN.done says it was shipped.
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
    ckpt="runs/pybullet-levels-$nn-best.safetensors"
    if [ "$n" -le 13 ]; then  # from scratch
      .venv/bin/jenga-viz train --physics pybullet --levels "$n" --seed 1 --steps 10000 \
        --out "runs/pybullet-levels-$nn.safetensors" --no-progress --json | tee -a runs/shipped.jsonl
      .venv/bin/jenga-viz eval --physics pybullet --levels "$n" --episodes 5 --seed 400 --checkpoint "$ckpt" \
        --json > "runs/eval-pybullet-$nn.json"
      evals=("runs/eval-pybullet-$nn.json") from=()
      bar="p['mean_moves'] == p['optimum']"
    else  # fine-tuned
      .venv/bin/jenga-viz train --physics pybullet --levels "$n" --init "checkpoints/dqn-levels-$nn.safetensors" \
        --preset tuned --lr 1e-5 --eps-start 0.05 --eps-end 0.02 --steps 1200 --eval-every 400 --seed 0 \
        --out "runs/pybullet-levels-$nn.safetensors" --no-progress --json | tee -a runs/shipped.jsonl
      for who in pybullet rules; do
        c=$ckpt; [ "$who" = rules ] && c="checkpoints/dqn-levels-$nn.safetensors"
        .venv/bin/jenga-viz eval --physics pybullet --levels "$n" --episodes 5 --seed 100 --checkpoint "$c" \
          --json > "runs/eval-$who-$nn.json"
      done
      evals=("runs/eval-pybullet-$nn.json" "runs/eval-rules-$nn.json")
      from=(--from "checkpoints/dqn-levels-$nn.safetensors")
      bar="p['mean_moves'] >= json.load(open('runs/eval-rules-$nn.json'))['mean_moves']"
    fi
    .venv/bin/jenga-viz eval --levels "$n" --checkpoint "$ckpt" --start random --positions 500 --json \
      > "runs/eval-pybullet-random-$nn.json"
    if .venv/bin/python -c "import json,sys; p=json.load(open('runs/eval-pybullet-$nn.json')); r=json.load(open('runs/eval-pybullet-random-$nn.json')); ok=$bar and r['optimal_share'] >= 0.99 and r['mean_shortfall'] <= 0.02; print(f'$n levels on pybullet: {p[\"mean_moves\"]}, random {r[\"optimal_share\"]:.1%}:', 'ship' if ok else 'not shipped'); sys.exit(not ok)"; then
      .venv/bin/python scripts/ship_checkpoint.py "$ckpt" "checkpoints/dqn-pybullet-levels-$nn.safetensors" \
        "${from[@]}" --eval "${evals[@]}" --random-starts "runs/eval-pybullet-random-$nn.json"
    fi
  done
  exit 0
fi
heights=("$@")
[ ${#heights[@]} -eq 0 ] && heights=($(seq 3 18))
# ship OUT: the run's checkpoint passes the bar (fresh tower at the optimum; >= 99 % of 500 random
# positions played to the optimum, mean shortfall <= 0.02), and is copied into checkpoints/ with
# both evaluations in its metadata.
ship() {
  local out=$1 dst=$2
  .venv/bin/jenga-viz eval --levels "$n" --checkpoint "$out" --json > "runs/eval-fresh-$nn.json" || return 1
  .venv/bin/jenga-viz eval --levels "$n" --checkpoint "$out" --start random --positions 500 --json \
    > "runs/eval-random-$nn.json" || return 1
  .venv/bin/python - "$n" <<'PY' || return 1
import json, sys
n = int(sys.argv[1])
fresh = json.load(open(f"runs/eval-fresh-{n:02d}.json"))
rnd = json.load(open(f"runs/eval-random-{n:02d}.json"))
ok = fresh["mean_moves"] == fresh["optimum"] and rnd["optimal_share"] >= 0.99 and rnd["mean_shortfall"] <= 0.02
print(f"{n} levels: fresh {fresh['mean_moves']}/{fresh['optimum']}, random {100 * rnd['optimal_share']:.1f} %, "
      f"mean shortfall {rnd['mean_shortfall']:.3f}: {'ship' if ok else 'not yet'}")
sys.exit(0 if ok else 1)
PY
  .venv/bin/python scripts/ship_checkpoint.py "$out" "$dst" --eval "runs/eval-fresh-$nn.json" \
    --random-starts "runs/eval-random-$nn.json"
}
for n in "${heights[@]}"; do
  nn=$(printf %02d "$n")
  [ -e "runs/shipped-$nn.done" ] && continue
  mkdir "runs/claim-$nn" 2>/dev/null || continue
  for seed in 0 1 2 3; do
    out="runs/shipped-levels-$nn-seed$seed.safetensors"
    # Stop at the first validation at the bar (the fresh tower and 200 random positions), check it on
    # 500 others; if it falls short, train on (without stopping) and check again.
    .venv/bin/jenga-viz train --levels "$n" --preset tuned --seed "$seed" --steps 150000 --stop-at-optimum \
      --out "$out" --no-progress --json | tee -a runs/shipped.jsonl
    if ship "$out" "checkpoints/dqn-levels-$nn.safetensors" ||
       { .venv/bin/jenga-viz train --levels "$n" --preset tuned --seed "$seed" --steps 300000 --resume \
           --out "$out" --no-progress --json | tee -a runs/shipped.jsonl &&
         ship "$out" "checkpoints/dqn-levels-$nn.safetensors"; }; then
      touch "runs/shipped-$nn.done"
      break
    fi
  done
done
