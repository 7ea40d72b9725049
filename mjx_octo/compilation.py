"""XLA compile time: where a launch's seconds go, and a persistent cache to skip them.

On the GPU a short run is compile-bound: most of the SAC teacher's ~60 s to success is
launch, compiles and evals (docs/TEACHER.md). So the entry points report compile seconds
per phase of a run and can keep compiled programs on disk for the next launch.
"""

from __future__ import annotations

import collections
import contextlib
import os
import threading
from pathlib import Path
from typing import Any

import jax
import jax.monitoring

from mjx_octo.compat import OFF_WORDS
from mjx_octo.config import ConfigError

# JAX's own event names (jax._src.dispatch); backend compile is the XLA part, the
# other two are tracing to a jaxpr and lowering it to StableHLO.
BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"
LOWER_EVENT = "/jax/core/compile/jaxpr_to_mlir_module_duration"
CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
_PHASES = {BACKEND_COMPILE_EVENT: "compile", TRACE_EVENT: "trace", LOWER_EVENT: "lower"}


# XLA's options for the programs that only sample (no backward pass), by $MJX_OCTO_SAMPLE_GEMM.
# With Triton's GEMMs off and cuBLASLt on, XLA folds the MLP's bias and GELU into the GEMMs'
# epilogues; on an H100 (2026-12-24, docs/BENCHMARKS.md, the MFU row) that cut two MLP blocks'
# forward pass by 24% and, set process-wide, gave octo-base's b256 sampling 12% more samples/s,
# while the train step, whose GEMMs keep their pre-activations for the backward pass, was
# unchanged. So the options go to the sampling programs' own compiles, never the train step's.
# Given that way on an H200 (sample_gemm_ab, 2026-12-24) they gave b256 sampling 11.7% more
# samples/s and b1 latency no change, so they are the GPU's default; "default" is XLA's own.
SAMPLE_GEMM_ENV = "MJX_OCTO_SAMPLE_GEMM"
SAMPLE_GEMM_OPTIONS: dict[str, dict[str, Any]] = {
    "default": {},
    "cublaslt": {"xla_gpu_enable_triton_gemm": False, "xla_gpu_enable_cublaslt": True},
}
GPU_SAMPLE_GEMM = "cublaslt"  # the set where $MJX_OCTO_SAMPLE_GEMM is unset and JAX runs on a GPU


def sample_gemm_asked() -> str | None:
  """$MJX_OCTO_SAMPLE_GEMM, checked; None where unset. Starts no JAX backend, so a launcher can
  check it before ``jax.distributed.initialize``, which must come first."""
  name = os.environ.get(SAMPLE_GEMM_ENV, "").strip()
  if name and name not in SAMPLE_GEMM_OPTIONS:
    raise ConfigError(f"${SAMPLE_GEMM_ENV}={name!r}: expected one of "
                     f"{sorted(SAMPLE_GEMM_OPTIONS)}")
  return name or None


def sample_gemm() -> str:
  """The sampling programs' GEMM option set: $MJX_OCTO_SAMPLE_GEMM; where unset,
  ``GPU_SAMPLE_GEMM`` on a GPU and "default" (XLA's own options) elsewhere."""
  return sample_gemm_asked() or (GPU_SAMPLE_GEMM if jax.default_backend() == "gpu" else "default")


def gemm_compiler_options(name: str) -> dict[str, Any] | None:
  """``jax.jit(..., compiler_options=)`` for the option set ``name`` (None: XLA's defaults). The
  CPU compiler accepts the GPU options and ignores them."""
  return dict(SAMPLE_GEMM_OPTIONS[name]) or None


THREEFRY_KERNEL_TARGET = "threefry2x32_ffi"  # the kernel's custom-call name, after a platform prefix


def threefry_gpu_kernel(enabled: bool = True) -> contextlib.AbstractContextManager:
  """Programs lowered inside, in this thread, lower jax.random's threefry for GPU to JAX's own
  kernel, one call per draw, instead of the default unrolled integer code: the same bits (the
  kernel was JAX's default GPU lowering until 0.4.27), far less HLO to compile.

  Meant for run-once programs that draw many arrays, such as a model's init. CPU lowering is the
  same either way. JAX keeps the flag (``jax_threefry_gpu_kernel_lowering``) as a thread-local
  config state with no public context manager; where a JAX lacks it, or with ``enabled``
  False, this leaves JAX's setting as it is.
  """
  from jax._src import config as jax_config  # the state behind jax.config, in 0.10 and 0.11

  state = getattr(jax_config, "threefry_gpu_kernel_lowering", None)
  if state is None or not enabled:
    return contextlib.nullcontext()
  return state(True)


