#!/usr/bin/env bash
# Set everything up and run the main job on a small default: short Hopper-v4 training runs of the MLP and
# the GRU (2 seeds each), once with all sensors working ("none") and once under the paper's sensor failures,
# their evaluation (full and partial observability) and the report, whose retention table and claim checks
# need both. Finishes in a few minutes on a laptop and prints where the results are.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
OUT=${OUT:-runs/quickstart}
# Steps per seed and run: 4 runs x 2 seeds x 10,240 steps keep the whole job to a few minutes.
STEPS=${STEPS:-10240}
for enc in mlp gru; do
  for failure in none paper; do
    sensorppo train --env Hopper-v4 --encoder "$enc" --failure "$failure" --seed 1 --num-seeds 2 \
      --total-steps "$STEPS" --run-dir "$OUT/hopper-$enc-$failure" --force
    sensorppo evaluate "$OUT/hopper-$enc-$failure" --failure none paper --episodes 5
  done
done
sensorppo report "$OUT"
echo "results: $(cd "$OUT" && pwd)"
