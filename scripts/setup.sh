#!/usr/bin/env bash
# One command that installs everything on a fresh Debian/Ubuntu machine:
#   - the apt packages for headless MuJoCo rendering (EGL + OSMesa, Mesa software drivers);
#   - a virtual environment in .venv with varp-jax, its pinned dependencies, dev tools and Ray (sweeps).
# Usage: bash scripts/setup.sh          (PYTHON=python3.12 bash scripts/setup.sh to pick Python)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

if command -v apt-get >/dev/null 2>&1; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  PKGS="libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libglib2.0-0"
  missing=$(for p in $PKGS; do dpkg -s "$p" >/dev/null 2>&1 || echo "$p"; done)
  if [ -n "$missing" ]; then
    echo "[setup] apt-get install $missing"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing >/dev/null
  fi
else
  echo "[setup] no apt-get: make sure EGL or OSMesa libraries are installed for headless rendering"
fi

"$PY" -c 'import sys; assert sys.version_info >= (3, 11), "varp-jax needs Python >= 3.11"'
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[dev,sweep]"
.venv/bin/python -c "import varp_jax.envs as e; print('[setup] ok: MUJOCO_GL =', e.ensure_gl())"
echo "[setup] done. Activate with: source .venv/bin/activate"
