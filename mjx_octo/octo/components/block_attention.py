"""Octo's block-wise attention as a few unmasked-by-structure calls instead of one masked call.

Handed the whole (B, 1, N, N) mask, cuDNN flash attention adds it as a bias and computes every
tile, the masked ones included. Octo's rule mask is False by blocks: the task prefix sees only
itself, each step's observations see the prefix and the steps up to their own, and no token
attends the readouts. With the readouts moved to the end of the sequence, every big run of query
rows sees a prefix [0, L) of the keys, so each such run is its own call on k[:, :L] with only the
per-example key mask as its bias: the same attention, with the masked tiles skipped. Runs too
short to be worth a call (the task prefix, the readouts) take a masked einsum.
"""

from __future__ import annotations

from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

# query rows [start, stop), then keys [0, L) for a call, or None and the rows' rule mask as
# nested tuples for a masked einsum: hashable, so a flax module can hold the blocks as an attribute
Block = tuple[int, int, Optional[int], Optional[tuple]]

MIN_BLOCK_ROWS = 32


def query_blocks(rules: np.ndarray, min_rows: int = MIN_BLOCK_ROWS) -> tuple[Block, ...]:
  """Runs of query rows with equal mask rows; a run of at least ``min_rows`` rows whose row is a
  key prefix [0, L) gets L, any other run None and its rows of ``rules``."""
  rules = np.asarray(rules, bool)
  n = rules.shape[0]
  change = np.flatnonzero(np.any(rules[1:] != rules[:-1], axis=1)) + 1
  starts = [0, *change.tolist()]
  stops = [*change.tolist(), n]
  blocks = []
  for start, stop in zip(starts, stops):
    row = rules[start]
    count = int(row.sum())
    is_prefix = count > 0 and bool(row[:count].all())
    if is_prefix and stop - start >= min_rows:
      blocks.append((start, stop, count, None))
    else:
      blocks.append((start, stop, None, tuple(map(tuple, rules[start:stop].tolist()))))
  return tuple(blocks)


def readouts_last(names: Sequence[str]) -> np.ndarray:
  """The token order with readout tokens (never attended by the others) after all the rest."""
  return np.argsort([n.startswith("readout_") for n in names], kind="stable")


def masked_einsum_attention(q: jax.Array, k: jax.Array, v: jax.Array,
                            mask: Optional[jax.Array]) -> jax.Array:
  """(B, T, H, hd) attention with fp32 logits, masked logits at the float32 minimum (as flax)."""
  q = q / jnp.sqrt(q.shape[-1]).astype(q.dtype)
  logits = jnp.einsum("...qhd,...khd->...hqk", q, k, preferred_element_type=jnp.float32)
  if mask is not None:
    logits = jnp.where(mask, logits, jnp.finfo(jnp.float32).min)
  weights = jax.nn.softmax(logits, axis=-1)
  return jnp.einsum("...hqk,...khd->...qhd", weights.astype(v.dtype), v)


def block_attention(q: jax.Array, k: jax.Array, v: jax.Array, key_mask: Optional[jax.Array],
                    blocks: Sequence[Block], implementation: str) -> jax.Array:
  """Self-attention under the rule mask that ``blocks`` came from AND ``key_mask`` (B, N).

  ``implementation`` is jax.nn.dot_product_attention's for the prefix blocks. cuDNN takes a
  bias in training only at even lengths, so an odd block falls back to XLA's attention.
  """
  b, n = q.shape[:2]
  if not blocks or blocks[0][0] != 0 or blocks[-1][1] != n:
    raise ValueError(f"block attention: blocks {[blk[:3] for blk in blocks]} do not cover "
                     f"{n} tokens")
  keys = jnp.ones((b, n), bool) if key_mask is None else jnp.asarray(key_mask, bool)
  outs = []
  for start, stop, length, rows in blocks:
    qb = q[:, start:stop]
    if length is None:
      rule_rows = jnp.asarray(np.asarray(rows, bool))
      mask = jnp.logical_and(rule_rows[None, None], keys[:, None, None, :])
      outs.append(masked_einsum_attention(qb, k, v, mask))
      continue
    impl = implementation
    if impl == "cudnn" and ((stop - start) % 2 or length % 2):
      impl = "xla"
    mask = jnp.broadcast_to(keys[:, None, None, :length], (b, 1, stop - start, length))
    outs.append(jax.nn.dot_product_attention(qb, k[:, :length], v[:, :length], mask=mask,
                                             implementation=impl))
  return outs[0] if len(outs) == 1 else jnp.concatenate(outs, axis=1)