def _atomic_cache_writes() -> None:
  """Make JAX's disk cache write each entry to a temp name and rename it into place.

  JAX writes an entry straight to its final name and reads any name that exists, so a second
  process sharing the directory (two eval sweeps, or the test suite's workers) could read a
  half-written program; JAX then warns and compiles again at best. With eviction on
  (``jax_compilation_cache_max_size``) JAX holds a file lock of its own, so that path is left
  as it is, as is a JAX whose cache class lacks the attributes this relies on.
  """
  try:
    from jax._src import lru_cache
  except ImportError:
    return
  cls = getattr(lru_cache, "LRUCache", None)
  suffix = getattr(lru_cache, "_CACHE_SUFFIX", None)
  if cls is None or suffix is None or getattr(cls.put, "atomic_rename", False):
    return
  jax_put = cls.put

  def put(self, key: str, value: bytes) -> None:
    where = os.fspath(getattr(self, "path", ""))
    if getattr(self, "eviction_enabled", True) or not key or not where or "://" in where:
      return jax_put(self, key, value)  # JAX's own locking, or a remote store such as gs://
    final = Path(where) / f"{key}{suffix}"
    if final.exists():
      return
    tmp = final.with_name(f".{final.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
      tmp.write_bytes(value)
      os.replace(tmp, final)
    finally:
      tmp.unlink(missing_ok=True)

  put.atomic_rename = True
  cls.put = put


CACHE_OFF = ("none", "", *OFF_WORDS)  # --compile-cache values that mean no cache


def enable_compile_cache(path: str | None) -> Path | None:
  """Persistent XLA cache: a rerun (or a resume) skips the compiles it has seen.

  Only programs that took at least 1 s to compile are written. JAX binds its disk cache at
  the first compile after a directory is set, so a new directory also resets that binding;
  otherwise a second run in the same process would keep writing to the first directory.
  None or a word of ``CACHE_OFF`` (``--compile-cache none``, as users type it, not a directory
  named "none") turns the cache off, also where an earlier stage of the process turned it on.
  """
  if path is None or path.strip().lower() in CACHE_OFF:
    if jax.config.jax_compilation_cache_dir is not None:
      jax.config.update("jax_compilation_cache_dir", None)
      from jax.experimental.compilation_cache import compilation_cache
      compilation_cache.reset_cache()
    return None
  cache = Path(path).expanduser()
  _atomic_cache_writes()
  if jax.config.jax_compilation_cache_dir != str(cache):
    jax.config.update("jax_compilation_cache_dir", str(cache))
    from jax.experimental.compilation_cache import compilation_cache
    compilation_cache.reset_cache()
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  return cache


class CompileTimes:
  """Seconds JAX spends tracing, lowering and XLA-compiling, per function name.

  Use as a context manager around the code to measure; listeners are removed on exit.
  A persistent-cache hit still counts as a program, its "compile" seconds being the
  read back; ``cache_hits`` says how many were. (JAX's own compile-time-saved figure
  is not used: on CPU it comes out negative.) ``mark`` splits a run into phases, needed
  because pmap'd programs (brax's prefill and training epoch) all report one name,
  ``jit(_fun)``, on JAX 0.10+.
  """

  def __init__(self) -> None:
    self._lock = threading.Lock()  # JAX may compile on any thread
    self.seconds: dict[str, collections.Counter] = {p: collections.Counter() for p in
                                                    _PHASES.values()}
    self.programs = 0
    self.programs_by_function: collections.Counter = collections.Counter()
    self.cache_hits = 0
    self.marks: list[dict[str, Any]] = []
    self._at_mark = {p: 0.0 for p in _PHASES.values()}

  def _count(self, event: str, **kwargs: Any) -> None:
    if event == CACHE_HIT_EVENT:
      with self._lock:
        self.cache_hits += 1

  def _listen(self, event: str, duration: float, **kwargs: Any) -> None:
    phase = _PHASES.get(event)
    if phase is None:
      return
    name = str(kwargs.get("fun_name", "?"))
    with self._lock:
      self.seconds[phase][name] += float(duration)
      if phase == "compile":
        self.programs += 1
        self.programs_by_function[name] += 1

  def __enter__(self) -> "CompileTimes":
    jax.monitoring.register_event_duration_secs_listener(self._listen)
    jax.monitoring.register_event_listener(self._count)
    return self

  def __exit__(self, *exc: Any) -> None:
    jax.monitoring.unregister_event_duration_listener(self._listen)
    jax.monitoring.unregister_event_listener(self._count)

  def total(self, phase: str = "compile") -> float:
    with self._lock:
      return float(sum(self.seconds[phase].values()))

  def mark(self, **labels: Any) -> dict[str, Any]:
    """Close a phase: its compile, trace and lower seconds since the last mark, with labels."""
    now = {p: self.total(p) for p in _PHASES.values()}
    record = {**labels, **{f"{p}_s": now[p] - self._at_mark[p] for p in now}}
    self._at_mark = now
    self.marks.append(record)
    return record

  def top(self, n: int = 4) -> list[tuple[str, float]]:
    """The n functions with the most XLA compile seconds, largest first."""
    with self._lock:
      return [(k, float(v)) for k, v in self.seconds["compile"].most_common(n)]

  def summary(self) -> dict[str, Any]:
    with self._lock:
      by_function = dict(sorted(((k, round(float(v), 3)) for k, v in
                                 self.seconds["compile"].items()), key=lambda kv: -kv[1]))
      programs_by_function = dict(self.programs_by_function.most_common())
    return {"backend_compile_s": self.total("compile"), "trace_s": self.total("trace"),
            "lower_s": self.total("lower"), "programs_compiled": self.programs,
            "cache_hits": self.cache_hits, "compile_s_by_function": by_function,
            "programs_by_function": programs_by_function,
            "phases": list(self.marks)}

  def line(self) -> str:
    """One log line, 'XLA compile <s> s in <n> programs (<largest by name>); trace <s> s, lower <s> s'."""
    top = ", ".join(f"{k} {v:.1f}" for k, v in self.top())
    hits = f", {self.cache_hits} read from the cache" if self.cache_hits else ""
    return (f"XLA compile {self.total('compile'):.1f} s in {self.programs} programs{hits} "
            f"({top}); trace {self.total('trace'):.1f} s, lower {self.total('lower'):.1f} s")
