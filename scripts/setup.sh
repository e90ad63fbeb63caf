#!/usr/bin/env bash
# Create .venv inside the project and install sensorppo with its test dependencies.
# torch is pinned to 2.13.0 (CPU wheel); any looser pin pulls a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip
python -m pip install -q "torch==2.13.0"
python -m pip install -q -e ".[test]"
