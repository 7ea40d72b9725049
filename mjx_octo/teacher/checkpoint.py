"""Teacher checkpoint IO: one self-contained directory, written atomically.

Layout of a teacher directory::

  network.json        obs/action sizes, hidden sizes, normalisation flag, format version
  config.json         the SacConfig it was trained with
  train_summary.json  final eval, wall-clock, env steps (absent for hand-made teachers)
  policy/             orbax PyTree: {"policy_params": ..., "normalizer": {"mean", "std"}}

Arrays are saved as NumPy so the checkpoint carries no device sharding: a teacher
trained on a GPU restores on a CPU. The directory is built under a temporary
name beside the target and renamed into place, so a reader never sees half of it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mjx_octo.config import write_json

FORMAT_VERSION = 1
NETWORK_FILE = "network.json"
CONFIG_FILE = "config.json"
SUMMARY_FILE = "train_summary.json"
POLICY_DIR = "policy"
TEACHER_SUBDIR = "teacher"  # where train/sac_brax.py puts the checkpoint inside --out


class TeacherCheckpointError(ValueError):
  """A teacher directory that is missing, incomplete or inconsistent."""


@dataclasses.dataclass(frozen=True)
class NetworkSpec:
  """Enough to rebuild the brax SAC policy network (hashable: a jit-static field)."""
  obs_size: int
  action_size: int
  hidden_layer_sizes: tuple[int, ...]
  normalize_observations: bool
  activation: str = "relu"
  distribution: str = "tanh_normal"

  @classmethod
  def from_json(cls, d: dict[str, Any], where: str) -> "NetworkSpec":
    names = {f.name for f in dataclasses.fields(cls)}
    missing = {"obs_size", "action_size", "hidden_layer_sizes", "normalize_observations"} - set(d)
    if missing:
      raise TeacherCheckpointError(f"{where}: missing keys {sorted(missing)}")
    kw = {k: v for k, v in d.items() if k in names}
    kw["hidden_layer_sizes"] = tuple(int(h) for h in kw["hidden_layer_sizes"])
    spec = cls(**kw)
    if spec.activation != "relu" or spec.distribution != "tanh_normal":
      raise TeacherCheckpointError(f"{where}: unsupported activation/distribution "
                                   f"{spec.activation!r}/{spec.distribution!r}")
    return spec


def resolve(path: str | os.PathLike) -> Path:
  """Accept a teacher dir or a run dir (``--out``) holding ``teacher/``."""
  p = Path(path).expanduser()
  if not p.exists():
    raise TeacherCheckpointError(f"teacher checkpoint {str(p)!r}: no such directory")
  if not p.is_dir():
    raise TeacherCheckpointError(f"teacher checkpoint {str(p)!r}: not a directory")
  if not (p / NETWORK_FILE).exists() and (p / TEACHER_SUBDIR / NETWORK_FILE).exists():
    p = p / TEACHER_SUBDIR
  missing = [n for n in (NETWORK_FILE, CONFIG_FILE, POLICY_DIR) if not (p / n).exists()]
  if missing:
    raise TeacherCheckpointError(
        f"teacher checkpoint {str(p)!r}: missing {', '.join(missing)} (expected "
        f"{NETWORK_FILE}, {CONFIG_FILE}, {POLICY_DIR}/ as written by train/sac_brax.py; "
        f"a run dir must hold {TEACHER_SUBDIR}/)")
  return p


def _read_json(path: Path) -> dict[str, Any]:
  try:
    d = json.loads(path.read_text())
  except (OSError, json.JSONDecodeError) as e:
    raise TeacherCheckpointError(f"{path}: cannot read JSON ({e})") from e
  if not isinstance(d, dict):
    raise TeacherCheckpointError(f"{path}: expected a JSON object")
  return d


def _to_numpy(tree: Any) -> Any:
  return jax.tree_util.tree_map(lambda x: np.asarray(jax.device_get(x)), tree)


def save(path: str | os.PathLike, policy_params: Any, normalizer: dict[str, Any],
         network: NetworkSpec, config: dict[str, Any],
         summary: dict[str, Any] | None = None) -> Path:
  """Write a teacher directory at ``path`` atomically (replacing an old one)."""
  import orbax.checkpoint as ocp

  path = Path(path).expanduser().absolute()
  path.parent.mkdir(parents=True, exist_ok=True)
  tag = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
  tmp = path.parent / f".{path.name}.tmp-{tag}"
  try:
    tmp.mkdir()
    tree = {"policy_params": _to_numpy(policy_params),
            "normalizer": {"mean": np.asarray(normalizer["mean"], np.float32),
                           "std": np.asarray(normalizer["std"], np.float32)}}
    ocp.PyTreeCheckpointer().save(tmp / POLICY_DIR, tree)
    write_json(tmp / NETWORK_FILE, {**dataclasses.asdict(network), "format_version": FORMAT_VERSION})
    write_json(tmp / CONFIG_FILE, config)
    if summary is not None:
      write_json(tmp / SUMMARY_FILE, summary)
    old = None
    if path.exists():
      old = path.parent / f".{path.name}.old-{tag}"
      os.replace(path, old)
    os.replace(tmp, path)
    if old is not None:
      shutil.rmtree(old, ignore_errors=True)
  finally:
    if tmp.exists():
      shutil.rmtree(tmp, ignore_errors=True)
  return path


def load_network(path: str | os.PathLike) -> NetworkSpec:
  p = resolve(path)
  d = _read_json(p / NETWORK_FILE)
  version = d.get("format_version", None)
  if version != FORMAT_VERSION:
    raise TeacherCheckpointError(f"{p / NETWORK_FILE}: format_version {version!r}, "
                                 f"this code reads {FORMAT_VERSION}")
  return NetworkSpec.from_json(d, str(p / NETWORK_FILE))


def load_config(path: str | os.PathLike) -> dict[str, Any]:
  return _read_json(resolve(path) / CONFIG_FILE)


def load_summary(path: str | os.PathLike) -> dict[str, Any] | None:
  p = resolve(path) / SUMMARY_FILE
  return _read_json(p) if p.exists() else None


def load_arrays(path: str | os.PathLike) -> tuple[Any, dict[str, np.ndarray]]:
  """Restore ``(policy_params, normalizer)`` as NumPy trees."""
  import orbax.checkpoint as ocp

  p = resolve(path) / POLICY_DIR
  try:
    tree = ocp.PyTreeCheckpointer().restore(p.absolute())
  except Exception as e:  # noqa: BLE001 - orbax raises many types; name the dir
    raise TeacherCheckpointError(f"{p}: orbax could not restore the policy ({type(e).__name__}: {e})") from e
  if not isinstance(tree, dict) or {"policy_params", "normalizer"} - set(tree):
    raise TeacherCheckpointError(f"{p}: expected keys policy_params, normalizer; got "
                                 f"{sorted(tree) if isinstance(tree, dict) else type(tree).__name__}")
  tree = _to_numpy(tree)
  return tree["policy_params"], tree["normalizer"]
