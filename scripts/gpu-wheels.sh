#!/usr/bin/env bash
# Download, on a machine with PyPI access, the wheels that a GPU machine without a registry needs to run
# sensorppo from its source tree (its own PyTorch stays): gymnasium, MuJoCo, tyro, submitit and what they
# import, for CPython 3.12 on x86-64, into .whl/ (keep it out of git: it is listed in .gitignore).
# Versions follow the ones installed in .venv, so the GPU check runs what the CPU tests ran.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
PYVER=${GPU_PYTHON_VERSION:-3.12}
pkgs=(gymnasium farama-notifications mujoco mujoco-core mujoco-studio mujoco-studio-wasm websockets glfw pyopengl
      tyro docstring-parser typeguard submitit)
mkdir -p .whl
for name in "${pkgs[@]}"; do
    version=$("$PY" -m pip show "$name" 2>/dev/null | sed -n 's/^Version: //p')
    spec=$name${version:+==$version}
    "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version "$PYVER" --implementation cp \
        --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
        --platform manylinux2014_x86_64 --platform manylinux1_x86_64 --platform any -d .whl "$spec"
done
ls -1 .whl
