"""CompileTimes sees each XLA compile by function name, and a warm persistent cache's hits."""

import subprocess
import sys
import textwrap

import chex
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


SWITCH = textwrap.dedent("""
    import sys, jax, jax.numpy as jnp
    from pathlib import Path
    from mjx_octo.compilation import enable_compile_cache
    def unrolled(x, n):
      for i in range(n):
        x = jnp.tanh(x * 1.01 + i)
      return x
    x = jnp.ones((64,))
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


# ---- threefry's GPU kernel for run-once programs (the model init) ----------------------------

def test_threefry_gpu_kernel_flag_is_scoped_and_keeps_the_bits():
  from mjx_octo.compilation import THREEFRY_KERNEL_FLAG, threefry_gpu_kernel

  before = getattr(jax.config, THREEFRY_KERNEL_FLAG)
  draw = lambda k: jax.random.normal(k, (257, 3))  # noqa: E731
  with threefry_gpu_kernel():
    assert getattr(jax.config, THREEFRY_KERNEL_FLAG) is True
    inside = jax.jit(draw)(jax.random.PRNGKey(3))
  assert getattr(jax.config, THREEFRY_KERNEL_FLAG) == before
  with pytest.raises(RuntimeError, match="boom"):
    with threefry_gpu_kernel():
      raise RuntimeError("boom")
  assert getattr(jax.config, THREEFRY_KERNEL_FLAG) == before  # restored on an error too
  with threefry_gpu_kernel(False):
    assert getattr(jax.config, THREEFRY_KERNEL_FLAG) is False
  chex.assert_trees_all_equal(inside, jax.jit(draw)(jax.random.PRNGKey(3)))


def _micro_octo():
  """octo_cpu cut to 1 layer of width 32 (its cameras and T5): a second's compile, not 25."""
  from mjx_octo.octo import load_config, make_example_batch

  cfg = load_config("octo_cpu")
  m = cfg["model"]
  m["token_embedding_size"] = 32
  m["transformer_kwargs"].update(num_layers=1, mlp_dim=64, num_attention_heads=2)
  for tok in m["observation_tokenizers"].values():
    tok["kwargs"]["encoder"]["kwargs"] = {"features": [32, 32, 32, 32], "num_features": 32}
  m["heads"]["action"]["kwargs"]["hidden_dim"] = 32
  return cfg, make_example_batch(cfg, window_size=2)


def test_model_init_same_params_with_either_lowering_and_falls_back(monkeypatch, caplog):
  import logging

  from mjx_octo.octo import OctoModel
  from mjx_octo.octo import octo_model

  cfg, batch = _micro_octo()
  logger = "mjx_octo.octo.octo_model"
  monkeypatch.setenv(octo_model.INIT_RNG_KERNEL_ENV, "0")
  with caplog.at_level(logging.INFO, logger=logger):
    default = OctoModel.from_config(cfg, batch).params
  assert "(threefry default lowering)" in caplog.text
  monkeypatch.delenv(octo_model.INIT_RNG_KERNEL_ENV)
  caplog.clear()
  with caplog.at_level(logging.INFO, logger=logger):
    kernel = OctoModel.from_config(cfg, batch).params
  assert "(threefry kernel)" in caplog.text
  chex.assert_trees_all_equal(kernel, default)

  # a jaxlib whose GPU plugin lacks the kernel fails to compile it: warn, then the default
  real, calls = octo_model._compile_once, []

  def fail_first(lowered):
    calls.append(1)
    if len(calls) == 1:
      raise RuntimeError("No registered implementation for FFI custom call cu_threefry2x32_ffi")
    return real(lowered)

  monkeypatch.setattr(octo_model, "_compile_once", fail_first)
  caplog.clear()
  with caplog.at_level(logging.INFO, logger=logger):
    fallback = OctoModel.from_config(cfg, batch).params
  assert len(calls) == 2
  assert "GPU threefry kernel failed (RuntimeError: No registered implementation" in caplog.text
  assert "(threefry default lowering)" in caplog.text
  chex.assert_trees_all_equal(fallback, default)
  monkeypatch.setenv(octo_model.INIT_RNG_KERNEL_ENV, "0")  # asked for the default: no retry
  calls.clear()
  with pytest.raises(RuntimeError, match="No registered implementation"):
    OctoModel.from_config(cfg, batch)
  assert len(calls) == 1
