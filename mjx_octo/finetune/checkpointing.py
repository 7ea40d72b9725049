"""Checkpoints, resume, clean stops and the final export.

* ``Checkpointer``: an orbax ``CheckpointManager`` in ``OUT/checkpoints`` holding the
  whole ``TrainState`` plus a JSON ``meta`` (what the run was built from). Saving is
  asynchronous (the device->host copy blocks, the disk write does not); the newest
  ``keep`` are kept. A resumed state is bit-identical to the saved one, and the data
  order depends only on (seed, step), so a resumed run matches an uninterrupted one.
* ``check_meta``: a checkpoint built for another dataset/model (action dim, camera
  shapes, window, horizon) is refused, naming the checkpoint and the key, before
  any training.
* ``StopSignals``: SIGINT/SIGTERM set a flag; the loop saves and exits cleanly. A
  second SIGINT aborts at once.
* ``export_pretrained``: ``model.save_pretrained`` with the action normalisation
  stats as ``dataset_statistics``, so eval (ours or octo's) denormalises the same way.
"""

from __future__ import annotations

import logging
import signal
import threading
from pathlib import Path
from typing import Any, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp

log = logging.getLogger(__name__)

# Keys of ``meta`` that must match for a resume (the rest are reported when they differ).
STRUCTURAL_KEYS = ("action_dim", "action_horizon", "window", "cameras", "image_shapes", "model",
                   "proprio")
# What a checkpoint that predates a structural key had: it is compared as that, not skipped.
STRUCTURAL_DEFAULTS = {"proprio": "none"}


class CheckpointMismatch(ValueError):
  """A checkpoint that does not fit this run's dataset or model."""


class Checkpointer:
  def __init__(self, directory: str | Path, keep: int = 3, async_save: bool = True):
    self.directory = Path(directory).absolute()
    opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                        enable_async_checkpointing=async_save)
    self._mngr = ocp.CheckpointManager(self.directory, options=opts)

  def latest_step(self) -> int | None:
    return self._mngr.latest_step()

  def all_steps(self) -> list[int]:
    return sorted(self._mngr.all_steps())

  def save(self, step: int, state: Any, meta: Mapping[str, Any]) -> bool:
    if step in self._mngr.all_steps():
      return False
    saved = self._mngr.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(dict(meta))), force=True)
    return bool(saved)

  def restore_meta(self, step: int) -> dict[str, Any]:
    out = self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    return dict(out["meta"])

  def restore_state(self, step: int, like: Any) -> Any:
    """Restore into the structure, shapes, dtypes and shardings of ``like``."""
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
    try:
      out = self._mngr.restore(step, args=ocp.args.Composite(
          state=ocp.args.StandardRestore(abstract)))
    except (ValueError, KeyError, TypeError) as e:
      raise CheckpointMismatch(
          f"{self.directory / str(step)}: the saved train state does not fit this run's model "
          f"and optimiser ({type(e).__name__}: {e}). Use another --out, or --no-resume with "
          f"an empty --out.") from e
    return out["state"]

  def restore_raw(self, step: int) -> dict[str, Any]:
    """The saved state as nested dicts on one local device, whatever mesh saved it."""
    one = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    out = self._mngr.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(fallback_sharding=one)))
    return dict(out["state"])

  def restore_params(self, step: int, like: Any) -> Any:
    """Only the params of a saved state (for eval), checked against ``like``'s tree.

    Frozen params are not saved (``slim_state``): ``like``'s are used for them.
    """
    from mjx_octo.finetune.optim import merge_frozen
    import flax.traverse_util as tu

    saved = self.restore_raw(step)["params"]
    flat_saved = tu.flatten_dict(dict(saved), sep="/")
    flat_like = tu.flatten_dict(dict(like), sep="/")
    missing = {k: v for k, v in flat_like.items() if k not in flat_saved}
    params = merge_frozen(saved, tu.unflatten_dict(missing, sep="/"))
    def shapes(tree):
      return {jax.tree_util.keystr(p): np.shape(x)
              for p, x in jax.tree_util.tree_leaves_with_path(tree)}
    want, got = shapes(like), shapes(params)
    if want != got:
      diff = sorted(set(want.items()) ^ set(got.items()))[:6]
      raise CheckpointMismatch(f"{self.directory / str(step)}: saved params do not fit the run's "
                               f"model (first differences: {diff})")
    return jax.tree.map(lambda x, ref: jax.numpy.asarray(x, ref.dtype), params, like)

  def wait(self) -> None:
    self._mngr.wait_until_finished()

  def close(self) -> None:
    self._mngr.wait_until_finished()
    self._mngr.close()


