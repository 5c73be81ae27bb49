#!/usr/bin/env bash
# Sets up (reusing what is installed, rebuilding qsgf) and runs the main job: the quickstart
# experiment (configs/experiment-quickstart.toml), robosuite Lift from data collection to a
# success-rate table. Extra arguments go to `qsgf experiment` (e.g. --set seeds=[0,1]).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${QSGF_VENV:-.venv}"
bash scripts/setup.sh
"$VENV/bin/qsgf" experiment configs/experiment-quickstart.toml "$@"
