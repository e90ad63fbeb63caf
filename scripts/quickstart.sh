#!/usr/bin/env bash
# Set everything up and run the main job on a small default: a short Hopper-v4 training run under the
# paper's sensor failures (MLP and GRU, 2 seeds each), their evaluation (full and partial observability)
# and the report. Finishes in a few minutes on a laptop and prints where the results are.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
OUT=${OUT:-runs/quickstart}
STEPS=${STEPS:-20480}
for enc in mlp gru; do
  sensorppo train --env Hopper-v4 --encoder "$enc" --failure paper --seed 1 --num-seeds 2 \
    --total-steps "$STEPS" --run-dir "$OUT/hopper-$enc-paper" --force
  sensorppo evaluate "$OUT/hopper-$enc-paper" --failure none paper --episodes 5
done
sensorppo report "$OUT"
echo "results: $(cd "$OUT" && pwd)"
