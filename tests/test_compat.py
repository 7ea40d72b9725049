"""The ``jax.device_put_replicated`` shim that brax 0.14.2 needs on JAX >= 0.10."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_octo  # noqa: F401  (installs the shim)
from mjx_octo import compat


def _tree():
  return {"w": jnp.arange(6.0, dtype=jnp.float32).reshape(2, 3), "b": jnp.asarray(3, jnp.int32),
          "n": (np.ones(4, np.float32),)}


@pytest.mark.parametrize("fn", [compat.device_put_replicated, lambda x, d: jax.device_put_replicated(x, d)],
                         ids=["shim", "jax_attr"])
def test_leading_device_axis_and_values(fn):
  devices = jax.local_devices()
  out = fn(_tree(), devices)
  for src, dst in zip(jax.tree_util.tree_leaves(_tree()), jax.tree_util.tree_leaves(out)):
    src = np.asarray(src)
    assert dst.shape == (len(devices),) + src.shape
    assert dst.dtype == src.dtype
    for i in range(len(devices)):
      np.testing.assert_array_equal(np.asarray(dst[i]), src)
  assert jax.tree_util.tree_structure(out) == jax.tree_util.tree_structure(_tree())


def test_shards_live_on_the_given_devices():
  devices = jax.local_devices()
  out = compat.device_put_replicated(jnp.ones(3), devices)
  assert {s.device for s in out.addressable_shards} == set(devices)
  assert all(s.data.shape == (1, 3) for s in out.addressable_shards)


def test_usable_as_pmap_input():
  devices = jax.local_devices()
  out = compat.device_put_replicated(_tree(), devices)
  res = jax.pmap(lambda t: t["w"].sum() + t["b"] + t["n"][0].sum())(out)
  np.testing.assert_allclose(np.asarray(res), np.full(len(devices), 15.0 + 3 + 4))


def test_empty_devices_is_an_error():
  with pytest.raises(ValueError, match="non-empty"):
    compat.device_put_replicated(jnp.ones(2), [])


def test_install_keeps_an_existing_function(monkeypatch):
  sentinel = lambda x, devices: "original"  # noqa: E731
  monkeypatch.setattr(jax, "device_put_replicated", sentinel, raising=False)
  assert compat.install() is False
  assert jax.device_put_replicated is sentinel


def test_install_adds_the_shim_when_missing(monkeypatch):
  monkeypatch.delattr(jax, "device_put_replicated", raising=False)
  assert compat.install() is True
  assert jax.device_put_replicated is compat.device_put_replicated
  assert compat.install() is False  # idempotent


def test_two_host_devices_in_a_subprocess():
  """Several devices: one shard per device and pmap sees each replica."""
  code = textwrap.dedent("""
      import jax, jax.numpy as jnp, numpy as np
      from mjx_octo import compat
      devs = jax.local_devices()
      assert len(devs) == 2, devs
      out = compat.device_put_replicated({"x": jnp.arange(3.0)}, devs)
      assert out["x"].shape == (2, 3)
      assert {s.device for s in out["x"].addressable_shards} == set(devs)
      y = jax.pmap(lambda t: t["x"] * 2)(out)
      np.testing.assert_allclose(np.asarray(y), np.tile(np.arange(3.0) * 2, (2, 1)))
      print("ok")
  """)
  env = {**os.environ, "JAX_PLATFORMS": "cpu",
         "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()}
  res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
  assert res.returncode == 0 and "ok" in res.stdout, res.stderr[-2000:]
