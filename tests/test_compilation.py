"""CompileTimes sees each XLA compile by function name, and a warm persistent cache's hits."""

import contextlib
import subprocess
import sys
import textwrap
import threading

import jax
import jax.numpy as jnp
import pytest

from mjx_octo.compilation import CompileTimes


def test_compile_times_name_each_program_and_stop_on_exit():
  def reach_cost(x):
    return jnp.sin(x) @ jnp.cos(x).T

  x, x2 = jnp.ones((8, 8)), jnp.zeros((8, 8))  # their own small programs, outside
  with CompileTimes() as ct:
    jax.jit(reach_cost)(x).block_until_ready()
    jax.jit(reach_cost)(x2).block_until_ready()  # same shapes: no second compile
  assert ct.programs == 1
  assert list(ct.seconds["compile"]) == ["jit(reach_cost)"]
  assert ct.total("compile") > 0 and ct.total("trace") > 0
  assert ct.top(1)[0][0] == "jit(reach_cost)"
  assert "in 1 programs (jit(reach_cost) " in ct.line()
  summary = ct.summary()
  assert summary["programs_compiled"] == 1
  assert set(summary["compile_s_by_function"]) == {"jit(reach_cost)"}
  assert summary["programs_by_function"] == {"jit(reach_cost)": 1}

  jax.jit(lambda y: y * 3.0)(x).block_until_ready()  # after exit: not counted
  assert ct.programs == 1


def test_mark_splits_a_run_into_phases():
  x = jnp.ones((4,))
  with CompileTimes() as ct:
    jax.jit(lambda y: jnp.exp(y))(x).block_until_ready()
    first = ct.mark(step=1)
    assert ct.mark(step=2)["compile_s"] == 0.0  # nothing compiled in between
    jax.jit(lambda y: jnp.log1p(y))(x).block_until_ready()
    third = ct.mark(step=3)
  assert first["step"] == 1 and first["compile_s"] > 0 and first["trace_s"] > 0
  assert third["compile_s"] > 0 and third["lower_s"] > 0
  assert first["compile_s"] + third["compile_s"] == pytest.approx(ct.total("compile"))
  assert [m["step"] for m in ct.summary()["phases"]] == [1, 2, 3]


PROBE = textwrap.dedent("""
    import sys, jax, jax.numpy as jnp
    from mjx_octo.compilation import CompileTimes, enable_compile_cache
    enable_compile_cache(sys.argv[1])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    def unrolled(x):
      for i in range(300):
        x = jnp.tanh(x * 1.01 + i)
      return x
    x = jnp.ones((64,))
    with CompileTimes() as ct:
      jax.jit(unrolled)(x).block_until_ready()
    print(ct.programs, ct.cache_hits)
""")


def test_second_launch_hits_the_persistent_cache(tmp_path):
  run = lambda: subprocess.run([sys.executable, "-c", PROBE, str(tmp_path / "xla")],
                               capture_output=True, text=True, check=True).stdout.split()
  assert run() == ["1", "0"]  # cold: compiled and written
  assert any(p.name.startswith("jit_unrolled") for p in (tmp_path / "xla").iterdir())
  assert run() == ["1", "1"]  # warm: the same program, read back


# A fresh process that can compile one small program of n steps, long enough to be cached.
CACHE_PROBE = textwrap.dedent("""
    import os, sys, jax, jax.numpy as jnp
    from pathlib import Path
    from mjx_octo.compilation import enable_compile_cache
    def unrolled(x, n):
      for i in range(n):
        x = jnp.tanh(x * 1.01 + i)
      return x
    x = jnp.ones((64,))
""")

SWITCH = CACHE_PROBE + textwrap.dedent("""
    for d, n in ((sys.argv[1], 200), (sys.argv[2], 201)):
      enable_compile_cache(d)
      jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
      jax.jit(unrolled, static_argnums=1)(x, n).block_until_ready()
    print(*[len([p for p in Path(d).iterdir() if p.name.startswith("jit_unrolled")])
            for d in sys.argv[1:]])
""")


