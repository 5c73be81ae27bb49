#!/usr/bin/env bash
# Sets up (reusing what is installed, rebuilding qsgf) and runs the Python test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${QSGF_VENV:-.venv}"
bash scripts/setup.sh
"$VENV/bin/python" -m pytest -q tests
