"""T5 encoder (v1.0 and gated v1.1 variants) laid out like HF ``FlaxT5EncoderModel``.

Octo's ``LanguageTokenizer`` keeps a HF ``FlaxT5EncoderModel`` module as its ``hf_model``
submodule, so released checkpoints store the T5 weights under HF's Flax names
(``shared/embedding``, ``encoder/block/{i}/layer/{0,1}/...``). This module reproduces that
param tree exactly, so those weights load with no renaming, and it does the same math
without depending on ``transformers``.

The math (T5 v1.0): RMS norm without mean subtraction, attention logits without the
1/sqrt(d) scale, a learned relative-position bias from block 0 that every block reuses,
the key padding mask added as a ``finfo.min`` bias, a ReLU (or gated) feed-forward, and a
final RMS norm.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# Activations by their HF ``dense_act_fn`` names. "gelu_new" is HF's tanh approximation.
_ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": jax.nn.relu,
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),
    "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu_pytorch_tanh": lambda x: jax.nn.gelu(x, approximate=True),
    "silu": jax.nn.silu,
    "swish": jax.nn.silu,
}
# HF model types whose encoder is this architecture (umt5 has per-layer biases: not this).
_SUPPORTED_MODEL_TYPES = ("t5", "mt5")


def _parse_feed_forward_proj(spec: str) -> tuple[str, bool]:
  """Split HF's ``feed_forward_proj`` ("relu", "gated-gelu", ...) into (activation, gated)."""
  parts = spec.split("-")
  gated = len(parts) == 2 and parts[0] == "gated"
  if len(parts) > 2 or (len(parts) == 2 and not gated):
    raise ValueError(f"T5Config: feed_forward_proj {spec!r} is not '<act>' or 'gated-<act>'")
  act = parts[-1]
  if spec == "gated-gelu":  # HF keeps this old v1.1 name meaning the tanh approximation
    act = "gelu_new"
  if act not in _ACTIVATIONS:
    raise ValueError(f"T5Config: unsupported activation {act!r} in feed_forward_proj {spec!r} "
                     f"(supported: {', '.join(sorted(_ACTIVATIONS))}, optionally 'gated-')")
  return act, gated


@dataclass(frozen=True)
class T5Config:
  """The encoder-relevant subset of a HF ``T5Config`` (``config.json`` key names)."""

  d_model: int = 768
  d_kv: int = 64
  d_ff: int = 3072
  num_layers: int = 12
  num_heads: int = 12
  vocab_size: int = 32128
  relative_attention_num_buckets: int = 32
  relative_attention_max_distance: int = 128
  layer_norm_epsilon: float = 1e-6
  feed_forward_proj: str = "relu"
  # Only used when called with deterministic=False; octo always runs T5 deterministically.
  dropout_rate: float = 0.1

  def __post_init__(self):
    for name in ("d_model", "d_kv", "d_ff", "num_layers", "num_heads", "vocab_size",
                 "relative_attention_num_buckets", "relative_attention_max_distance"):
      value = getattr(self, name)
      if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"T5Config.{name} must be a positive int, got {value!r}")
    if self.relative_attention_num_buckets < 4:
      raise ValueError("T5Config.relative_attention_num_buckets must be >= 4 "
                       f"(2 directions x exact + log halves), got "
                       f"{self.relative_attention_num_buckets}")
    if not 0.0 <= self.dropout_rate < 1.0:
      raise ValueError(f"T5Config.dropout_rate must be in [0, 1), got {self.dropout_rate}")
    _parse_feed_forward_proj(self.feed_forward_proj)

  @property
  def activation(self) -> str:
    return _parse_feed_forward_proj(self.feed_forward_proj)[0]

  @property
  def is_gated(self) -> bool:
    return _parse_feed_forward_proj(self.feed_forward_proj)[1]

  @property
  def inner_dim(self) -> int:
    return self.num_heads * self.d_kv

  @classmethod
  def from_dict(cls, d: Mapping[str, Any]) -> "T5Config":
    """Build from a HF ``config.json`` dict; keys for the decoder or heads are ignored."""
    model_type = d.get("model_type", "t5")
    if model_type not in _SUPPORTED_MODEL_TYPES:
      raise ValueError(f"T5Config: model_type {model_type!r} is not supported "
                       f"(supported: {', '.join(_SUPPORTED_MODEL_TYPES)})")
    defaults = cls()
    kwargs = {f.name: d.get(f.name, getattr(defaults, f.name)) for f in dataclasses.fields(cls)}
    # Older HF configs name some fields differently (attribute_map of HF's T5Config).
    for old, new in (("hidden_size", "d_model"), ("num_attention_heads", "num_heads"),
                     ("num_hidden_layers", "num_layers")):
      if new not in d and old in d:
        kwargs[new] = d[old]
    return cls(**kwargs)

  @classmethod
  def from_json(cls, path: str | Path) -> "T5Config":
    """Read a HF ``config.json`` (or a directory holding one)."""
    path = Path(path)
    if path.is_dir():
      path = path / "config.json"
    if not path.is_file():
      raise FileNotFoundError(f"T5Config.from_json: no config file at {path}")
    try:
      d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
      raise ValueError(f"T5Config.from_json: {path} is not valid JSON ({e})") from e
    return cls.from_dict(d)

  @classmethod
  def t5_base(cls) -> "T5Config":
    """HF ``t5-base``: the encoder every released Octo model carries."""
    return cls()

  def num_params(self) -> int:
    """Encoder parameter count, for manifests and logs."""
    ff_in = 2 if self.is_gated else 1
    per_block = (4 * self.d_model * self.inner_dim + 2 * self.d_model
                 + (ff_in + 1) * self.d_model * self.d_ff)
    return (self.vocab_size * self.d_model + self.num_layers * per_block
            + self.relative_attention_num_buckets * self.num_heads + self.d_model)


