"""Atomic dataset writer: build in a hidden temp dir beside the target, then rename.

The temp dir (``.<name>.tmp-<pid>-<token>``) lives in the same parent as the
output so the final ``os.rename`` is atomic. ``meta.json`` is written last, after
every array is flushed and checksummed, and the loader refuses temp-dir names, so
an interrupted run never leaves something that loads as a complete dataset.
"""

from __future__ import annotations

import json
import mmap
import os
import re
import secrets
import shutil
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from mjx_octo.dataset import format as fmt
from mjx_octo.dataset.stats import array_stats

TEMP_RE = re.compile(r"^\.(?P<name>.+)\.(?:tmp|old)-(?P<pid>\d+)-[0-9a-f]+$")
STATS_OF = ("action", "teacher_action", "qpos", "state")


def file_checksums(path: Path, block_bytes: int = fmt.CHECKSUM_BLOCK_BYTES,
                   pool: ThreadPoolExecutor | None = None) -> list[int]:
  """crc32 of each ``block_bytes`` block of ``path`` (zlib releases the GIL, so threads help)."""
  size = path.stat().st_size
  if size == 0:
    return []
  with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
    view = memoryview(mm)
    try:
      spans = [(a, min(a + block_bytes, size)) for a in range(0, size, block_bytes)]
      crc = lambda ab: zlib.crc32(view[ab[0]:ab[1]])
      return list(pool.map(crc, spans)) if pool is not None else [crc(s) for s in spans]
    finally:
      view.release()


def _fsync(path: Path) -> None:
  fd = os.open(path, os.O_RDONLY)
  try:
    os.fsync(fd)
  finally:
    os.close(fd)


def _pid_alive(pid: int) -> bool:
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:
    return True
  return True


def clean_stale_temps(out_dir: Path) -> list[Path]:
  """Remove temp dirs of ``out_dir`` left by writers that are no longer running."""
  removed = []
  if not out_dir.parent.is_dir():
    return removed
  for p in out_dir.parent.iterdir():
    m = TEMP_RE.match(p.name)
    if m and m["name"] == out_dir.name and not _pid_alive(int(m["pid"])):
      shutil.rmtree(p, ignore_errors=True)
      removed.append(p)
  return removed


def check_target(out_dir: Path, overwrite: bool) -> None:
  """Fail before any work if ``out_dir`` exists and may not be replaced."""
  if out_dir.exists() and not overwrite:
    raise FileExistsError(f"{out_dir}: already exists; choose another --out or pass --overwrite")
  if out_dir.exists() and not out_dir.is_dir():
    raise FileExistsError(f"{out_dir}: exists and is not a directory")


