"""Token groups: the unit that tokenizers emit and the block transformer consumes."""

from __future__ import annotations

from typing import Sequence

import flax
import jax
import jax.numpy as jnp


@flax.struct.dataclass
class TokenGroup:
  """Tokens (..., n_tokens, d) with a validity mask (..., n_tokens); True = real token."""

  tokens: jax.Array
  mask: jax.Array

  @classmethod
  def create(cls, tokens: jax.Array, mask: jax.Array | None = None) -> "TokenGroup":
    if mask is None:
      mask = jnp.ones(tokens.shape[:-1], dtype=bool)
    if mask.ndim != tokens.ndim - 1:
      raise ValueError(f"TokenGroup: mask {mask.shape} must have one dim less than "
                       f"tokens {tokens.shape}")
    return cls(tokens, mask.astype(bool))

  @classmethod
  def concatenate(cls, groups: Sequence["TokenGroup"], axis: int = -2) -> "TokenGroup":
    tokens = jnp.concatenate([g.tokens for g in groups], axis=axis)
    mask = jnp.concatenate([g.mask for g in groups], axis=axis + 1 if axis < 0 else axis)
    return cls(tokens, mask)
