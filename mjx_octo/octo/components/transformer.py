"""Pre-LN ViT encoder with the official Octo parameter names.

Layout (flax names): ``Transformer_0/encoderblock_{i}/{LayerNorm_0, MultiHeadDotProductAttention_0/
{query,key,value,out}, LayerNorm_1, MlpBlock_0/Dense_{0,1}}`` then ``encoder_norm``. The attention
is written out with einsums so that the mask can be passed as a static (N, N) rule plus a (B, N) key
mask (never materialised at (B, 1, N, N)), and so that bf16 compute keeps fp32 logits and softmax.
Masked logits are filled with ``finfo(float32).min`` (not -inf), as flax does: a query row with no
valid key then gets uniform weights instead of NaN, which the reference outputs rely on.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Dtype = Any

ATTENTION_IMPLS = ("einsum", "xla", "cudnn")


def attention_weights(q: jax.Array, k: jax.Array, mask: Optional[jax.Array]) -> jax.Array:
  """(B, T, H, hd) queries and keys -> (B, H, T, S) fp32 softmax weights; masked logits at the
  float32 minimum, as flax fills them."""
  q = q / jnp.sqrt(q.shape[-1]).astype(q.dtype)
  logits = jnp.einsum("...qhd,...khd->...hqk", q, k, preferred_element_type=jnp.float32)
  if mask is not None:
    logits = jnp.where(mask, logits, jnp.finfo(jnp.float32).min)
  return jax.nn.softmax(logits, axis=-1)


def _combine_mask(rule_mask: Optional[jax.Array], key_mask: Optional[jax.Array],
                  batch_shape: tuple[int, ...]) -> Optional[jax.Array]:
  """(N_q, N_k) rule AND (B, N_k) key validity, broadcast lazily to (B, 1, N_q, N_k)."""
  mask = None
  if rule_mask is not None:
    mask = jnp.asarray(rule_mask, dtype=bool)[None, None]
  if key_mask is not None:
    km = jnp.asarray(key_mask, dtype=bool)[:, None, None, :]
    mask = km if mask is None else jnp.logical_and(mask, km)
  return mask


class MultiHeadDotProductAttention(nn.Module):
  """Multi-head attention with flax's param layout: q/k/v (D, H, hd), out (H, hd, D)."""

  num_heads: int
  dtype: Dtype = jnp.float32
  dropout_rate: float = 0.0
  kernel_init: Callable = nn.initializers.xavier_uniform()
  attention_impl: str = "einsum"

  @nn.compact
  def __call__(self, inputs_q: jax.Array, inputs_kv: jax.Array, mask: Optional[jax.Array] = None,
               *, deterministic: bool = True) -> jax.Array:
    d = inputs_q.shape[-1]
    if d % self.num_heads:
      raise ValueError(f"attention: width {d} is not divisible by num_heads {self.num_heads}")
    head_dim = d // self.num_heads
    dense = lambda name: nn.DenseGeneral(  # noqa: E731
        features=(self.num_heads, head_dim), axis=-1, dtype=self.dtype,
        kernel_init=self.kernel_init, name=name)
    q = dense("query")(inputs_q)
    k = dense("key")(inputs_kv)
    v = dense("value")(inputs_kv)
    use_dropout = self.dropout_rate > 0.0 and not deterministic
    if self.attention_impl == "einsum" or use_dropout:
      weights = attention_weights(q, k, mask)
      if use_dropout:
        keep = jax.random.bernoulli(self.make_rng("dropout"), 1.0 - self.dropout_rate,
                                    weights.shape)
        weights = jnp.where(keep, weights / (1.0 - self.dropout_rate), 0.0)
      out = jnp.einsum("...hqk,...khd->...qhd", weights.astype(v.dtype), v)
    elif self.attention_impl in ("xla", "cudnn"):
      if mask is not None:
        mask = jnp.broadcast_to(mask, (q.shape[0], 1, q.shape[1], k.shape[1]))
      out = jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=self.attention_impl)
    else:
      raise ValueError(f"attention_impl {self.attention_impl!r}: expected one of {ATTENTION_IMPLS}")
    return nn.DenseGeneral(features=d, axis=(-2, -1), dtype=self.dtype,
                           kernel_init=self.kernel_init, name="out")(out)


class MlpBlock(nn.Module):
  """Dense -> GELU (tanh approximation: flax's default, used in training) -> Dense."""

  mlp_dim: int
  dtype: Dtype = jnp.float32
  out_dim: Optional[int] = None
  dropout_rate: float = 0.1
  kernel_init: Callable = nn.initializers.xavier_uniform()
  bias_init: Callable = nn.initializers.normal(stddev=1e-6)

  @nn.compact
  def __call__(self, inputs: jax.Array, *, deterministic: bool) -> jax.Array:
    out_dim = inputs.shape[-1] if self.out_dim is None else self.out_dim
    x = nn.Dense(self.mlp_dim, dtype=self.dtype, kernel_init=self.kernel_init,
                 bias_init=self.bias_init)(inputs)
    x = nn.gelu(x, approximate=True)
    x = nn.Dropout(rate=self.dropout_rate)(x, deterministic=deterministic)
    x = nn.Dense(out_dim, dtype=self.dtype, kernel_init=self.kernel_init,
                 bias_init=self.bias_init)(x)
    return nn.Dropout(rate=self.dropout_rate)(x, deterministic=deterministic)


