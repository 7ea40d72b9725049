"""CompileTimes sees each XLA compile by function name, and a warm persistent cache's hits."""

import subprocess
import sys
import textwrap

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


def test_since_mark_splits_a_run_into_phases():
  x = jnp.ones((4,))
  with CompileTimes() as ct:
    jax.jit(lambda y: jnp.exp(y))(x).block_until_ready()
    first = ct.since_mark()
    assert ct.since_mark() == 0.0  # nothing compiled in between
    jax.jit(lambda y: jnp.log1p(y))(x).block_until_ready()
    second = ct.since_mark()
  assert first > 0 and second > 0
  assert first + second == pytest.approx(ct.total("compile"))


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
