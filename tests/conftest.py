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


def shared_xla_cache(basetemp: Path) -> Path:
  """The session's persistent XLA cache, given a worker's basetemp. Under pytest-xdist each
  worker has a basetemp of its own (``popen-gwN``) inside the session's, and the cache sits in
  the session's, so a program one worker compiled is read back by the other (the two often build
  the same MJX env step or micro model train step); mjx_octo.compilation writes each entry under
  a temp name and renames it, so neither reads one half-written."""
  return (basetemp.parent if basetemp.name.startswith("popen-gw") else basetemp) / "ft_xla"


@pytest.fixture(scope="session")
def xla_cache(tmp_path_factory) -> Path:
  """The dir the finetune tests pass as --compile-cache (conftest's own, already enabled)."""
  return shared_xla_cache(tmp_path_factory.getbasetemp())


@pytest.fixture(autouse=True, scope="module")
def _shared_compile_cache(xla_cache):
  """One persistent XLA cache for the whole session: a program compiled by one module, such as
  the MJX env's reset and step or a micro model's train step, is read back by a later one instead
  of compiled again, although ``_release_compiled_programs`` drops the in-memory copies. Set again
  per module, as a test that points JAX at a cache of its own (test_sac_teacher) leaves it there.
  The dir is new each session."""
  from mjx_octo.compilation import enable_compile_cache
  enable_compile_cache(str(xla_cache))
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
