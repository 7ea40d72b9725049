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
def _shared_compile_cache(tmp_path_factory):
  """One persistent XLA cache for the whole session (the dir the finetune tests pass as
  --compile-cache): a program compiled by one module, such as the MJX env's reset and step or a
  micro model's train step, is read back by a later one instead of compiled again, although
  ``_release_compiled_programs`` drops the in-memory copies. Set again per module, as a test that
  points JAX at a cache of its own (test_sac_teacher) leaves it there. The dir is new each session;
  under pytest-xdist each worker has its own basetemp, so its own cache, never written by two."""
  from mjx_octo.compilation import enable_compile_cache
  enable_compile_cache(str(tmp_path_factory.getbasetemp() / "ft_xla"))
  yield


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
