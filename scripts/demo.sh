#!/usr/bin/env bash
# Install the project (CPU torch first, so pip does not pull a CUDA build) and run the main job on synthetic data.
#   bash scripts/demo.sh [OUT_DIR] [--scale tiny|small]
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-out/demo}"
shift || true
python3 -m pip install -q "torch==2.13.0"
python3 -m pip install -q -e .
dawam demo --out "$out" --workers 2 "$@"
