"""Shared test setup: CPU rendering backend and the Octo reference fixture path."""

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("JAX_PLATFORMS", "cpu")

REPO = Path(__file__).resolve().parents[1]


def reference_dir() -> Path | None:
  """`../shared/octo_reference` beside the checkout (as CI lays it), or $MJX_OCTO_REFERENCE."""
  env = os.environ.get("MJX_OCTO_REFERENCE")
  for cand in ([Path(env)] if env else []) + [REPO.parent / "shared" / "octo_reference",
                                              REPO / "shared" / "octo_reference"]:
    if (cand / "tiny_ckpt" / "config.json").exists():
      return cand
  return None


@pytest.fixture(scope="session")
def octo_reference() -> Path:
  ref = reference_dir()
  if ref is None:
    pytest.skip("Octo reference data not found: set MJX_OCTO_REFERENCE or place shared/ beside the repo")
  return ref


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
  """Drop every module's compiled XLA programs when it ends. The whole suite runs in one
  process, and three full runs crashed inside XLA's CPU compiler late in the suite (a segfault
  or abort compiling even a trivial broadcast), after some thousands of compiles had piled up."""
  yield
  import gc

  import jax
  jax.clear_caches()
  gc.collect()
