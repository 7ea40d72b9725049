"""Octo's attention mask as extra query/key features, so cuDNN can run its unmasked kernel.

Handed the (B, 1, N, N) mask, cuDNN flash attention adds it as a bias; on an H200 (2026-12-25,
bench/bench_attn_mask.py) one layer took 8.62 ms that way and 5.55 ms with no mask. A mask is an
additive bias of 0 or -inf, and a bias that is a sum of a few outer products is exactly a few more
head dimensions: for every set of query rows with the same forbidden keys, one feature that is 1
on those queries and -LARGE on those keys, and one more for each example's padded keys (1 on
every query, -LARGE on its padded keys). Allowed pairs get exactly 0 from the features and
forbidden ones -LARGE * scale (-2048 at head width 64) or twice that, which softmax turns into
exactly 0 in fp32 unless a row's own logits spread by ~2000, far beyond a LayerNorm'd
transformer's, so the attention equals the masked one. q, k and v are padded to a head width
that is a multiple of 8 (zeros in v); the output and the gradients drop the padding.

A query row whose every key is masked (the task prefix when an example has no instruction) gets
uniform weights over all keys under the masked call (every logit at the float32 minimum); here
such rows are found from the features and the key mask and given the mean of v, as there.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

LARGE = 16384.0  # exact in bf16; times 1/sqrt(64) it is -2048 in the logits, exp() of which is 0
MAX_FEATURES = 32
CUDNN_MAX_HEAD_DIM = 128


def mask_rectangles(rules: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(N, R) query and key indicators whose products cover exactly the False pairs of ``rules``.

  One column per distinct query row that forbids something: the rows with that pattern, and the
  keys it forbids.
  """
  rules = np.asarray(rules, bool)
  patterns, inverse = np.unique(rules, axis=0, return_inverse=True)
  inverse = np.asarray(inverse).reshape(-1)
  cols = [c for c in range(patterns.shape[0]) if not patterns[c].all()]
  if len(cols) > MAX_FEATURES:
    raise ValueError(f"mask features: the rule mask has {len(cols)} distinct query rows with "
                     f"forbidden keys (at most {MAX_FEATURES})")
  queries = np.stack([inverse == c for c in cols], axis=1) if cols else np.zeros((len(rules), 0))
  keys = np.stack([~patterns[c] for c in cols], axis=1) if cols else np.zeros((len(rules), 0))
  return queries.astype(np.float32), keys.astype(np.float32)


def feature_attention(q: jax.Array, k: jax.Array, v: jax.Array, query_feats: jax.Array,
                      key_feats: jax.Array, key_mask: Optional[jax.Array], implementation: str,
                      multiple: int = 8) -> jax.Array:
  """Self-attention of (B, N, H, hd) q, k, v under the rule mask that ``mask_rectangles`` made
  ``query_feats`` and ``key_feats`` (N, R) from, AND ``key_mask`` (B, N)."""
  b, n, h, hd = q.shape
  if query_feats.shape[0] != n or key_feats.shape != query_feats.shape:
    raise ValueError(f"mask features: {query_feats.shape} and {key_feats.shape} do not match "
                     f"{n} tokens")
  qf = jnp.asarray(query_feats, jnp.float32)
  kf = -LARGE * jnp.asarray(key_feats, jnp.float32)
  qf = jnp.broadcast_to(qf[None], (b, n, qf.shape[1]))
  kf = jnp.broadcast_to(kf[None], (b, n, kf.shape[1]))
  if key_mask is not None:  # one more feature: every query, each example's padded keys
    qf = jnp.concatenate([qf, jnp.ones((b, n, 1), qf.dtype)], axis=-1)
    pad = jnp.where(jnp.asarray(key_mask, bool), 0.0, -LARGE)[..., None]
    kf = jnp.concatenate([kf, pad.astype(kf.dtype)], axis=-1)
  extra = qf.shape[-1]
  width = -(-(hd + extra) // multiple) * multiple
  fill = width - hd - extra
  if implementation == "cudnn" and width > CUDNN_MAX_HEAD_DIM:
    raise ValueError(f"attention_impl cudnn_features: head width {hd} + {extra} mask features "
                     f"pads to {width}, above cuDNN's {CUDNN_MAX_HEAD_DIM}; use attention_impl "
                     "cudnn")

  def widen(x, feats):
    feats = jnp.broadcast_to(feats[:, :, None, :], (b, n, h, extra)).astype(x.dtype)
    parts = [x, jax.lax.stop_gradient(feats)]
    if fill:
      parts.append(jnp.zeros((b, n, h, fill), x.dtype))
    return jnp.concatenate(parts, axis=-1)

  zeros = jnp.zeros((b, n, extra), jnp.float32)
  out = jax.nn.dot_product_attention(widen(q, qf), widen(k, kf), widen(v, zeros),
                                     scale=1.0 / np.sqrt(hd), implementation=implementation)
  out = out[..., :hd]
  valid = jnp.ones((b, n)) if key_mask is None else jnp.asarray(key_mask, jnp.float32)
  allowed = 1.0 - (jnp.asarray(query_feats) @ jnp.asarray(key_feats).T > 0)  # the rule mask
  has_key = (allowed @ valid.T).T > 0  # (B, N)
  return jnp.where(has_key[:, :, None, None], out, jnp.mean(v, axis=1, keepdims=True))
