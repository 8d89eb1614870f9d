#!/bin/bash
# Synthetic benchmark subset: umereg (geometric coloring) vs FPFH+RANSAC+ICP, one run (docs/benchmarks.md)
cd "$(dirname "$0")/.."; mkdir -p runs/bench_synthetic_subset
echo "=== rebuild $(date +%T)"
.venv/bin/umereg make-benchmark --dataset synthetic --rebuild
for spec in "kitti 14" "rotkitti 12" "lokitti 12"; do
  set -- $spec
  for m in umereg fpfh-ransac; do
    extra=""
    [ "$m" = umereg ] && extra="--coloring geometric"
    echo "=== $1 every $2 $m $(date +%T)"
    .venv/bin/umereg bench --dataset synthetic --benchmark $1 --every $2 --method $m $extra \
      --threads 2 --quiet --out runs/bench_synthetic_subset/${1}_${m}
  done
done
.venv/bin/umereg compare runs/bench_synthetic_subset/*_umereg runs/bench_synthetic_subset/*_fpfh-ransac --out runs/bench_synthetic_subset/compare_cdf.png
echo "=== done $(date +%T)"
