#!/usr/bin/env bash
# Download, on a machine with PyPI access, the wheels that a GPU machine without a registry may need to run
# sensorppo from its source tree (its own PyTorch stays): the packages GPU images usually lack,
# for the GPU machine's Python and CPU (GPU_PYTHON_VERSION, default 3.12; GPU_ARCH x86_64 or aarch64,
# default this machine's), into .whl/ (kept out of git by .gitignore). gpu-check.sh installs only the ones
# that machine lacks. Versions follow the ones installed in .venv, so the GPU check runs what the CPU tests ran.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
PYVER=${GPU_PYTHON_VERSION:-3.12}
ARCH=${GPU_ARCH:-$(uname -m)}
# What GPU images usually lack (gpu_needs.USUALLY_MISSING) plus mujoco's own parts, and any distribution
# named on the command line (e.g. `bash scripts/gpu-wheels.sh scipy pandas` for an image without them).
mapfile -t pkgs < <("$PY" -c 'import sys; sys.path.insert(0, "scripts"); import gpu_needs
print("\n".join(gpu_needs.USUALLY_MISSING))')
pkgs+=(mujoco-core mujoco-studio mujoco-studio-wasm websockets "$@")
mkdir -p .whl
for name in "${pkgs[@]}"; do
    version=$("$PY" -m pip show "$name" 2>/dev/null | sed -n 's/^Version: //p')
    spec=$name${version:+==$version}
    "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version "$PYVER" --implementation cp \
        --platform "manylinux_2_28_$ARCH" --platform "manylinux_2_27_$ARCH" --platform "manylinux_2_17_$ARCH" \
        --platform "manylinux2014_$ARCH" --platform any -d .whl "$spec"
done
ls -1 .whl
