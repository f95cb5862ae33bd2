#!/usr/bin/env bash
# Install the project (CPU torch first, so pip does not pull a CUDA build), lint it, and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install -q "torch==2.13.0"
python3 -m pip install -q -e ".[dev]"
# Optional: Chromium from the distribution, for tests/test_inspect_browser.py (skips with the reason without it).
# Never fails the script: no root, no apt, no network all just leave it uninstalled.
if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then
    if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ]; then
        (timeout 300 apt-get install -y -q chromium >/dev/null 2>&1 || \
         (timeout 300 apt-get update -q >/dev/null 2>&1 && timeout 300 apt-get install -y -q chromium >/dev/null 2>&1) \
         || true)
    fi
fi
python3 -m ruff check .
python3 -m pytest -p no:cacheprovider "$@"
