#!/usr/bin/env bash
# Sets up toolsight on a fresh Debian/Ubuntu machine: system libraries for headless EGL rendering
# and Redis (when missing and we may install them), Chromium + chromedriver for the viewer's browser test, then .venv with the locked
# package set (uv.lock): the package, its service, ONNX, viz and rerun extras and the dev group. Safe to run again: it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib "libEGL.so.1" || need_apt+=(libegl1)
have_lib "libEGL_mesa.so.0" || need_apt+=(libegl-mesa0)
have_lib "libgbm.so.1" || need_apt+=(libgbm1)
[ -e /usr/lib/x86_64-linux-gnu/dri/swrast_dri.so ] || [ -e /usr/lib/aarch64-linux-gnu/dri/swrast_dri.so ] \
  || ls /usr/lib/*/dri/*swrast* >/dev/null 2>&1 || need_apt+=(libgl1-mesa-dri)
command -v redis-server >/dev/null 2>&1 || need_apt+=(redis-server)
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "[setup] installing system packages: ${need_apt[*]}"
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}"
fi
# headless Chromium + its driver for the web viewer's browser test (tests/services/test_viewer.py);
# optional: without them that test skips, so a failed install only warns
if ! { [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ]; }; then
  echo "[setup] installing system packages: chromium chromium-driver (viewer browser test)"
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  { $SUDO apt-get update -qq \
    && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends \
      chromium chromium-driver; } \
    || echo "[setup] warning: could not install chromium; the viewer browser test will skip"
fi

# Python packages: exactly the set in uv.lock (uv sync --locked fails when pyproject.toml and
# uv.lock disagree). uv itself is pinned and comes from PyPI into a small bootstrap venv.
UV_VERSION=0.13.15
UV=.cache/uv-bootstrap/bin/uv
if [ ! -x "$UV" ] || [ "$("$UV" --version | cut -d' ' -f2)" != "$UV_VERSION" ]; then
  echo "[setup] installing uv $UV_VERSION into .cache/uv-bootstrap"
  PY=${PYTHON:-python3}
  "$PY" -m venv .cache/uv-bootstrap
  .cache/uv-bootstrap/bin/python -m pip install -q --disable-pip-version-check "uv==$UV_VERSION"
fi
# the interpreter: .python-version (3.11) unless PYTHON names one
py_args=()
[ -n "${PYTHON:-}" ] && py_args=(--python "$PYTHON")
echo "[setup] uv sync --locked (toolsight[services,onnx,viz,rerun] + the dev group) into .venv"
"$UV" sync --locked --extra services --extra onnx --extra viz --extra rerun "${py_args[@]}"
echo "[setup] ready: .venv/bin/toolsight"
