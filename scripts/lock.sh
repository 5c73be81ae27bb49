#!/usr/bin/env bash
# Regenerates requirements/lock.txt, the versions scripts/setup.sh installs: a scratch virtual
# environment gets what setup.sh installs, unpinned (the newest that pyproject.toml's ranges
# allow) except torch, and `pip freeze` of it becomes the lock. Run the tests on the new lock
# (bash scripts/test.sh) before committing it.
#
#   bash scripts/lock.sh                   # torch 2.15.0: every committed number was measured with it
#   QSGF_TORCH=torch bash scripts/lock.sh  # the newest torch on PyPI
set -euo pipefail
cd "$(dirname "$0")/.."
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
QSGF_VENV="$scratch/venv" QSGF_LOCK=none QSGF_TORCH="${QSGF_TORCH:-torch==2.15.0}" bash scripts/setup.sh
{
  echo "# The versions README's two commands were tested with: scripts/setup.sh installs under these"
  echo "# constraints (pip -c). Regenerate with: bash scripts/lock.sh   (torch pinned there: see its header)"
  "$scratch/venv/bin/python" -m pip freeze --all --exclude qsgf
} > requirements/lock.txt.tmp
mv requirements/lock.txt.tmp requirements/lock.txt
echo "lock: wrote requirements/lock.txt ($(grep -c '==' requirements/lock.txt) packages)"
