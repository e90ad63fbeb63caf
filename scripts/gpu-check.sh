#!/usr/bin/env bash
# The GPU check: on a machine with CUDA (within ~8 minutes on one GPU), run the tests marked `gpu` and
# the benchmark's GPU rows for mlp, gru, transformer, gtrxl and units, and write the table to
# docs/results/gpu-check.md (and to $OUT when that is set).
#
# The machine brings its own PyTorch. Missing packages (gymnasium, mujoco, tyro, submitit, ...) come from
# .whl/ when it exists (fill it with scripts/gpu-wheels.sh on a machine with PyPI access); the project runs
# from this source tree, so nothing is installed into the machine's Python.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ -d .whl ] && ls .whl/*.whl >/dev/null 2>&1; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/sensorppo-site \
        .whl/*.whl || exit 1
    export PYTHONPATH=/tmp/sensorppo-site${PYTHONPATH:+:$PYTHONPATH}
fi
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1 MUJOCO_GL=${MUJOCO_GL:-egl}
"$PY" - <<'PYEOF' || exit 1
import torch
assert torch.cuda.is_available(), "no CUDA device: the GPU check needs one"
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, {torch.cuda.get_device_name(0)}")
PYEOF
out=${OUT:-docs/results}
mkdir -p "$out" bench-gpu
status=0
# -o addopts= drops the project's "not slow" default so -m selects exactly the gpu tests.
timeout 240 "$PY" -m pytest -q -p no:cacheprovider -o addopts= -m gpu tests/test_devices.py 2>&1 | tee "$out/gpu-tests.log" \
    || status=1
timeout 300 "$PY" benchmarks/throughput.py --device cuda --encoders mlp gru transformer gtrxl units --seeds 1 8 \
    --num-steps 512 --repeats 1 --no-peers --no-ceiling --out bench-gpu 2>&1 | tee "$out/gpu-bench.log" || status=1
{
    echo "# GPU check"
    echo
    echo "Command: \`bash scripts/gpu-check.sh\` ($(date -u +%Y-%m-%d), $("$PY" -c 'import torch; print(torch.cuda.get_device_name(0))'),"
    echo "CPU $(lscpu | sed -n 's/^Model name: *//p' | head -1))."
    echo
    echo '## Tests marked gpu'
    echo
    echo '```'
    tail -n 5 "$out/gpu-tests.log"
    echo '```'
    echo
    echo '## Benchmark GPU rows (steps/s per process, rollout and update seconds per iteration)'
    echo
    if [ -f bench-gpu/throughput.md ]; then cat bench-gpu/throughput.md; else tail -n 40 "$out/gpu-bench.log"; fi
} > "$out/gpu-check.md"
cat "$out/gpu-check.md"
exit $status
