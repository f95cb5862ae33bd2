#!/usr/bin/env bash
# Install the project (CPU torch first, so pip does not pull a CUDA build), lint it, and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install -q "torch==2.13.0"
python3 -m pip install -q -e ".[dev]"
python3 -m ruff check .
python3 -m pytest -p no:cacheprovider "$@"
