"""JAX-version and CPU-backend compatibility shims, in one place.

brax 0.14.2 calls ``jax.device_put_replicated`` (google/brax#671), which JAX 0.10
removed. We restore it with the same contract: a pytree whose leaves gain a leading
axis of ``len(devices)``, one shard per device, usable as a pmap input. Where JAX
still has the function, ``install`` leaves it untouched. ``evaluator_compiles_once``
stops brax's evaluator compiling its unroll a second time on current JAX.
"""

from __future__ import annotations

import glob
import importlib.util
import os
import warnings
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


def _on_first_device(tree: Any) -> Any:
  dev = jax.local_devices()[0]
  return jax.tree_util.tree_map(lambda x: jax.device_put(x, dev), tree)


EVAL_ONCE_ENV = "MJX_OCTO_BRAX_EVAL_ONCE"  # "0" leaves brax's evaluator as it is (benchmarks)


OFF_WORDS = ("0", "false", "no", "off")  # what a user types to turn an on-by-default thing off


def env_switched_off(name: str) -> bool:
  """Whether the on-by-default switch $name is set to 0, false, no or off (any case)."""
  return os.environ.get(name, "1").strip().lower() in OFF_WORDS


def evaluator_compiles_once() -> bool:
  """Make brax's ``acting.Evaluator`` compile its eval unroll once, not twice.

  Its first eval state comes uncommitted out of ``jit(reset)`` and the step-0 params carry the
  shim's single-device shardings, while later params are pmap outputs on a one-device mesh, so
  the second eval's inputs have other shardings and XLA compiles the whole unroll again (~17 s
  of a cold H100 launch's time to success, side by side: docs/TEACHER.md). Putting the state and the params on the
  first local device before each unroll gives every eval the first one's input shardings.
  Idempotent; returns True when it patched. ``MJX_OCTO_BRAX_EVAL_ONCE=0`` skips it, so that
  bench/gpu_sac_cold.sh can time brax's own behaviour beside it.
  """
  if env_switched_off(EVAL_ONCE_ENV):
    return False
  from brax.training import acting

  cls = acting.Evaluator
  if getattr(cls, "_mjx_octo_compiles_once", False):
    return False
  init, run = cls.__init__, cls.run_evaluation

  def __init__(self, *args: Any, **kwargs: Any) -> None:
    init(self, *args, **kwargs)
    self._eval_state_to_donate = _on_first_device(self._eval_state_to_donate)

  def run_evaluation(self, policy_params: Any, *args: Any, **kwargs: Any) -> Any:
    return run(self, _on_first_device(policy_params), *args, **kwargs)

  cls.__init__, cls.run_evaluation = __init__, run_evaluation
  cls._mjx_octo_compiles_once = True
  return True


def install() -> bool:
  """Add the shim to ``jax`` if missing. Returns True when it was installed."""
  if hasattr(jax, "device_put_replicated"):
    return False
  jax.device_put_replicated = device_put_replicated
  return True


# XLA's CPU fusion turns MJX's kinematics into single fused kernels of 30-90 ms: with fusion
# off, a vmapped FrankaReach step on 16 envs drops from ~1.1 s to ~1.6 ms (docs/ENV.md).
# Neural-network code is ~1.3x slower unfused, a far smaller cost. XLA reads the flag when
# the backend starts, so it must be set before the first computation, and only where no
# GPU will be used (it would apply to GPU compilation too).
CPU_FUSION_FLAG = "--xla_disable_hlo_passes=fusion"
CPU_FUSION_ENV = "MJX_OCTO_XLA_CPU_FUSION"  # "1" keeps XLA's default fusion on CPU


def _gpu_possible() -> bool:
  platforms = os.environ.get("JAX_PLATFORMS", "").lower()
  if platforms:
    return any(p in platforms for p in ("cuda", "gpu", "rocm", "tpu"))
  if glob.glob("/dev/nvidia[0-9]*") or os.path.exists("/dev/kfd"):
    return True
  return importlib.util.find_spec("jax_cuda12_plugin") is not None or \
      importlib.util.find_spec("jax_cuda13_plugin") is not None


def _backend_started() -> bool:
  try:
    from jax._src import xla_bridge
    return bool(getattr(xla_bridge, "_backends", {}))
  except Exception:  # private API moved: assume not started
    return False


def configure_cpu_xla() -> bool:
  """Turn XLA fusion off for CPU-only processes. Returns True when the flag was added."""
  if os.environ.get(CPU_FUSION_ENV, "0") == "1" or _gpu_possible():
    return False
  flags = os.environ.get("XLA_FLAGS", "")
  if "xla_disable_hlo_passes" in flags:
    return False
  if _backend_started():
    warnings.warn(f"mjx_octo imported after JAX started its backend: MJX on CPU runs 10-700x "
                  f"slower unless XLA_FLAGS={CPU_FUSION_FLAG} is set before JAX starts")
    return False
  os.environ["XLA_FLAGS"] = (flags + " " + CPU_FUSION_FLAG).strip()
  return True
