#!/bin/bash
# Evaluate one learned-coloring checkpoint on every set the model card reports (docs/model_card.md):
#   scripts/eval_learned.sh WEIGHTS NAME      e.g. runs/train_outdoor/weights_last.pt step5000
# Writes runs/eval_NAME/{heldout_sim.json, kitti21x6/, bench_*/, speed/}.
# About 45 min on 2 free cores; each part resumes or is cheap to rerun.
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:?weights file}; NAME=${2:?run name}; OUT=runs/eval_$NAME; mkdir -p "$OUT"
echo "=== held-out simulated pairs $(date +%T)"
.venv/bin/python -c "
from umereg.training.train import compare_on_sim
compare_on_sim('learned', '$W', '$OUT/heldout_sim.json', 'runs/heldout_sim/pairs', n=20)"
echo "=== real KITTI, 21 pairs x (as given + 5 yaws) $(date +%T)"
.venv/bin/umereg bench-kitti-pairs --out "$OUT/kitti21x6" --yaw-trials 5 --coloring learned --weights "$W" --quiet
echo "=== synthetic benchmark subset $(date +%T)"
for spec in "kitti 14" "rotkitti 12" "lokitti 12"; do
  set -- $spec
  .venv/bin/umereg bench --dataset synthetic --benchmark $1 --every $2 --method umereg --coloring learned \
    --weights "$W" --threads 2 --quiet --out "$OUT/bench_$1"
done
echo "=== per-stage timings $(date +%T)"
.venv/bin/umereg bench-speed --methods umereg --runs 3 --coloring learned --set "umereg:coloring.weights=\"$W\"" \
  --out "$OUT/speed"
echo "=== done $(date +%T)"