def check_meta(saved: Mapping[str, Any], current: Mapping[str, Any], where: str) -> list[str]:
  """Raise on structural mismatches; return notes on other differences."""
  saved = {**{k: v for k, v in STRUCTURAL_DEFAULTS.items() if k in current}, **saved}
  for key in STRUCTURAL_KEYS:
    if key in current and key in saved and _norm(saved[key]) != _norm(current[key]):
      raise CheckpointMismatch(
          f"{where}: checkpoint has {key}={saved[key]!r} but this run has {current[key]!r}. "
          f"Resume with the dataset/model it was trained on, or start fresh with another --out.")
  notes = []
  for key in sorted(set(saved) & set(current) - set(STRUCTURAL_KEYS)):
    if _norm(saved[key]) != _norm(current[key]):
      notes.append(f"{key}: checkpoint {saved[key]!r} -> now {current[key]!r}")
  return notes


def _norm(x: Any) -> Any:
  if isinstance(x, Mapping):
    return {k: _norm(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_norm(v) for v in x]
  return x


class StopSignals:
  """SIGINT/SIGTERM -> ``requested``; restores the old handlers on exit."""

  def __init__(self):
    self.requested: str | None = None
    self._old: dict[int, Any] = {}

  def _handle(self, signum, frame):  # noqa: ARG002
    name = signal.Signals(signum).name
    if self.requested == "SIGINT" and signum == signal.SIGINT:
      raise KeyboardInterrupt  # second Ctrl-C: give up on the clean stop
    self.requested = name
    log.warning("%s received: saving a checkpoint and stopping after this step", name)

  def __enter__(self) -> "StopSignals":
    if threading.current_thread() is threading.main_thread():
      for s in (signal.SIGINT, signal.SIGTERM):
        self._old[s] = signal.signal(s, self._handle)
    return self

  def __exit__(self, *exc) -> None:
    for s, h in self._old.items():
      signal.signal(s, h)


def dataset_statistics(action_stats: Mapping[str, Any], num_transitions: int,
                       num_trajectories: int,
                       proprio_stats: Mapping[str, Any] | None = None) -> dict[str, Any]:
  """Octo's layout: {"action": {mean, std, min, max, p01, p99, mask}, ["proprio": same],
  counts}."""
  def entry(stats: Mapping[str, Any]) -> dict[str, Any]:
    out = {k: np.asarray(v, np.float32).tolist() for k, v in stats.items()
           if k in ("mean", "std", "min", "max", "p01", "p99")}
    out["mask"] = [True] * len(out["mean"])
    return out

  doc = {"action": entry(action_stats)}
  if proprio_stats is not None:
    doc["proprio"] = entry(proprio_stats)
  return {**doc, "num_transitions": int(num_transitions),
          "num_trajectories": int(num_trajectories)}


FROZEN_FILE = "frozen.msgpack"


def write_frozen(directory: str | Path, frozen: Any) -> Path | None:
  """The frozen params (T5), once per run: train checkpoints leave them out."""
  import flax.serialization

  if not jax.tree.leaves(frozen):
    return None
  from mjx_octo.config import write_atomic
  data = flax.serialization.msgpack_serialize(jax.tree.map(np.asarray, jax.device_get(frozen)))
  return write_atomic(Path(directory) / FROZEN_FILE, lambda tmp: tmp.write_bytes(data))


def read_frozen(directory: str | Path) -> dict[str, Any] | None:
  import flax.serialization

  path = Path(directory) / FROZEN_FILE
  if not path.is_file():
    return None
  return flax.serialization.msgpack_restore(path.read_bytes())


def export_pretrained(model: Any, params: Any, step: int, directory: str | Path,
                      statistics: Mapping[str, Any]) -> Path:
  """Write an octo-layout checkpoint (config, example batch, stats, params) to ``directory``."""
  directory = Path(directory).absolute()
  host_params = jax.device_get(params)
  model = model.replace(params=host_params, dataset_statistics=dict(statistics))
  model.save_pretrained(step, str(directory))
  return directory
