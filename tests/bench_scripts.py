"""Load a ``bench/`` script as a module in a test (``bench/`` is no package)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def load_bench(name: str):
  """``bench/<name>.py`` as a module, registered in ``sys.modules`` (dataclasses resolve string
  annotations through it)."""
  spec = importlib.util.spec_from_file_location(name, REPO / "bench" / f"{name}.py")
  mod = importlib.util.module_from_spec(spec)
  sys.modules[spec.name] = mod
  spec.loader.exec_module(mod)
  return mod
