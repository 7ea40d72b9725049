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
def _module_local_compile_cache():
  """A persistent XLA cache that a finetune test turns on stays on for the whole process
  (jax checks it once); end it with the module. Otherwise later modules (the SAC teacher's
  large brax programs) write their CPU executables to it too, and one such write crashed the
  suite once (a segfault in ``put_executable_and_time``)."""
  import jax
  before = jax.config.jax_compilation_cache_dir
  yield
  if jax.config.jax_compilation_cache_dir != before:
    from jax._src import compilation_cache
    jax.config.update("jax_compilation_cache_dir", before)
    compilation_cache.reset_cache()