class DatasetWriter:
  """Create arrays (``create`` for in-place filling, ``put`` for ready ones), then ``commit``.

  As a context manager, an exception before ``commit`` removes the temp dir.
  """

  def __init__(self, out_dir: str | os.PathLike, *, overwrite: bool = False, fsync: bool = True):
    self.out_dir = Path(out_dir).absolute()
    self.overwrite = overwrite
    self.fsync = fsync
    check_target(self.out_dir, overwrite)
    self.out_dir.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_temps(self.out_dir)
    self.tmp_dir = self.out_dir.parent / f".{self.out_dir.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    self.tmp_dir.mkdir()
    self._open: dict[str, np.ndarray] = {}
    self._files: dict[str, Path] = {}
    self.committed = False

  def __enter__(self) -> "DatasetWriter":
    return self

  def __exit__(self, exc_type, *_) -> None:
    if not self.committed:
      self.abort()

  def _path(self, name: str) -> Path:
    if name in self._files:
      raise ValueError(f"dataset writer: array {name!r} written twice")
    path = self.tmp_dir / f"{name}.npy"
    self._files[name] = path
    return path

  def create(self, name: str, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    """A writable memory-mapped ``.npy`` array to fill in place (e.g. by the renderer)."""
    arr = np.lib.format.open_memmap(self._path(name), mode="w+", dtype=np.dtype(dtype),
                                    shape=tuple(int(s) for s in shape))
    self._open[name] = arr
    return arr

  def create_npy(self, name: str, shape: tuple[int, ...], dtype: Any) -> Path:
    """An empty (sparse) ``.npy`` file of this shape for another process to fill by path."""
    path = self._path(name)
    arr = np.lib.format.open_memmap(path, mode="w+", dtype=np.dtype(dtype),
                                    shape=tuple(int(s) for s in shape))
    del arr
    return path

  def put(self, name: str, arr: np.ndarray) -> None:
    np.save(self._path(name), np.ascontiguousarray(arr), allow_pickle=False)

  def abort(self) -> None:
    self._open.clear()
    shutil.rmtree(self.tmp_dir, ignore_errors=True)

  def commit(self, meta: dict[str, Any]) -> Path:
    """Flush, checksum, write ``meta.json`` (adding arrays, stats, counts), validate, rename."""
    from mjx_octo.dataset.reader import load_dataset

    for arr in self._open.values():
      arr.flush()
    self._open.clear()
    arrays: dict[str, Any] = {}
    with ThreadPoolExecutor(max_workers=min(32, os.cpu_count() or 1)) as pool:
      if self.fsync:
        list(pool.map(_fsync, self._files.values()))
      for name, path in self._files.items():
        a = np.load(path, mmap_mode="r")
        arrays[name] = {"file": path.name, "dtype": str(a.dtype), "shape": list(a.shape),
                        "nbytes": path.stat().st_size, "block_bytes": fmt.CHECKSUM_BLOCK_BYTES,
                        "crc32": file_checksums(path, pool=pool)}
        del a
    num_frames = arrays["qpos"]["shape"][0] if "qpos" in arrays else 0
    if num_frames < 1:
      raise fmt.DatasetError(f"{self.out_dir}: refusing to write a dataset with no frames")
    stats = {}
    for name in STATS_OF:
      if name in self._files and num_frames:
        stats[name] = array_stats(np.load(self._files[name], mmap_mode="r"))
    meta = {**meta, "format": fmt.FORMAT_NAME, "version": fmt.FORMAT_VERSION, "complete": True,
            "created_unix": time.time(), "num_frames": num_frames, "arrays": arrays,
            "stats": {**stats, **meta.get("stats", {})}}
    meta["num_episodes"] = len(meta.get("episodes", {}).get("start", []))
    meta_path = self.tmp_dir / fmt.META_FILE
    meta_path.write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    if self.fsync:
      _fsync(meta_path)
    load_dataset(self.tmp_dir, verify="fast", _allow_temp=True)  # never commit an invalid dataset
    if self.fsync:
      _fsync(self.tmp_dir)
    self._rename_into_place()
    self.committed = True
    return self.out_dir

  def _rename_into_place(self) -> None:
    check_target(self.out_dir, self.overwrite)
    old = None
    if self.out_dir.exists():
      old = self.out_dir.parent / f".{self.out_dir.name}.old-{os.getpid()}-{secrets.token_hex(4)}"
      os.rename(self.out_dir, old)
    os.rename(self.tmp_dir, self.out_dir)
    if self.fsync:
      _fsync(self.out_dir.parent)
    if old is not None:
      shutil.rmtree(old, ignore_errors=True)


def write_dataset(out_dir: str | os.PathLike, frames: dict[str, np.ndarray],
                  images: dict[str, np.ndarray], episodes: dict[str, Any],
                  provenance: dict[str, Any] | None = None, *, overwrite: bool = False,
                  fsync: bool = True, extra_meta: dict[str, Any] | None = None) -> Path:
  """Write in-memory arrays as a dataset at ``out_dir`` atomically; returns its path.

  ``frames``: per-frame arrays by name (see ``format.FRAME_ARRAYS``); ``images``:
  camera name -> (N, S, S, 3) uint8; ``episodes``: ``start``/``length`` lists plus
  optional per-episode lists (``success``, ``source_index``, ...).
  """
  with DatasetWriter(out_dir, overwrite=overwrite, fsync=fsync) as w:
    for name, arr in frames.items():
      w.put(name, arr)
    for cam, arr in images.items():
      w.put(fmt.CAMERAS[cam][0], arr)
    meta = {"episodes": episode_meta(episodes), "provenance": provenance or {},
            "cameras": camera_meta({cam: arr.shape[1] for cam, arr in images.items()}),
            **(extra_meta or {})}
    return w.commit(meta)


def episode_meta(episodes: dict[str, Any]) -> dict[str, list]:
  """JSON-ready episode index: every value a plain list."""
  return {k: np.asarray(v).tolist() for k, v in episodes.items()}


def camera_meta(sizes: dict[str, int]) -> dict[str, dict[str, Any]]:
  return {cam: {"array": fmt.CAMERAS[cam][0], "height": int(s), "width": int(s)}
          for cam, s in sizes.items()}