class Encoder1DBlock(nn.Module):
  """x += MHA(LN(x)); x += MLP(LN(x))."""

  mlp_dim: int
  num_heads: int
  dtype: Dtype = jnp.float32
  dropout_rate: float = 0.1
  attention_dropout_rate: float = 0.1
  attention_impl: str = "einsum"

  @nn.compact
  def __call__(self, inputs: jax.Array, rule_mask: Optional[jax.Array],
               key_mask: Optional[jax.Array], deterministic: bool) -> jax.Array:
    if inputs.ndim != 3:
      raise ValueError(f"encoder block expects (batch, seq, width), got {inputs.shape}")
    mask = _combine_mask(rule_mask, key_mask, inputs.shape[:1])
    x = nn.LayerNorm(dtype=self.dtype)(inputs)
    x = MultiHeadDotProductAttention(
        num_heads=self.num_heads, dtype=self.dtype, dropout_rate=self.attention_dropout_rate,
        attention_impl=self.attention_impl)(x, x, mask, deterministic=deterministic)
    x = nn.Dropout(rate=self.dropout_rate)(x, deterministic=deterministic)
    x = x + inputs
    y = nn.LayerNorm(dtype=self.dtype)(x)
    y = MlpBlock(mlp_dim=self.mlp_dim, dtype=self.dtype,
                 dropout_rate=self.dropout_rate)(y, deterministic=deterministic)
    return x + y


class Transformer(nn.Module):
  """Stack of pre-LN encoder blocks and a final LayerNorm (``encoder_norm``).

  ``remat`` rematerialises each block in the backward pass (same params, less activation memory).
  """

  num_layers: int
  mlp_dim: int
  num_attention_heads: int
  dropout_rate: float = 0.1
  attention_dropout_rate: float = 0.1
  add_position_embedding: bool = False
  dtype: Dtype = jnp.float32
  attention_impl: str = "einsum"
  remat: bool = False

  @nn.compact
  def __call__(self, x: jax.Array, rule_mask: Optional[np.ndarray], key_mask: Optional[jax.Array],
               *, train: bool) -> jax.Array:
    if self.add_position_embedding:
      raise ValueError("transformer_kwargs.add_position_embedding=True is not supported: Octo adds "
                       "its own per-group positional embeddings")
    block_cls = nn.remat(Encoder1DBlock, static_argnums=(4,)) if self.remat else Encoder1DBlock
    x = x.astype(self.dtype)
    rule = None if rule_mask is None else jnp.asarray(rule_mask)
    for i in range(self.num_layers):
      x = block_cls(mlp_dim=self.mlp_dim, num_heads=self.num_attention_heads, dtype=self.dtype,
                    dropout_rate=self.dropout_rate,
                    attention_dropout_rate=self.attention_dropout_rate,
                    attention_impl=self.attention_impl,
                    name=f"encoderblock_{i}")(x, rule, key_mask, not train)
    return nn.LayerNorm(name="encoder_norm", dtype=self.dtype)(x)


class MAPHead(nn.Module):
  """Multihead attention pooling: learned probes attend over the tokens (big_vision style)."""

  mlp_dim: Optional[int] = None
  num_heads: int = 8
  num_readouts: int = 1

  @nn.compact
  def __call__(self, x: Any, train: bool = True) -> jax.Array:
    mask = None
    if hasattr(x, "tokens"):
      x, mask = x.tokens, x.mask
    *batch_dims, length, d = x.shape
    x = x.reshape(-1, length, d)
    probe = self.param("probe", nn.initializers.xavier_uniform(), (1, self.num_readouts, d),
                       x.dtype)
    probe = jnp.tile(probe, [x.shape[0], 1, 1])
    if mask is not None:
      mask = mask.reshape(-1, length)[:, None, None, :]
    out = MultiHeadDotProductAttention(num_heads=self.num_heads)(probe, x, mask)
    y = nn.LayerNorm()(out)
    out = out + MlpBlock(mlp_dim=self.mlp_dim or 4 * d)(y, deterministic=not train)
    return out.reshape(*batch_dims, self.num_readouts, d)


TRANSFORMER_SIZES: dict[str, tuple[int, dict[str, Any]]] = {
    "dummy": (256, dict(num_layers=1, mlp_dim=256, num_attention_heads=2, dropout_rate=0.1)),
    "vanilla": (256, dict(num_layers=4, mlp_dim=1024, num_attention_heads=8, dropout_rate=0.1)),
    "vit_t": (192, dict(num_layers=12, mlp_dim=768, num_attention_heads=3, dropout_rate=0.0)),
    "vit_s": (384, dict(num_layers=12, mlp_dim=1536, num_attention_heads=6, dropout_rate=0.0)),
    "vit_b": (768, dict(num_layers=12, mlp_dim=3072, num_attention_heads=12, dropout_rate=0.0)),
    "vit_l": (1024, dict(num_layers=24, mlp_dim=4096, num_attention_heads=16, dropout_rate=0.1)),
    "vit_h": (1280, dict(num_layers=32, mlp_dim=5120, num_attention_heads=16, dropout_rate=0.1)),
}


def common_transformer_sizes(size: str) -> tuple[int, dict[str, Any]]:
  """(token_embedding_size, transformer_kwargs) for a named size, as in the official configs."""
  if size not in TRANSFORMER_SIZES:
    raise ValueError(f"transformer size {size!r}: expected one of {sorted(TRANSFORMER_SIZES)}")
  width, kwargs = TRANSFORMER_SIZES[size]
  return width, {"attention_dropout_rate": 0.0, "add_position_embedding": False, **kwargs}