def test_a_second_cache_dir_in_one_process_takes_effect(tmp_path):
  """JAX binds its disk cache once; a run after another (sac, then octo_ft) must not
  keep writing into the first run's directory."""
  a, b = tmp_path / "a", tmp_path / "b"
  out = subprocess.run([sys.executable, "-c", SWITCH, str(a), str(b)], capture_output=True,
                       text=True, check=True).stdout.split()
  assert out == ["1", "1"]


OFF = CACHE_PROBE + textwrap.dedent("""
    os.chdir(sys.argv[2])
    for word, n in ((sys.argv[1], 200), ("none", 201), ("OFF", 202), (None, 203)):
      got = enable_compile_cache(word)
      jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
      jax.jit(unrolled, static_argnums=1)(x, n).block_until_ready()
      print(got is None, jax.config.jax_compilation_cache_dir is None)
    print(len([p for p in Path(sys.argv[1]).iterdir() if p.name.startswith("jit_unrolled")]),
          sorted(p.name for p in Path(sys.argv[2]).iterdir()))
""")


def test_an_off_word_turns_the_cache_off_even_after_a_directory(tmp_path):
  """`--compile-cache none` once made a cache directory named "none" in the working dir."""
  cwd = tmp_path / "cwd"
  cwd.mkdir()
  out = subprocess.run([sys.executable, "-c", OFF, str(tmp_path / "a"), str(cwd)],
                       capture_output=True, text=True, check=True).stdout.splitlines()
  assert out == ["False False", "True True", "True True", "True True", "1 []"]


def test_cache_entries_appear_whole_under_their_final_name(tmp_path, monkeypatch):
  """Another process reading the same cache dir (the suite's second worker, a parallel eval)
  sees an entry whole or not at all, and a failed write leaves nothing behind."""
  import os
  from pathlib import Path

  from jax._src import lru_cache

  from mjx_octo.compilation import enable_compile_cache
  enable_compile_cache(str(tmp_path / "session"))  # patches JAX's cache class, as any run does
  cache = lru_cache.LRUCache(str(tmp_path / "shared"), max_size=-1)
  value = bytes(range(256)) * 4096
  seen, real_replace = [], os.replace

  def watch(src, dst):
    seen.append((Path(dst).exists(), Path(src).read_bytes() == value))
    real_replace(src, dst)

  monkeypatch.setattr(os, "replace", watch)
  cache.put("entry", value)
  cache.put("entry", b"a later, different value")  # an entry once written is kept
  assert seen == [(False, True)]
  assert cache.get("entry") == value
  assert [p.name for p in (tmp_path / "shared").iterdir()] == ["entry-cache"]

  def fail(self, data):
    raise OSError("disk full")

  monkeypatch.setattr(Path, "write_bytes", fail)
  with pytest.raises(OSError, match="disk full"):
    cache.put("other", value)
  assert [p.name for p in (tmp_path / "shared").iterdir()] == ["entry-cache"]


# ---- threefry's GPU kernel for run-once programs (the model init) ----------------------------

def _cuda_hlo(fn, *args) -> str:
  """``fn`` lowered for CUDA, which needs no GPU: the lowering rule is what the flag picks."""
  return jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",)).as_text()


def test_threefry_gpu_kernel_changes_the_cuda_lowering_inside_only():
  from mjx_octo.compilation import THREEFRY_KERNEL_TARGET, threefry_gpu_kernel

  def draw(k):
    return jax.random.normal(k, (257, 3))

  key = jax.random.PRNGKey(3)
  assert THREEFRY_KERNEL_TARGET not in _cuda_hlo(draw, key)
  with threefry_gpu_kernel():
    assert THREEFRY_KERNEL_TARGET in _cuda_hlo(draw, key)
    with threefry_gpu_kernel(False):  # False asks for nothing: the outer setting stays
      assert THREEFRY_KERNEL_TARGET in _cuda_hlo(draw, key)
  assert THREEFRY_KERNEL_TARGET not in _cuda_hlo(draw, key)
  with pytest.raises(RuntimeError, match="boom"):
    with threefry_gpu_kernel():
      raise RuntimeError("boom")
  assert THREEFRY_KERNEL_TARGET not in _cuda_hlo(draw, key)  # restored on an error too
  seen = []  # thread-local: another thread lowering meanwhile keeps the default
  with threefry_gpu_kernel():
    t = threading.Thread(target=lambda: seen.append(_cuda_hlo(draw, key)))
    t.start()
    t.join()
  assert THREEFRY_KERNEL_TARGET not in seen[0]


