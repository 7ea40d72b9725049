#!/usr/bin/env bash
# Set up a fresh CPU machine: system GL libraries, a venv, and the pinned package.
# Idempotent: re-running only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
# OSMesa renders on CPU; Mesa's EGL (llvmpipe through the swrast DRI driver) lets the tests
# run the EGL path that GPU hosts use.
for lib in libOSMesa.so.8 libEGL.so.1 libEGL_mesa.so.0; do
  ldconfig -p 2>/dev/null | grep -q "$lib" || need_apt+=("$lib")
done
compgen -G "/usr/lib/*/dri/swrast_dri.so" >/dev/null || need_apt+=(swrast_dri.so)
if ((${#need_apt[@]})); then
  echo "[setup] installing system GL libraries (OSMesa for CPU rendering, EGL for GPU hosts)"
  SUDO=""; [[ $(id -u) -ne 0 ]] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libosmesa6 libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null
fi

PY=${PYTHON:-python3}
if [[ ! -x .venv/bin/python ]]; then
  echo "[setup] creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
echo "[setup] installing mjx_octo and its pinned dependencies"
.venv/bin/python -m pip install -q -e ".[test]"
echo "[setup] done: $(.venv/bin/python -c 'import jax, mujoco; print("jax", jax.__version__, "mujoco", mujoco.__version__)')"
