#!/usr/bin/env bash
# Sets up qsgf on a fresh Debian machine: system packages, a Rust toolchain check, a
# Python virtual environment with torch, and the package itself (built by maturin).
#
#   bash scripts/setup.sh            # venv at $QSGF_VENV, default .venv in the repo
#
# Re-running is cheap: what is installed is reused.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${QSGF_VENV:-.venv}"
PY="${PYTHON:-python3}"

need_apt=()
command -v cc >/dev/null 2>&1 || need_apt+=(build-essential)
# MuJoCo renders headless through EGL with Mesa's software rasterizer.
libs=$(ldconfig -p 2>/dev/null || /sbin/ldconfig -p 2>/dev/null || true)
grep -q libEGL_mesa.so <<<"$libs" || need_apt+=(libegl1 libegl-mesa0 libgbm1)
grep -q libGLX_mesa.so <<<"$libs" || need_apt+=(libgl1-mesa-dri libglx-mesa0)
"$PY" -c "import venv, ensurepip" >/dev/null 2>&1 || need_apt+=(python3-venv)
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -q && apt-get install -y -q "${need_apt[@]}"
  else
    echo "setup: missing system packages: ${need_apt[*]}; install them with: sudo apt-get install ${need_apt[*]}" >&2
    exit 1
  fi
fi
# SAPIEN (ManiSkill3) renders through Vulkan: Mesa 25's lavapipe from backports on Debian 12.
if [ ! -f /usr/share/vulkan/icd.d/lvp_icd.json ] || ! grep -rqs backports /etc/apt/sources.list.d/; then
  if [ "$(id -u)" = 0 ]; then
    bash scripts/install-vulkan.sh
  else
    echo "setup: ManiSkill needs a Vulkan driver; run: sudo bash scripts/install-vulkan.sh" >&2
  fi
fi
if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: cargo not found. Install a Rust toolchain (https://rustup.rs, or Debian's 'cargo' package) and re-run." >&2
  exit 1
fi

# The versions the tests passed with (scripts/lock.sh regenerates the file); QSGF_LOCK=none
# installs the newest that pyproject.toml's ranges allow instead.
LOCK="${QSGF_LOCK:-requirements/lock.txt}"
constraints=()
if [ "$LOCK" != none ]; then
  [ -f "$LOCK" ] || { echo "setup: no lock file at $LOCK (QSGF_LOCK=none installs unpinned)" >&2; exit 1; }
  constraints=(-c "$LOCK")
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating virtual environment $VENV"
  "$PY" -m venv "$VENV"
fi
pip=("$VENV/bin/python" -m pip install -q "${constraints[@]}")
"${pip[@]}" --upgrade pip setuptools
# torch first (large); numpy < 2 because ManiSkill's motion planner (mplib) needs it.
"${pip[@]}" "${QSGF_TORCH:-torch}" "numpy<2"
"${pip[@]}" "numpy<2" maturin pytest pillow ruff hypothesis
echo "setup: building and installing qsgf (with the robosuite and ManiSkill3 simulators)"
"${pip[@]}" ".[robosuite,maniskill,semantics,ray]" "numpy<2"
# robomimic 0.3's algorithms, for the cross-checks (tests/test_robomimic_crosscheck.py,
# benches/bench_robomimic.py). Without its dependencies: egl_probe builds only with cmake and
# serves robomimic's env wrapper alone (which needs mujoco_py, not installable beside robosuite 1.5).
"${pip[@]}" --no-deps "robomimic==0.3.0" termcolor psutil imageio
echo "setup: done. Activate with: source $VENV/bin/activate"
