#!/usr/bin/env bash
# The GPU image runs Python 3.12 / JAX 0.11.x, which Python 3.11 cannot resolve. This builds a
# CPU venv of that stack (.venv312: JAX 0.11.2 plus the same mujoco/mjx/brax pins) and runs the
# suite in it, so a JAX API change shows up here rather than in a scarce GPU lease.
# Usage: PYTHON312=/path/to/python3.12 bash scripts/check_jax011.sh [pytest args]
set -euo pipefail
cd "$(dirname "$0")/.."
is312() { "$1" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; }
PY=${PYTHON312:-}
if [[ -z $PY ]]; then  # a pyenv shim may exist and still fail, so try each candidate
  for c in python3.12 "$HOME"/.pyenv/versions/3.12*/bin/python; do is312 "$c" && { PY=$c; break; }; done
fi
[[ -n $PY ]] && is312 "$PY" || { echo "check_jax011: no Python 3.12 (PYTHON312='${PYTHON312:-}')" >&2; exit 2; }
V=.venv312
[[ -x $V/bin/python ]] || "$PY" -m venv $V
# JAX 0.11.2 and numpy 2.5.2 as on the device image; the rest from pyproject.toml's pins,
# minus its JAX/numpy lines, which name the Python 3.11 set.
pins=$("$PY" scripts/pins.py --all-but jax jaxlib numpy)
test_pins=$("$PY" scripts/pins.py --extra test)
$V/bin/python -m pip install -q --upgrade pip
# shellcheck disable=SC2086
$V/bin/python -m pip install -q "jax==0.11.2" "jaxlib==0.11.2" "numpy==2.5.2" $pins $test_pins
$V/bin/python -m pip install -q --no-deps -e .
$V/bin/python -c 'import jax, flax, mujoco, brax; print("[check_jax011] jax", jax.__version__, "flax", flax.__version__, "mujoco", mujoco.__version__, "brax", brax.__version__)'
$V/bin/python -m pytest -q tests "$@"
