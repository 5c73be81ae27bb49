#!/usr/bin/env bash
# Sets up (reusing what is installed, rebuilding qsgf) and runs the main job. Until the
# pretraining pipeline lands, this is the renderer demo: a Gaussian tabletop rendered to
# PNG and fitted back by gradient descent, with timings.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${QSGF_VENV:-.venv}"
bash scripts/setup.sh
"$VENV/bin/qsgf" demo "$@"
