"""Octo's attention mask as extra query/key features, so cuDNN can run its unmasked kernel.

bench_attn_mask.py's ``mask_features`` row. It was the model's ``attention_impl="cudnn_features"``
until an H200 timed it (2026-12-25): 10.29 ms a layer against the masked call's 8.31, and the b256
step 315.8 ms against 294.0, since cuDNN at head width 72 is slower than the mask costs it (no mask
at 72: 8.61 ms; at 64: 5.39). Kept here so that the row can be timed again on another card or
cuDNN.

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
such rows are found from the rule mask and the key mask and given the mean of v, as there.
``mask_features`` builds them once from the static rule mask and the key mask, for any number
of ``feature_attention`` calls (the model's layers, when it had the option).
"""

from __future__ import annotations

from typing import NamedTuple, Optional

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


class MaskFeatures(NamedTuple):
  """One forward pass's mask as features: the same for every layer, so built once."""
  query: jax.Array  # (B, N, E): 1 where a feature applies to the query, else 0
  key: jax.Array  # (B, N, E): -LARGE where the feature forbids the key, else 0
  has_key: jax.Array  # (B, N): whether the query row keeps any key at all


def padded_head_dim(head_dim: int, features: int, multiple: int = 8) -> int:
  """The head width with the features appended, rounded up to ``multiple``."""
  return -(-(head_dim + features) // multiple) * multiple


def mask_features(rules: np.ndarray, key_mask: Optional[jax.Array], batch: int) -> MaskFeatures:
  """The static (N, N) ``rules`` AND ``key_mask`` (B, N) as features, the rule part from
  ``mask_rectangles`` and, with a key mask, one more: every query, each example's padded keys."""
  rules = np.asarray(rules, bool)
  n = rules.shape[0]
  query_rect, key_rect = mask_rectangles(rules)
  qf = jnp.broadcast_to(jnp.asarray(query_rect)[None], (batch, n, query_rect.shape[1]))
  kf = jnp.broadcast_to(jnp.asarray(-LARGE * key_rect)[None], (batch, n, key_rect.shape[1]))
  valid = jnp.ones((batch, n)) if key_mask is None else jnp.asarray(key_mask, jnp.float32)
  if key_mask is not None:
    qf = jnp.concatenate([qf, jnp.ones((batch, n, 1), qf.dtype)], axis=-1)
    kf = jnp.concatenate([kf, ((valid - 1.0) * LARGE)[..., None]], axis=-1)
  has_key = valid @ jnp.asarray(rules, jnp.float32).T > 0  # (B, N): a query's allowed valid keys
  return MaskFeatures(qf, kf, has_key)


def feature_attention(q: jax.Array, k: jax.Array, v: jax.Array, feats: MaskFeatures,
                      implementation: str, multiple: int = 8) -> jax.Array:
  """Self-attention of (B, N, H, hd) q, k, v under the mask that ``feats`` encode."""
  b, n, h, hd = q.shape
  if feats.query.shape[:2] != (b, n) or feats.key.shape != feats.query.shape:
    raise ValueError(f"mask features: {feats.query.shape} and {feats.key.shape} do not match "
                     f"{(b, n)} tokens")
  extra = feats.query.shape[-1]
  width = padded_head_dim(hd, extra, multiple)
  fill = width - hd - extra
  if implementation == "cudnn" and width > CUDNN_MAX_HEAD_DIM:
    raise ValueError(f"mask features under cudnn: head width {hd} + {extra} mask features "
                     f"pads to {width}, above cuDNN's {CUDNN_MAX_HEAD_DIM}")

  def widen(x, f):
    f = jnp.broadcast_to(f[:, :, None, :], (b, n, h, extra)).astype(x.dtype)
    parts = [x, jax.lax.stop_gradient(f)]
    if fill:
      parts.append(jnp.zeros((b, n, h, fill), x.dtype))
    return jnp.concatenate(parts, axis=-1)

  out = jax.nn.dot_product_attention(
      widen(q, feats.query), widen(k, feats.key), widen(v, jnp.zeros_like(feats.query)),
      scale=1.0 / np.sqrt(hd), implementation=implementation)[..., :hd]
  return jnp.where(feats.has_key[:, :, None, None], out, jnp.mean(v, axis=1, keepdims=True))
