"""Read and write checkpoints in the official Octo layout.

::

  DIR/config.json              full config; model parts are ModuleSpec dicts
  DIR/example_batch.msgpack    flax msgpack of the (batch-1) example batch
  DIR/dataset_statistics.json  normalisation statistics (nested lists)
  DIR/<step>/default/checkpoint  all params in one flax msgpack (orbax "aggregate" file)
  DIR/<step>/default/_METADATA   orbax tree metadata (every leaf skip_deserialize: true)

Readers pick the largest numeric step unless told. When a step holds no aggregate file (or one
whose leaves are placeholders), the params are in orbax OCDBT/zarr form and we let orbax read
them. Writers build the whole step in a temp dir next to it and rename it into place, so a
crash never leaves a half-written step.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Any, Mapping, Optional

import flax.serialization
import jax
import numpy as np

PARAMS_FILE = "checkpoint"


class CheckpointError(ValueError):
  """A checkpoint directory that does not hold what the layout promises."""


def step_dirs(path: str | os.PathLike) -> dict[int, Path]:
  path = Path(path)
  if not path.is_dir():
    raise CheckpointError(f"{path}: not a directory")
  return {int(p.name): p for p in path.iterdir() if p.is_dir() and p.name.isdigit()}


def latest_step(path: str | os.PathLike) -> int:
  steps = step_dirs(path)
  if not steps:
    raise CheckpointError(f"{path}: no numeric step directory (expected e.g. "
                          f"{path}/300000/default)")
  return max(steps)


def _read_json(path: Path) -> Any:
  if not path.is_file():
    raise CheckpointError(f"{path}: missing")
  try:
    return json.loads(path.read_text())
  except json.JSONDecodeError as e:
    raise CheckpointError(f"{path}: not valid JSON ({e})") from e


def read_config(path: str | os.PathLike) -> dict[str, Any]:
  config = _read_json(Path(path) / "config.json")
  if "model" not in config:
    raise CheckpointError(f"{Path(path) / 'config.json'}: no 'model' key")
  head = config["model"].get("heads", {}).get("action", {}).get("kwargs", {})
  if "pred_horizon" in head:  # pre-1.0 name
    head["action_horizon"] = head.pop("pred_horizon")
  return config


def read_example_batch(path: str | os.PathLike) -> dict[str, Any]:
  f = Path(path) / "example_batch.msgpack"
  if not f.is_file():
    raise CheckpointError(f"{f}: missing")
  batch = flax.serialization.msgpack_restore(f.read_bytes())
  if "tasks" in batch and "task" not in batch:
    batch["task"] = batch.pop("tasks")
  obs = batch.get("observation")
  if obs is None or "task" not in batch:
    raise CheckpointError(f"{f}: needs 'observation' and 'task' entries, has {sorted(batch)}")
  if "timestep_pad_mask" not in obs and "pad_mask" in obs:
    obs["timestep_pad_mask"] = obs["pad_mask"]
  return batch


def _to_arrays(tree: Any) -> Any:
  if isinstance(tree, Mapping):
    return {k: _to_arrays(v) for k, v in tree.items()}
  return np.asarray(tree)


def read_dataset_statistics(path: str | os.PathLike) -> Optional[dict[str, Any]]:
  f = Path(path) / "dataset_statistics.json"
  if not f.is_file():
    return None
  return _to_arrays(_read_json(f))


def _has_placeholders(tree: Any) -> bool:
  if isinstance(tree, Mapping):
    return any(_has_placeholders(v) for v in tree.values())
  return isinstance(tree, (str, bytes))


def read_params(path: str | os.PathLike, step: Optional[int] = None) -> tuple[dict[str, Any], int]:
  """(nested numpy params, step) from DIR/<step>/default."""
  steps = step_dirs(path)
  step = latest_step(path) if step is None else int(step)
  if step not in steps:
    raise CheckpointError(f"{path}: no step {step} (have {sorted(steps)})")
  item = steps[step] / "default"
  if not item.is_dir():
    item = steps[step]
  agg = item / PARAMS_FILE
  if agg.is_file():
    params = flax.serialization.msgpack_restore(agg.read_bytes())
    if not _has_placeholders(params):
      return params, step
  return _orbax_restore(item), step


def _orbax_restore(item: Path) -> dict[str, Any]:
  try:
    import orbax.checkpoint as ocp
    restored = ocp.PyTreeCheckpointer().restore(str(item.resolve()))
  except Exception as e:  # noqa: BLE001 - report what orbax said with the path
    raise CheckpointError(f"{item}: no readable aggregate '{PARAMS_FILE}' file and orbax could "
                          f"not restore it: {e}") from e
  return jax.tree_util.tree_map(np.asarray, restored)


def _flat_keys(tree: Mapping[str, Any], prefix: tuple = ()) -> list[tuple]:
  out = []
  for k, v in tree.items():
    if isinstance(v, Mapping):
      out += _flat_keys(v, prefix + (k,))
    else:
      out.append(prefix + (k,))
  return out


def _metadata(params: Mapping[str, Any]) -> dict[str, Any]:
  tree = {}
  for key in _flat_keys(params):
    tree[str(tuple(key))] = {
        "key_metadata": [{"key": k, "key_type": 2} for k in key],
        "value_metadata": {"value_type": "jax.Array", "skip_deserialize": True}}
  return {"tree_metadata": tree, "use_zarr3": False}


def _atomic_write(path: Path, data: bytes) -> None:
  from mjx_octo.config import write_atomic
  write_atomic(path, lambda tmp: tmp.write_bytes(data))


def _jsonable(tree: Any) -> Any:
  if isinstance(tree, Mapping):
    return {k: _jsonable(v) for k, v in tree.items()}
  if isinstance(tree, (np.ndarray, np.generic, jax.Array)):
    return np.asarray(tree).tolist()
  if isinstance(tree, tuple):
    return [_jsonable(v) for v in tree]
  return tree


def write_params(path: str | os.PathLike, step: int, params: Mapping[str, Any]) -> Path:
  """Write DIR/<step>/default/{checkpoint,_METADATA}, replacing an existing step atomically."""
  path = Path(path)
  path.mkdir(parents=True, exist_ok=True)
  host = jax.tree_util.tree_map(lambda x: np.asarray(jax.device_get(x)), dict(params))
  tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{int(step)}-", dir=path))
  try:
    (tmp / "default").mkdir()
    (tmp / "default" / PARAMS_FILE).write_bytes(flax.serialization.msgpack_serialize(host))
    (tmp / "default" / "_METADATA").write_text(json.dumps(_metadata(host)))
    final = path / str(int(step))
    if final.exists():
      trash = path / f".old-{int(step)}-{uuid.uuid4().hex[:8]}"
      os.replace(final, trash)
      os.replace(tmp, final)
      shutil.rmtree(trash, ignore_errors=True)
    else:
      os.replace(tmp, final)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return final


def write_metadata(path: str | os.PathLike, config: Mapping[str, Any],
                   example_batch: Mapping[str, Any],
                   dataset_statistics: Optional[Mapping[str, Any]]) -> None:
  """config.json, example_batch.msgpack and dataset_statistics.json, each written atomically."""
  path = Path(path)
  path.mkdir(parents=True, exist_ok=True)
  _atomic_write(path / "config.json", json.dumps(_jsonable(config), sort_keys=True).encode())
  batch = jax.tree_util.tree_map(lambda x: np.asarray(jax.device_get(x)), dict(example_batch))
  _atomic_write(path / "example_batch.msgpack", flax.serialization.msgpack_serialize(batch))
  if dataset_statistics is not None:
    _atomic_write(path / "dataset_statistics.json",
                  json.dumps(_jsonable(dataset_statistics)).encode())
