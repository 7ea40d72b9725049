"""JAX-version compatibility shims, in one place.

brax 0.14.2 calls ``jax.device_put_replicated`` (google/brax#671), which JAX 0.10
removed. We restore it with the same contract: a pytree whose leaves gain a leading
axis of ``len(devices)``, one shard per device, usable as a pmap input. Where JAX
still has the function, ``install`` leaves it untouched.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np


def device_put_replicated(x: Any, devices: Sequence[jax.Device]) -> Any:
  """Stack ``x`` once per device along a new leading axis, sharded over ``devices``."""
  devices = list(devices)
  if not devices:
    raise ValueError("device_put_replicated: `devices` must be a non-empty sequence")
  mesh = jax.sharding.Mesh(np.array(devices), ("d",))
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("d"))

  def put(leaf):
    leaf = jax.numpy.asarray(leaf)
    shards = [jax.device_put(leaf[None], d) for d in devices]
    return jax.make_array_from_single_device_arrays(
        (len(devices),) + leaf.shape, sharding, shards)

  return jax.tree_util.tree_map(put, x)


def install() -> bool:
  """Add the shim to ``jax`` if missing. Returns True when it was installed."""
  if hasattr(jax, "device_put_replicated"):
    return False
  jax.device_put_replicated = device_put_replicated
  return True