def test_model_init_asks_for_the_kernel_on_gpu_only(monkeypatch, caplog):
  """from_config's choice, with the compile stubbed (the lowering is real; no GPU is needed)."""
  import logging

  from mjx_octo.octo import OctoModel
  from mjx_octo.octo import octo_model

  cfg, batch = _micro_octo()
  shapes = OctoModel.abstract_params(cfg, batch)
  fake_params = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
  monkeypatch.setattr(octo_model, "_compile_once",
                      lambda lowered: (lambda rng: {"params": fake_params}))
  asked = []
  real_ctx = octo_model.threefry_gpu_kernel

  @contextlib.contextmanager
  def spy(enabled=True):
    asked.append(enabled)
    with real_ctx(enabled):
      yield

  monkeypatch.setattr(octo_model, "threefry_gpu_kernel", spy)

  def build():
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="mjx_octo.octo.octo_model"):
      OctoModel.from_config(cfg, batch)
    return asked.pop(), caplog.text

  enabled, text = build()  # this CPU: never
  assert enabled is False and "(threefry: cpu default lowering)" in text
  monkeypatch.setattr(octo_model.jax, "default_backend", lambda: "gpu")
  monkeypatch.setattr(octo_model, "_kernel_works", {"gpu": True})  # as if the probe ran
  enabled, text = build()
  assert enabled is True and "(threefry: GPU kernel)" in text
  for off in ("0", "false", " Off "):
    monkeypatch.setenv(octo_model.INIT_RNG_KERNEL_ENV, off)
    assert build()[0] is False
  monkeypatch.delenv(octo_model.INIT_RNG_KERNEL_ENV)
  monkeypatch.setattr(octo_model, "_kernel_works", {"gpu": False})  # the probe failed
  assert build()[0] is False


def test_kernel_probe_failure_warns_once_and_falls_back(monkeypatch, caplog):
  import logging

  from mjx_octo.octo import octo_model

  monkeypatch.setattr(octo_model.jax, "default_backend", lambda: "gpu")
  monkeypatch.setattr(octo_model, "_kernel_works", {})
  calls = []

  def no_kernel(enabled=True):
    calls.append(enabled)
    raise RuntimeError("No registered implementation for FFI custom call cu_threefry2x32_ffi")

  monkeypatch.setattr(octo_model, "threefry_gpu_kernel", no_kernel)
  with caplog.at_level(logging.WARNING, logger="mjx_octo.octo.octo_model"):
    assert octo_model.init_rng_kernel() is False
    assert octo_model.init_rng_kernel() is False  # remembered: no second probe
  assert calls == [True]
  assert caplog.text.count("did not compile or run here (RuntimeError: No registered") == 1
  monkeypatch.setattr(octo_model, "threefry_gpu_kernel",
                      lambda enabled=True: contextlib.nullcontext())
  monkeypatch.setattr(octo_model, "_kernel_works", {})
  assert octo_model.init_rng_kernel() is True  # a probe that compiles and runs


def _micro_octo():
  """octo_cpu cut to 1 layer of width 32 (its cameras and T5), with its example batch."""
  from mjx_octo.octo import load_config, make_example_batch
  from test_finetune_data import shrink_octo

  cfg = shrink_octo(load_config("octo_cpu"))
  return cfg, make_example_batch(cfg, window_size=2)
