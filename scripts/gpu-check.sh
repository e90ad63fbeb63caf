#!/usr/bin/env bash
# The GPU check: on a machine with CUDA (within ~8 minutes on one GPU), run the tests marked `gpu` and
# the benchmark's GPU rows for mlp, gru, transformer, gtrxl and units, and write the table to
# docs/results/gpu-check.md (and to $OUT when that is set).
#
# The machine brings its own PyTorch. The script checks which of the packages the project needs the machine
# lacks (scripts/gpu_needs.py), installs just those from wheels in .whl/ (fill it with scripts/gpu-wheels.sh
# on a machine with PyPI access) into a temporary directory, and fails with one line naming whatever is
# still missing; the project runs from this source tree, so nothing is installed into the machine's Python.
# `bash scripts/gpu-check.sh --dry-run` lists what the machine has, what would be brought and what would run.
# `bash scripts/gpu-check.sh --bf16-learning` runs, instead of the tests and the benchmark, the memory task's
# fp32-vs-bf16 learning comparison on the GPU (benchmarks/precision_learning.py: Transformer and GRU, 4 seeds
# x 150k steps) and writes docs/results/gpu-bf16-learning.md (and $OUT/gpu-bf16-learning.md).
# `bash scripts/gpu-check.sh --bf16-hopper` runs the Hopper-v4 check instead: Transformer under `paper`, 2 seeds x 100k
# steps, fp32 and bf16 (PRECISIONS="bf16" for one of them per call), and writes gpu-bf16-hopper.md; its runs are
# kept under $OUT/precision-hopper (or bench-gpu/), and a second call with the same runs there resumes them.
set -uo pipefail
MODE=check
case "${1:-}" in
    --dry-run) MODE=dry-run ;;
    --bf16-learning) MODE=bf16-learning ;;
    --bf16-hopper) MODE=bf16-hopper ;;
    "") ;;
    *) echo "gpu-check: unknown option ${1}; allowed: --dry-run, --bf16-learning, --bf16-hopper" >&2; exit 2 ;;
esac
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
WHEELS=${WHEELS:-.whl}
SITE=${SITE:-/tmp/sensorppo-site}
TESTS="timeout 240 $PY -m pytest -q -p no:cacheprovider -o addopts= -m gpu tests/test_devices.py tests/test_explicit_devices.py"
PRECISIONS=${PRECISIONS:-fp32 bf16}
HOPPER="timeout 540 $PY benchmarks/precision_learning.py --device cuda --task hopper --encoders transformer --seeds 2 --steps 100000 --precisions $PRECISIONS --out ${OUT:-bench-gpu}/precision-hopper"
LEARN="timeout 540 $PY benchmarks/precision_learning.py --device cuda --encoders transformer gru --seeds 4 --steps 150000 --out bench-gpu/precision"
BENCH="timeout 420 $PY benchmarks/throughput.py --device cuda --encoders mlp gru transformer gtrxl units --seeds 1 8 --precision fp32 bf16 --num-steps 512 --repeats 1 --no-peers --no-ceiling --out bench-gpu"
if [ "$MODE" = dry-run ]; then
    # What this machine has, what would be brought from $WHEELS, and what would run; nothing is installed.
    "$PY" scripts/gpu_needs.py --report "$WHEELS"
    "$PY" -c 'import torch; print(f"torch {torch.__version__}, CUDA available: {torch.cuda.is_available()}")' \
        2>/dev/null || echo "torch: not importable"
    echo "would run: $TESTS"
    echo "would run: $BENCH"
    echo "with --bf16-learning, instead: $LEARN"
    echo "with --bf16-hopper, instead: $HOPPER"
    echo "would write: ${OUT:-docs/results}/gpu-check.md"
    exit 0
fi
# Bring only what the machine lacks, from wheels carried in $WHEELS (scripts/gpu-wheels.sh fills it).
mapfile -t bring < <("$PY" scripts/gpu_needs.py --plan "$WHEELS")
if [ "${#bring[@]}" -gt 0 ]; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" \
        "${bring[@]}" || { echo "gpu-check: installing ${bring[*]} from $WHEELS failed" >&2; exit 1; }
    export PYTHONPATH=$SITE${PYTHONPATH:+:$PYTHONPATH}
fi
"$PY" scripts/gpu_needs.py --check "$WHEELS" || exit 1
# Nothing here renders, so MUJOCO_GL is left as the machine has it.
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
"$PY" - <<'PYEOF' || exit 1
import sys
import torch
if not torch.cuda.is_available():
    sys.exit("gpu-check: no CUDA device: the GPU check needs one")
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, {torch.cuda.get_device_name(0)}")
PYEOF
out=${OUT:-docs/results}
mkdir -p "$out" bench-gpu
if [ "$MODE" = bf16-learning ] || [ "$MODE" = bf16-hopper ]; then
    if [ "$MODE" = bf16-learning ]; then cmd=$LEARN; title="bf16 learning on a GPU: the memory task"
    else cmd=$HOPPER; title="bf16 learning on a GPU: Hopper-v4 under paper, Transformer"; fi
    $cmd 2>&1 | tee "$out/gpu-$MODE.log"
    status=${PIPESTATUS[0]}
    {
        echo "# $title"
        echo
        echo "Command: \`bash scripts/gpu-check.sh --$MODE\` ($(date -u +%Y-%m-%d), exit $status)."
        echo
        tail -n 12 "$out/gpu-$MODE.log"
    } > "$out/gpu-$MODE.md"
    cat "$out/gpu-$MODE.md"
    exit "$status"
fi
status=0
# -o addopts= drops the project's "not slow" default so -m selects exactly the gpu tests.
$TESTS 2>&1 | tee "$out/gpu-tests.log" || status=1
$BENCH 2>&1 | tee "$out/gpu-bench.log" || status=1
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