def relative_position_buckets(query_len: int, key_len: int, num_buckets: int,
                              max_distance: int) -> np.ndarray:
  """Bidirectional T5 bucket ids (query_len, key_len), computed as static numpy constants.

  Half the buckets are for keys after the query. Within a direction, distances below
  ``num_buckets // 4`` get their own bucket, and larger ones share log-spaced buckets up
  to ``max_distance``. Doing this in float64 numpy at trace time agrees with HF's float32
  jnp version for every distance (checked up to 1000) and keeps it out of the graph.
  """
  rel = np.arange(key_len)[None, :] - np.arange(query_len)[:, None]  # key - query
  half = num_buckets // 2
  buckets = np.where(rel > 0, half, 0)
  dist = np.abs(rel)
  max_exact = half // 2
  with np.errstate(divide="ignore"):  # log(0) where dist == 0; those use the exact branch
    log_ratio = np.log(np.maximum(dist, 1) / max_exact) / math.log(max_distance / max_exact)
  large = max_exact + (log_ratio * (half - max_exact)).astype(np.int64)
  large = np.minimum(large, half - 1)
  return (buckets + np.where(dist < max_exact, dist, large)).astype(np.int32)


class T5LayerNorm(nn.Module):
  """T5's RMS norm: scale only, no mean subtraction, always reduced in float32."""

  hidden_size: int
  eps: float = 1e-6
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    weight = self.param("weight", nn.initializers.ones, (self.hidden_size,), jnp.float32)
    x32 = x.astype(jnp.float32)
    x32 = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + self.eps)
    return (weight * x32).astype(self.dtype)


class T5Attention(nn.Module):
  """Self-attention without the 1/sqrt(d) scale; block 0 also owns the position bias."""

  config: T5Config
  has_relative_attention_bias: bool = False
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, bias: jax.Array | None, mask_bias: jax.Array,
               deterministic: bool = True) -> tuple[jax.Array, jax.Array]:
    """Returns (output, bias), where bias (position + mask) is what later blocks reuse."""
    cfg = self.config
    batch, length = x.shape[:2]
    dense = lambda feats, name: nn.Dense(feats, use_bias=False, dtype=self.dtype, name=name)
    heads = lambda t: t.reshape(batch, length, cfg.num_heads, cfg.d_kv)
    q = heads(dense(cfg.inner_dim, "q")(x))
    k = heads(dense(cfg.inner_dim, "k")(x))
    v = heads(dense(cfg.inner_dim, "v")(x))

    if bias is None:
      if not self.has_relative_attention_bias:
        raise ValueError("T5Attention: the first block must own the relative position bias")
      table = nn.Embed(cfg.relative_attention_num_buckets, cfg.num_heads,
                       dtype=jnp.float32, name="relative_attention_bias")
      buckets = relative_position_buckets(length, length, cfg.relative_attention_num_buckets,
                                          cfg.relative_attention_max_distance)
      position_bias = table(jnp.asarray(buckets)).transpose(2, 0, 1)[None]  # (1, H, L, L)
      bias = position_bias + mask_bias

    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
    weights = jax.nn.softmax(logits.astype(jnp.float32) + bias, axis=-1)
    # Same dropout as HF: one mask shared over batch and heads.
    weights = nn.Dropout(cfg.dropout_rate, broadcast_dims=(0, 1))(
        weights, deterministic=deterministic)
    out = jnp.einsum("bhqk,bkhd->bqhd", weights.astype(self.dtype), v)
    out = dense(cfg.d_model, "o")(out.reshape(batch, length, cfg.inner_dim))
    return out, bias


class T5LayerSelfAttention(nn.Module):
  """Pre-norm residual around self-attention (HF ``layer/0``)."""

  config: T5Config
  has_relative_attention_bias: bool = False
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, bias: jax.Array | None, mask_bias: jax.Array,
               deterministic: bool = True) -> tuple[jax.Array, jax.Array]:
    cfg = self.config
    h = T5LayerNorm(cfg.d_model, cfg.layer_norm_epsilon, self.dtype, name="layer_norm")(x)
    h, bias = T5Attention(cfg, self.has_relative_attention_bias, self.dtype,
                          name="SelfAttention")(h, bias, mask_bias, deterministic)
    return x + nn.Dropout(cfg.dropout_rate)(h, deterministic=deterministic), bias


