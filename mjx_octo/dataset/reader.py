"""Validating, memory-mapped dataset loader.

Every check names the file it failed on: a dataset that loads is complete, has
the shapes and dtypes of the schema, matches its own ``meta.json``, and has
finite actions and states. ``verify="full"`` also checks every image byte
against the stored crc32 blocks (the small arrays are always checked).
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mjx_octo.dataset import format as fmt
from mjx_octo.dataset.format import DatasetError
from mjx_octo.dataset.stats import stats_arrays

VERIFY_MODES = ("none", "fast", "full")
FINITE_CHUNK = 1 << 20  # rows per NaN/inf scan step, keeps memory flat on huge arrays


@dataclass
class Dataset:
  """A loaded dataset: ``arrays`` are read-only memmaps, one row per frame."""
  path: Path
  meta: dict[str, Any]
  arrays: dict[str, np.ndarray]

  def __getitem__(self, name: str) -> np.ndarray:
    if name not in self.arrays:
      raise KeyError(f"{self.path}: no array {name!r} (have {', '.join(sorted(self.arrays))})")
    return self.arrays[name]

  @property
  def num_frames(self) -> int:
    return int(self.meta["num_frames"])

  @property
  def num_episodes(self) -> int:
    return len(self.meta["episodes"]["start"])

  @property
  def episode_starts(self) -> np.ndarray:
    return np.asarray(self.meta["episodes"]["start"], np.int64)

  @property
  def episode_lengths(self) -> np.ndarray:
    return np.asarray(self.meta["episodes"]["length"], np.int64)

  @property
  def cameras(self) -> dict[str, int]:
    """Camera name -> square image size."""
    return {c: int(v["height"]) for c, v in self.meta["cameras"].items()}

  def images(self, camera: str) -> np.ndarray:
    return self[self.meta["cameras"][camera]["array"]]

  def stats(self, name: str = "action") -> dict[str, np.ndarray]:
    """Stored statistics (mean/std/min/max/p01/p99) of ``name`` as float32 arrays."""
    return stats_arrays(self.meta["stats"][name])

  def episode(self, i: int) -> dict[str, np.ndarray]:
    """All arrays of episode ``i`` (views, not copies)."""
    s, n = int(self.episode_starts[i]), int(self.episode_lengths[i])
    return {k: v[s:s + n] for k, v in self.arrays.items()}


def _fail(path: Path, msg: str) -> DatasetError:
  return DatasetError(f"{path}: {msg}")


def read_meta(root: Path) -> dict[str, Any]:
  path = root / fmt.META_FILE
  if not path.is_file():
    raise _fail(path, "missing: not a complete dataset (an interrupted write leaves no meta.json)")
  try:
    meta = json.loads(path.read_text())
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise _fail(path, f"corrupt JSON ({e})") from e
  if not isinstance(meta, dict):
    raise _fail(path, "must hold a JSON object")
  if meta.get("format") != fmt.FORMAT_NAME:
    raise _fail(path, f"format is {meta.get('format')!r}, expected {fmt.FORMAT_NAME!r}")
  if meta.get("version") != fmt.FORMAT_VERSION:
    raise _fail(path, f"format version {meta.get('version')!r}; this reader reads version "
                      f"{fmt.FORMAT_VERSION}")
  if meta.get("complete") is not True:
    raise _fail(path, "not marked complete")
  for key in ("num_frames", "arrays", "episodes", "cameras", "stats"):
    if key not in meta:
      raise _fail(path, f"lacks key {key!r}")
  return meta


def _open_array(root: Path, name: str, entry: dict[str, Any], spec: fmt.ArraySpec,
                num_frames: int) -> np.ndarray:
  path = root / entry.get("file", spec.file)
  if not path.is_file():
    raise _fail(path, f"missing array {name!r}")
  size = path.stat().st_size
  if size != entry["nbytes"]:
    what = "truncated" if size < entry["nbytes"] else "has extra bytes"
    raise _fail(path, f"{what}: {size} bytes on disk, meta.json records {entry['nbytes']}")
  try:
    arr = np.load(path, mmap_mode="r", allow_pickle=False)
  except Exception as e:  # noqa: BLE001 -- numpy raises several types for a bad header
    raise _fail(path, f"corrupt .npy ({type(e).__name__}: {e})") from e
  expect_shape = (num_frames, *spec.shape)
  if arr.dtype != np.dtype(spec.dtype):
    raise _fail(path, f"dtype {arr.dtype}, expected {spec.dtype}")
  if tuple(arr.shape) != expect_shape:
    raise _fail(path, f"shape {tuple(arr.shape)}, expected {expect_shape}")
  if tuple(entry["shape"]) != expect_shape or entry["dtype"] != spec.dtype:
    raise _fail(root / fmt.META_FILE, f"records {name} as {entry['dtype']} {tuple(entry['shape'])}, "
                                      f"expected {spec.dtype} {expect_shape}")
  return arr


def _check_crc(root: Path, entry: dict[str, Any], pool: ThreadPoolExecutor) -> None:
  from mjx_octo.dataset.writer import file_checksums

  path = root / entry["file"]
  got = file_checksums(path, entry["block_bytes"], pool)
  if got != entry["crc32"]:
    bad = next((i for i, (a, b) in enumerate(zip(got, entry["crc32"])) if a != b), 0)
    lo = bad * entry["block_bytes"]
    hi = min(lo + entry["block_bytes"], entry["nbytes"])
    raise _fail(path, f"corrupt: checksum mismatch in bytes {lo}..{hi}")


def _check_finite(path: Path, arr: np.ndarray) -> None:
  for s in range(0, arr.shape[0], FINITE_CHUNK):
    bad = ~np.isfinite(arr[s:s + FINITE_CHUNK])
    if bad.any():
      row = s + int(np.flatnonzero(bad.reshape(bad.shape[0], -1).any(1))[0])
      raise _fail(path, f"non-finite value (NaN or inf) at frame {row}")


def _check_index(root: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
  where = root / fmt.META_FILE
  ep = meta["episodes"]
  for key in ("start", "length"):
    if key not in ep:
      raise _fail(where, f"episodes lack {key!r}")
  starts, lengths = np.asarray(ep["start"], np.int64), np.asarray(ep["length"], np.int64)
  for key, val in ep.items():
    if len(val) != len(starts):
      raise _fail(where, f"episodes.{key} has {len(val)} entries, episodes.start {len(starts)}")
  fmt.check_episode_index(starts, lengths, meta["num_frames"], str(where))
  if meta.get("num_episodes", len(starts)) != len(starts):
    raise _fail(where, f"num_episodes {meta['num_episodes']} but the index lists {len(starts)}")
  expect_id = np.repeat(np.arange(len(starts), dtype=np.int32), lengths)
  if "episode_id" in arrays and not np.array_equal(arrays["episode_id"], expect_id):
    raise _fail(root / "episode_id.npy", "does not match the episode index in meta.json")
  if "step" in arrays:
    expect_step = np.arange(meta["num_frames"]) - np.repeat(starts, lengths)
    if not np.array_equal(arrays["step"], expect_step):
      raise _fail(root / "step.npy", "does not match the episode index in meta.json")


def load_dataset(path: str | os.PathLike, verify: str = "full", *,
                 _allow_temp: bool = False) -> Dataset:
  """Open and validate the dataset at ``path``; raises ``DatasetError`` naming the bad file.

  ``verify``: ``"full"`` (default) checks every byte against its checksum;
  ``"fast"`` skips the image checksums (sizes and headers are still checked);
  ``"none"`` skips checksums and the NaN/inf scan.
  """
  from mjx_octo.dataset.writer import TEMP_RE

  if verify not in VERIFY_MODES:
    raise ValueError(f"load_dataset: verify must be one of {VERIFY_MODES}, got {verify!r}")
  root = Path(path)
  if not root.is_dir():
    raise _fail(root, "no such dataset directory")
  if TEMP_RE.match(root.name) and not _allow_temp:
    raise _fail(root, "is the temp dir of an unfinished or interrupted write, not a dataset")
  meta = read_meta(root)
  n = meta["num_frames"]
  cameras = {c: int(v["height"]) for c, v in meta["cameras"].items()}
  try:
    specs = fmt.frame_specs(cameras)
  except DatasetError as e:
    raise _fail(root / fmt.META_FILE, str(e)) from e
  for name in specs:
    if name not in meta["arrays"]:
      raise _fail(root / specs[name].file, f"missing: meta.json lists no array {name!r}")
  arrays = {name: _open_array(root, name, meta["arrays"][name], spec, n)
            for name, spec in specs.items()}
  if verify != "none":
    for name, spec in specs.items():  # before checksums: a NaN is the more useful message
      if spec.finite:
        _check_finite(root / spec.file, arrays[name])
    with ThreadPoolExecutor(max_workers=min(32, os.cpu_count() or 1)) as pool:
      for name, spec in specs.items():
        if verify == "full" or spec.dtype != "uint8":
          _check_crc(root, meta["arrays"][name], pool)
  _check_index(root, meta, arrays)
  return Dataset(path=root, meta=meta, arrays=arrays)
