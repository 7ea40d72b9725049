"""bench/bench_norm_grads.py: the ones-vector parameter gradients equal JAX's own."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from bench_scripts import load_bench

bench = load_bench("bench_norm_grads")
SMALL = ["--batch", "2", "--tokens", "5", "--width", "16", "--blocks", "2", "--steps", "1"]


def test_ones_dot_gradients_match_autodiff_in_fp32(tmp_path):
  out = tmp_path / "norm.json"
  result = bench.main(SMALL + ["--dtype", "fp32", "--out", str(out)])
  rows = {r["variant"]: r for r in result["rows"]}
  assert set(rows) == {"autodiff", "ones_dot"}
  assert rows["autodiff"]["max_rel_grad_diff_vs_first"] == 0.0
  assert rows["ones_dot"]["max_rel_grad_diff_vs_first"] < 1e-5
  assert all(r["ms_per_step"] > 0 and r["transpose_fusions"] >= 0 for r in rows.values())
  assert json.loads(out.read_text())["config"]["width"] == 16


def test_every_parameter_gets_a_gradient_from_both_variants():
  cfg = bench.BenchNormGradsConfig(batch=2, tokens=3, width=8, blocks=2)
  params = bench.init_params(cfg)
  x = jax.random.normal(jax.random.PRNGKey(3), (2, 3, 8))
  probe = jax.random.normal(jax.random.PRNGKey(4), x.shape)
  grads = {v: jax.grad(bench.loss_fn, argnums=(1, 2))(v, params, x, probe, jnp.float32)
           for v in bench.VARIANTS}
  (ours, ours_x), (ref, ref_x) = grads["ones_dot"], grads["autodiff"]
  np.testing.assert_allclose(ours_x, ref_x, rtol=1e-5, atol=1e-6)
  for block, ref_block in zip(ours, ref):
    assert set(block) == {"scale", "bias", "kernel", "dense_bias"}
    for k in block:
      assert float(jnp.abs(ref_block[k]).max()) > 1e-4  # none is trivially zero
      np.testing.assert_allclose(block[k], ref_block[k], rtol=1e-5, atol=1e-5)


def test_unknown_variant_is_a_clear_error():
  with pytest.raises(SystemExit, match="--variants"):
    bench.main(SMALL + ["--variants", "autodiff,apex"])
