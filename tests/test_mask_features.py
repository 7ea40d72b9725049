"""bench/mask_features.py, the attention mask as extra query/key features, is the same attention
as the masked one: its rectangles cover exactly the forbidden pairs, and its attention gives the
masked einsum's outputs and gradients, a padded camera and a missing task included."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from bench_scripts import load_bench

from mjx_octo.octo.components.block_transformer import rule_mask
from mjx_octo.octo.octo_module import OBS_RULES, TASK_RULES

mf = load_bench("mask_features")
MAX_FEATURES, feature_attention = mf.MAX_FEATURES, mf.feature_attention
mask_features, mask_rectangles = mf.mask_features, mf.mask_rectangles


def octo_rules(window: int) -> np.ndarray:
  prefix = [("task_language", 3, TASK_RULES)]
  steps = [("obs_primary", 4, OBS_RULES), ("obs_wrist", 2, OBS_RULES),
           ("obs_task_language", 3, OBS_RULES),
           ("readout_action", 1, {**OBS_RULES, "readout_action": "CAUSAL"})]
  return rule_mask(prefix, steps, window)


@pytest.mark.parametrize("rules", [octo_rules(2), octo_rules(3),
                                   np.random.default_rng(0).random((12, 12)) < 0.6,
                                   np.ones((5, 5), bool)])
def test_rectangles_cover_exactly_the_forbidden_pairs(rules):
  queries, keys = mask_rectangles(rules)
  assert set(np.unique(queries)) <= {0.0, 1.0} and set(np.unique(keys)) <= {0.0, 1.0}
  covered = queries @ keys.T
  np.testing.assert_array_equal(covered > 0, ~rules)
  assert queries.sum(axis=1).max(initial=0) <= 1  # each query row in one rectangle at most


def test_octo_mask_needs_few_features():
  assert mask_rectangles(octo_rules(2))[0].shape[1] == 4  # prefix, two steps, the first readout


def test_a_head_too_wide_for_cudnn_is_an_error_naming_the_impl():
  rules = np.tril(np.ones((30, 30), bool))  # 29 forbidding rows: 64 + 29 + 1 pads to 96, fits
  feats = mask_features(rules, jnp.ones((1, 30), bool), 1)
  q = jnp.zeros((1, 30, 1, 120))  # 120 + 30 pads to 152
  with pytest.raises(ValueError, match="under cudnn.*above cuDNN's 128"):
    feature_attention(q, q, q, feats, "cudnn")


def test_too_many_distinct_rows_is_an_error_naming_the_limit():
  rules = np.tril(np.ones((MAX_FEATURES + 3,) * 2, bool))  # every causal row differs
  with pytest.raises(ValueError, match=f"at most {MAX_FEATURES}"):
    mask_rectangles(rules)


def _masked_einsum(q, k, v, mask):
  logits = jnp.einsum("bqhd,bkhd->bhqk", q / np.sqrt(q.shape[-1]), k)
  logits = jnp.where(mask, logits, jnp.finfo(jnp.float32).min)
  return jnp.einsum("bhqk,bkhd->bqhd", jax.nn.softmax(logits, axis=-1), v)


def test_feature_attention_equals_the_masked_attention_with_its_gradients():
  rules = octo_rules(2)
  n = rules.shape[0]
  rng = np.random.default_rng(1)
  keys = np.ones((3, n), bool)
  keys[0, 3:9] = False  # the first step's cameras padded out, as at an episode's start
  keys[1, :3] = False  # no instruction: the task prefix's rows have no key left
  keys[2, rng.choice(np.arange(3, n), 5, replace=False)] = False
  qkv = [jnp.asarray(rng.standard_normal((3, n, 2, 8)), jnp.float32) for _ in range(3)]
  probe = jnp.asarray(rng.standard_normal((3, n, 2, 8)), jnp.float32)
  mask = jnp.logical_and(jnp.asarray(rules)[None, None], jnp.asarray(keys)[:, None, None, :])
  feats = mask_features(rules, jnp.asarray(keys), 3)

  def loss(fn, qkv):
    return jnp.sum(fn(*qkv) * probe)

  ours = jax.jit(jax.value_and_grad(lambda t: loss(
      lambda q, k, v: feature_attention(q, k, v, feats, "xla"), t)))(qkv)
  ref = jax.jit(jax.value_and_grad(
      lambda t: loss(lambda q, k, v: _masked_einsum(q, k, v, mask), t)))(qkv)
  np.testing.assert_allclose(ours[0], ref[0], rtol=1e-5)
  out = feature_attention(*qkv, feats, "xla")
  np.testing.assert_allclose(out, _masked_einsum(*qkv, mask), rtol=1e-5, atol=1e-6)  # every row
  np.testing.assert_allclose(out[1, :3], jnp.broadcast_to(qkv[2][1].mean(0), (3, 2, 8)),
                             rtol=1e-5, atol=1e-6)  # the keyless rows: v's mean, as flax gives
  for a, b in zip(ours[1], ref[1]):
    assert float(jnp.abs(b).max()) > 1e-3
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