class T5DenseActDense(nn.Module):
  """wi -> act -> wo (HF ``DenseReluDense``); gated configs use act(wi_0) * wi_1."""

  config: T5Config
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, deterministic: bool = True) -> jax.Array:
    cfg = self.config
    dense = lambda feats, name: nn.Dense(feats, use_bias=False, dtype=self.dtype, name=name)
    act = _ACTIVATIONS[cfg.activation]
    if cfg.is_gated:
      h = act(dense(cfg.d_ff, "wi_0")(x)) * dense(cfg.d_ff, "wi_1")(x)
    else:
      h = act(dense(cfg.d_ff, "wi")(x))
    h = nn.Dropout(cfg.dropout_rate)(h, deterministic=deterministic)
    return dense(cfg.d_model, "wo")(h)


class T5LayerFF(nn.Module):
  """Pre-norm residual around the feed-forward (HF ``layer/1``)."""

  config: T5Config
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, deterministic: bool = True) -> jax.Array:
    cfg = self.config
    h = T5LayerNorm(cfg.d_model, cfg.layer_norm_epsilon, self.dtype, name="layer_norm")(x)
    h = T5DenseActDense(cfg, self.dtype, name="DenseReluDense")(h, deterministic)
    return x + nn.Dropout(cfg.dropout_rate)(h, deterministic=deterministic)


class T5Block(nn.Module):
  """One encoder block; its children are named "0" and "1" as in HF's ``layer`` tuple."""

  config: T5Config
  has_relative_attention_bias: bool = False
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, bias: jax.Array | None, mask_bias: jax.Array,
               deterministic: bool = True) -> tuple[jax.Array, jax.Array]:
    x, bias = T5LayerSelfAttention(self.config, self.has_relative_attention_bias, self.dtype,
                                   name="0")(x, bias, mask_bias, deterministic)
    x = T5LayerFF(self.config, self.dtype, name="1")(x, deterministic)
    return x, bias


class _BlockSlot(nn.Module):
  """The extra level HF puts between ``block/{i}`` and ``layer`` (its LayerCollection)."""

  config: T5Config
  has_relative_attention_bias: bool = False
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, bias: jax.Array | None, mask_bias: jax.Array,
               deterministic: bool = True) -> tuple[jax.Array, jax.Array]:
    return T5Block(self.config, self.has_relative_attention_bias, self.dtype,
                   name="layer")(x, bias, mask_bias, deterministic)


class _BlockCollection(nn.Module):
  """Blocks named "0".."N-1"; block 0's bias (position + mask) is passed to the rest."""

  config: T5Config
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, mask_bias: jax.Array,
               deterministic: bool = True) -> jax.Array:
    bias = None
    for i in range(self.config.num_layers):
      x, bias = _BlockSlot(self.config, i == 0, self.dtype, name=str(i))(
          x, bias, mask_bias, deterministic)
    return x


class T5Stack(nn.Module):
  """HF ``encoder``: the blocks and the final RMS norm (the embedding lives one level up)."""

  config: T5Config
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, mask_bias: jax.Array,
               deterministic: bool = True) -> jax.Array:
    cfg = self.config
    x = nn.Dropout(cfg.dropout_rate)(x, deterministic=deterministic)
    x = _BlockCollection(cfg, self.dtype, name="block")(x, mask_bias, deterministic)
    x = T5LayerNorm(cfg.d_model, cfg.layer_norm_epsilon, self.dtype, name="final_layer_norm")(x)
    return nn.Dropout(cfg.dropout_rate)(x, deterministic=deterministic)


class T5Encoder(nn.Module):
  """Drop-in for HF ``FlaxT5EncoderModel.module``: same param tree, returns last_hidden_state.

  ``dtype`` is the compute dtype; params stay float32, and norms and softmax run in float32.
  """

  config: T5Config
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, input_ids: jax.Array, attention_mask: jax.Array | None = None,
               deterministic: bool = True) -> jax.Array:
    """(B, L) token ids and 0/1 key mask -> (B, L, d_model) hidden states."""
    cfg = self.config
    if input_ids.ndim != 2:
      raise ValueError(f"T5Encoder: input_ids must be (batch, length), got {input_ids.shape}")
    if not jnp.issubdtype(input_ids.dtype, jnp.integer):
      raise TypeError(f"T5Encoder: input_ids must be integers, got {input_ids.dtype}")
    if attention_mask is None:
      attention_mask = jnp.ones(input_ids.shape, jnp.int32)
    if attention_mask.shape != input_ids.shape:
      raise ValueError(f"T5Encoder: attention_mask {attention_mask.shape} does not match "
                       f"input_ids {input_ids.shape}")
    # (B, 1, 1, L): padded keys get finfo.min, as HF does (not -inf, so no NaN rows).
    mask_bias = jnp.where(attention_mask > 0, 0.0,
                          jnp.finfo(jnp.float32).min).astype(jnp.float32)[:, None, None, :]
    embed = nn.Embed(cfg.vocab_size, cfg.d_model, dtype=self.dtype,
                     embedding_init=nn.initializers.normal(1.0), name="shared")
    x = embed(input_ids)
    return T5Stack(cfg, self.dtype, name="encoder")(x, mask_bias, deterministic)
