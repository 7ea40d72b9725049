"""Batch renderer: a spawn pool of ``mujoco.Renderer`` workers returning frames via shared memory.

Each worker owns one GL context (OSMesa on CPU, EGL on GPU hosts) and one shared
block of ``capacity`` frames per camera. The parent hands out chunks of states,
small enough that every worker is busy, and copies finished frames out of the
block into the caller's arrays (which may be memory-mapped ``.npy`` files), so
no image is ever pickled. A frame depends only on its state, never on which
worker drew it or how the batch was split.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import sys
import types
import weakref
from contextlib import contextmanager
from pathlib import Path
from multiprocessing import connection, shared_memory
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from render import worker as _worker

MAX_AUTO_WORKERS = 32
SHM_FRACTION = 0.5  # of free /dev/shm we allow ourselves (docker's default is only 64 MiB)


def available_cpus() -> int:
  try:
    return len(os.sched_getaffinity(0))
  except AttributeError:  # not Linux
    return os.cpu_count() or 1


def default_num_workers() -> int:
  """One worker per usable core, capped: each worker is one single-threaded GL context."""
  return max(1, min(available_cpus(), MAX_AUTO_WORKERS))


def _shm_free_bytes() -> int | None:
  try:
    st = os.statvfs("/dev/shm")
  except (OSError, AttributeError):
    return None
  return st.f_bavail * st.f_frsize


@contextmanager
def _child_env(backend: str, num_workers: int) -> Iterator[None]:
  """What spawned children inherit: the GL backend, JAX kept off accelerators, and no ``__main__``.

  spawn re-runs the parent's main script in every child; the workers need nothing
  from it, and re-importing a training script (JAX, MJX) per worker costs seconds
  and breaks for ``python -`` or notebooks. A blank ``__main__`` during ``start()``
  makes spawn skip it.
  """
  want = {"MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend, "JAX_PLATFORMS": "cpu"}
  if backend == "osmesa" and "LP_NUM_THREADS" not in os.environ:
    # llvmpipe starts one raster thread per core in every context; share the cores instead.
    want["LP_NUM_THREADS"] = str(max(1, available_cpus() // num_workers))
  saved = {k: os.environ.get(k) for k in want}
  main = sys.modules.get("__main__")
  os.environ.update(want)
  sys.modules["__main__"] = types.ModuleType("__main__")
  try:
    yield
  finally:
    if main is not None:
      sys.modules["__main__"] = main
    for k, v in saved.items():
      if v is None:
        os.environ.pop(k, None)
      else:
        os.environ[k] = v


def _shutdown(procs: list, conns: list, blocks: list) -> None:
  """Stop workers and free shared memory; safe to call twice (also runs at exit)."""
  for c in conns:
    try:
      c.send(("stop",))
    except (OSError, EOFError, BrokenPipeError):
      pass
  for p in procs:
    p.join(timeout=10)
    if p.is_alive():
      p.terminate()
      p.join(timeout=5)
  for c in conns:
    c.close()
  for b in blocks:
    try:
      b.unlink()  # first: the name must go even if a stray view keeps the mapping alive
    except FileNotFoundError:
      pass
    try:
      b.close()
    except BufferError:
      pass
  procs.clear()
  conns.clear()
  blocks.clear()


READBACK_CHOICES = ("auto",) + _worker.READBACKS


def resolve_readback(readback: str, backend: str) -> str:
  """The concrete read-back for ``readback`` on ``backend`` ("auto": pbo on EGL, else sync)."""
  if readback not in READBACK_CHOICES:
    raise ValueError(f"BatchRenderer: readback {readback!r} is not one of {READBACK_CHOICES} "
                     "(--render-readback)")
  if readback == "auto":
    return "pbo" if backend == "egl" else "sync"
  return readback


class BatchRenderer:
  """Map batches of (qpos, target) to overhead and wrist uint8 images.

  Use as a context manager (or call :meth:`close`). ``model_xml`` may be an
  ``mujoco.MjModel``, MJCF text, or a path; ``None`` loads the project's Panda.
  ``shadows=True`` turns on shadows and reflections (~16-18x slower on llvmpipe).
  ``offsamples`` overrides the model's multisample anti-aliasing (the Panda's default 4;
  0 is ~2.5x faster on llvmpipe, with jagged edges). ``readback="pbo"`` reads frames back
  through pixel buffer objects, one map per batch instead of a GPU wait per image (same pixels;
  ``bench/bench_render.py --readback sync,pbo`` compares them). ``"auto"`` picks pbo on EGL,
  where it doubled a 16-worker pool's frames/s on an H100 host, and sync on OSMesa, where
  readback is no bottleneck. Docs: docs/DATASET.md.
  """

  def __init__(self, num_workers: int | None = None, backend: str = "osmesa",
               model_xml: Any = None, overhead_size: int = 256, wrist_size: int = 128, *,
               shadows: bool = False, offsamples: int | None = None, max_chunk: int = 32,
               timeout_s: float = 300.0,
               cameras: Sequence[str] = ("overhead", "wrist"), readback: str = "auto"):
    if backend not in _worker.BACKENDS:
      raise ValueError(f"BatchRenderer: backend {backend!r} is not one of {_worker.BACKENDS} "
                       "(--gl-backend)")
    readback = resolve_readback(readback, backend)
    num_workers = default_num_workers() if num_workers is None else int(num_workers)
    if num_workers < 1:
      raise ValueError(f"BatchRenderer: num_workers must be >= 1, got {num_workers} (--num-workers)")
    if model_xml is None:
      from mjx_octo.envs.panda_model import load_mj_model
      model_xml = load_mj_model()
    self.backend = backend
    self.num_workers = num_workers
    self.shadows = shadows
    self.offsamples = offsamples
    self.timeout_s = timeout_s
    self.readback = readback
    self.cameras = tuple(zip(cameras, (overhead_size, wrist_size)))
    model = _worker._load_model(model_xml)  # parse once here; workers get the pickled MjModel
    self.nq = int(model.nq)
    fb = _worker.frame_bytes(self.cameras)
    self.capacity = self._fit_capacity(max_chunk, fb)
    self._procs: list = []
    self._conns: list = []
    self._blocks: list = []
    self._views: list[list[np.ndarray]] = []
    self._finalizer = weakref.finalize(self, _shutdown, self._procs, self._conns, self._blocks)
    try:
      self._start(model)
    except BaseException:
      self.close()
      raise

  def _fit_capacity(self, max_chunk: int, fb: int) -> int:
    free = _shm_free_bytes()
    if free is None:
      return max_chunk
    fit = int(free * SHM_FRACTION) // (self.num_workers * fb)
    if fit < 1:
      raise RuntimeError(f"BatchRenderer: /dev/shm has {free / 2**20:.0f} MiB free, too little for "
                         f"{self.num_workers} workers x one frame ({fb / 2**20:.2f} MiB); lower "
                         "--num-workers or enlarge /dev/shm (docker --shm-size)")
    return max(1, min(max_chunk, fit))

  def _start(self, model: Any) -> None:
    ctx = mp.get_context("spawn")
    nbytes = self.capacity * _worker.frame_bytes(self.cameras)
    with _child_env(self.backend, self.num_workers):
      for _ in range(self.num_workers):
        block = shared_memory.SharedMemory(create=True, size=nbytes)
        self._blocks.append(block)
        spec = _worker.WorkerSpec(model=model, cameras=self.cameras, shm_name=block.name,
                                  capacity=self.capacity, backend=self.backend,
                                  shadows=self.shadows, offsamples=self.offsamples,
                                  readback=self.readback)
        parent, child = ctx.Pipe()
        p = ctx.Process(target=_worker.main, args=(spec, child), daemon=True,
                        name=f"render-worker-{len(self._procs)}")
        p.start()
        child.close()
        self._procs.append(p)
        self._conns.append(parent)
        self._views.append(_worker.shm_views(block.buf, self.cameras, self.capacity))
    self.worker_info = []  # per worker: pid, mujoco version, the read-back it runs
    for i, c in enumerate(self._conns):
      msg = self._recv(i, self.timeout_s, "starting")
      if msg[0] != "ready":
        raise RuntimeError(f"render worker {i} failed to start ({self.backend}):\n{msg[1]}")
      self.worker_info.append(dict(msg[1]))

  def _died(self, i: int, doing: str) -> RuntimeError:
    p = self._procs[i]
    p.join(timeout=1)
    return RuntimeError(f"render worker {i} (pid {p.pid}) died while {doing}, exit code {p.exitcode}")

  def _send(self, i: int, msg: tuple, doing: str) -> None:
    try:
      self._conns[i].send(msg)
    except (BrokenPipeError, ConnectionResetError, EOFError):
      raise self._died(i, doing) from None

  def _recv(self, i: int, timeout: float, doing: str) -> tuple:
    c = self._conns[i]
    if not c.poll(timeout):
      raise TimeoutError(f"render worker {i} gave no answer in {timeout:.0f}s while {doing}")
    try:
      return c.recv()
    except (EOFError, ConnectionResetError):
      raise self._died(i, doing) from None

  def __enter__(self) -> "BatchRenderer":
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def close(self) -> None:
    """Stop the workers and free the shared memory."""
    self._views.clear()
    self._finalizer()

  @property
  def look(self) -> dict:
    """The settings that change pixels beyond the sizes (the kwargs to render alike again)."""
    return {"shadows": self.shadows, "offsamples": self.offsamples}

  @property
  def sizes(self) -> tuple[int, ...]:
    return tuple(size for _, size in self.cameras)

  def _check_states(self, qpos: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if not self._conns:
      raise RuntimeError("BatchRenderer.render: the renderer is closed (after close() or an error)")
    qpos = np.ascontiguousarray(qpos, np.float64)
    target = np.ascontiguousarray(target, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] > self.nq:
      raise ValueError(f"BatchRenderer.render: qpos must be (B, k<={self.nq}), got {qpos.shape}")
    if target.shape != (qpos.shape[0], 3):
      raise ValueError(f"BatchRenderer.render: target must be ({qpos.shape[0]}, 3), got {target.shape}")
    return qpos, target

  def render(self, qpos: np.ndarray, target: np.ndarray,
             out: Sequence[np.ndarray] | None = None,
             progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, ...]:
    """Render ``qpos (B, k<=nq)`` and ``target (B, 3)``; returns ``(overhead, wrist)``.

    ``out`` (optional) receives the frames in place: arrays of shape ``(B, S, S, 3)``
    uint8. ``progress(n)`` is called per finished chunk.
    """
    qpos, target = self._check_states(qpos, target)
    b = qpos.shape[0]
    if out is None:
      out = [np.empty((b, s, s, 3), np.uint8) for s in self.sizes]
    for o, s in zip(out, self.sizes):
      if o.shape != (b, s, s, 3) or o.dtype != np.uint8:
        raise ValueError(f"BatchRenderer.render: out array must be ({b}, {s}, {s}, 3) uint8, got "
                         f"{o.shape} {o.dtype}")
    self._run(qpos, target, out, None, progress)
    return tuple(out)

  def render_to_npy(self, qpos: np.ndarray, target: np.ndarray, paths: Sequence[str | os.PathLike],
                    progress: Callable[[int], None] | None = None) -> None:
    """Render into existing ``.npy`` files of shape ``(B, S, S, 3)`` uint8, one per camera.

    The workers write their frames straight into the files (the dataset path: nothing
    is copied through this process). Create the files first, e.g. with
    ``np.lib.format.open_memmap(path, "w+", np.uint8, shape)``.
    """
    qpos, target = self._check_states(qpos, target)
    b = qpos.shape[0]
    files = []
    for path, s in zip(paths, self.sizes):
      arr = np.load(path, mmap_mode="r")
      if arr.shape != (b, s, s, 3) or arr.dtype != np.uint8 or not arr.flags.c_contiguous:
        raise ValueError(f"BatchRenderer.render_to_npy: {path} must hold a C-order ({b}, {s}, {s}, 3) "
                         f"uint8 array, has {arr.shape} {arr.dtype}")
      files.append((str(Path(path).absolute()), int(arr.offset)))
      del arr
    self._run(qpos, target, None, files, progress)

  def _run(self, qpos, target, out, files, progress) -> None:
    if qpos.shape[0] == 0:
      return
    try:
      self._render_chunks(qpos, target, out, files, progress)
    except BaseException:
      self.close()  # workers may still hold chunks of this call: never reuse the pool
      raise

  def _render_chunks(self, qpos: np.ndarray, target: np.ndarray, out: Sequence[np.ndarray] | None,
                     files: list[tuple[str, int]] | None,
                     progress: Callable[[int], None] | None) -> None:
    b = qpos.shape[0]
    per = min(self.capacity, math.ceil(b / self.num_workers))
    chunks = [(s, min(s + per, b)) for s in range(0, b, per)]
    idle = list(range(self.num_workers))
    busy: dict[int, tuple[int, int]] = {}
    nxt = 0
    while nxt < len(chunks) or busy:
      while idle and nxt < len(chunks):
        i, (s, e) = idle.pop(), chunks[nxt]
        nxt += 1
        self._send(i, ("render", qpos[s:e], target[s:e], files, s), f"rendering frames {s}:{e}")
        busy[i] = (s, e)
      by_conn = {id(self._conns[i]): i for i in busy}
      ready = connection.wait([self._conns[i] for i in busy], timeout=self.timeout_s)
      if not ready:
        raise TimeoutError(f"BatchRenderer.render: no worker finished within {self.timeout_s:.0f}s")
      for c in ready:
        i = by_conn[id(c)]
        s, e = busy.pop(i)
        msg = self._recv(i, self.timeout_s, f"rendering frames {s}:{e}")
        if msg[0] != "done":
          raise RuntimeError(f"render worker {i} failed on frames {s}:{e}:\n{msg[1]}")
        if out is not None:
          for o, v in zip(out, self._views[i]):
            o[s:e] = v[:e - s]
        idle.append(i)
        if progress is not None:
          progress(e - s)
