"""Helpers shared by the Octo test files that read ``shared/octo_reference``."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from mjx_octo.octo import OctoModel


@functools.lru_cache(maxsize=None)
def load_tiny(path: str) -> OctoModel:
  """One loaded tiny model (and so one set of compiled programs) for all octo test files."""
  return OctoModel.load_pretrained(path)


def nest(npz: np.lib.npyio.NpzFile, prefix: str) -> dict:
  """Flat ``a.b.c`` npz keys under ``prefix`` -> nested dicts."""
  out: dict = {}
  for key in npz.files:
    if key.startswith(prefix + "."):
      parts = key[len(prefix) + 1:].split(".")
      cur = out
      for p in parts[:-1]:
        cur = cur.setdefault(p, {})
      cur[parts[-1]] = npz[key]
  return out


# Fixtures: a test module imports them by name (``from octo_ref import model, npz``).
@pytest.fixture(scope="module")
def npz(octo_reference):
  return np.load(octo_reference / "tiny_reference.npz")


@pytest.fixture(scope="module")
def model(octo_reference) -> OctoModel:
  return load_tiny(str(octo_reference / "tiny_ckpt"))
