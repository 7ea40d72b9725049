"""Tokenizers: images (obs + goal early-fused on channels), language (T5), low-dim obs (proprio).

Each returns a ``TokenGroup`` or ``None`` when its inputs are absent (the group is then skipped).
Pad masks follow the official rules: images use ``observations["pad_mask_dict"][key]``
(any over the stacked keys), language uses one flag per example from
``tasks["pad_mask_dict"]["language_instruction"]``; the tokenizer ``attention_mask`` is only
used inside T5. A missing ``pad_mask_dict`` (or key) means all valid.
"""

from __future__ import annotations

import logging
import re
from typing import Any, Mapping, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.stats import norm

from mjx_octo.octo.components.base import TokenGroup
from mjx_octo.octo.components.transformer import MAPHead

log = logging.getLogger(__name__)
EPS = 1e-6


def regex_filter(patterns: Sequence[str], keys: Sequence[str]) -> list[str]:
  return [k for k in keys if any(re.match(p, k) for p in patterns)]


def proper_pad_mask(tokens: jax.Array, pad_mask_dict: Optional[Mapping[str, jax.Array]],
                    keys: Sequence[str]) -> jax.Array:
  """OR of ``pad_mask_dict[key]`` over ``keys``, broadcast to tokens.shape[:-1]; absent = valid."""
  if pad_mask_dict is None or not all(k in pad_mask_dict for k in keys):
    return jnp.ones(tokens.shape[:-1], dtype=bool)
  mask = jnp.any(jnp.stack([jnp.asarray(pad_mask_dict[k], bool) for k in keys], axis=-1), axis=-1)
  return jnp.broadcast_to(mask[..., None], tokens.shape[:-1])


class TokenLearner(nn.Module):
  """Learned pooling of a fixed token grid to ``num_tokens`` tokens."""

  num_tokens: int

  @nn.compact
  def __call__(self, inputs: jax.Array, train: bool = True) -> jax.Array:
    pos = self.param("pos_embed", nn.initializers.normal(stddev=0.02),
                     (inputs.shape[-2], inputs.shape[-1]))
    x = nn.LayerNorm()(inputs + jnp.broadcast_to(pos, inputs.shape))
    return MAPHead(num_readouts=self.num_tokens)(x, train=train)


class ImageTokenizer(nn.Module):
  """Stack obs images (B, T, H, W, C) with goal images (B, H, W, C) on channels and encode."""

  encoder: Mapping[str, Any]
  use_token_learner: bool = False
  num_tokens: int = 8
  conditioning_type: str = "none"
  obs_stack_keys: Sequence[str] = ("image_.*", "depth_.*")
  task_stack_keys: Sequence[str] = ()
  task_film_keys: Sequence[str] = ()
  proper_pad_mask: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, observations: Mapping[str, Any], tasks: Optional[Mapping[str, Any]] = None,
               train: bool = True) -> Optional[TokenGroup]:
    from mjx_octo.octo.spec import instantiate

    obs_keys = regex_filter(self.obs_stack_keys, sorted(observations.keys()))
    if not obs_keys:
      log.info("ImageTokenizer: no observation matching %s; skipping", self.obs_stack_keys)
      if not self.proper_pad_mask:
        raise ValueError("ImageTokenizer: cannot skip a tokenizer with proper_pad_mask=False")
      return None
    for k in obs_keys:
      if observations[k].ndim != 5:
        raise ValueError(f"observations[{k!r}]: expected (B, T, H, W, C), got "
                         f"{observations[k].shape}")
    x = jnp.concatenate([observations[k] for k in obs_keys], axis=-1)
    if self.task_stack_keys:
      tasks = dict(tasks or {})
      for k in regex_filter(self.task_stack_keys, list(observations.keys())):
        if k not in tasks:  # goal missing: zeros, exactly as the official tokenizer
          tasks[k] = jnp.zeros_like(observations[k][:, 0])
      task_keys = regex_filter(self.task_stack_keys, sorted(tasks.keys()))
      if not task_keys:
        raise ValueError(f"ImageTokenizer: no task input matches {list(self.task_stack_keys)}")
      goal = jnp.concatenate([tasks[k] for k in task_keys], axis=-1)
      goal = jnp.broadcast_to(goal[:, None], (goal.shape[0], x.shape[1], *goal.shape[1:]))
      x = jnp.concatenate([x, goal.astype(x.dtype)], axis=-1)
    if self.task_film_keys:
      raise NotImplementedError("ImageTokenizer.task_film_keys (FiLM) is not supported")
    b, t, h, w, c = x.shape
    enc_cls, enc_name = instantiate(self.encoder, where="ImageTokenizer.encoder",
                                    extra={"dtype": self.dtype})
    tokens = enc_cls(name=f"{enc_name}_0")(x.reshape(b * t, h, w, c), train=train)
    tokens = tokens.reshape(b, t, -1, tokens.shape[-1])
    if self.use_token_learner:
      tokens = TokenLearner(num_tokens=self.num_tokens)(tokens, train=train)
    if self.proper_pad_mask:
      mask = proper_pad_mask(tokens, observations.get("pad_mask_dict"), obs_keys)
    else:
      mask = jnp.ones(tokens.shape[:-1], dtype=bool)
    return TokenGroup(tokens, mask)


def is_precomputed_language(lang: Any) -> bool:
  """True when ``language_instruction`` already holds embeddings instead of token ids."""
  return isinstance(lang, (jax.Array, np.ndarray))


class LanguageTokenizer(nn.Module):
  """T5 encoder over token ids, or precomputed embeddings passed through unchanged.

  ``tasks["language_instruction"]`` is either ``{"input_ids", "attention_mask"}`` (run T5 here) or
  an array (B, n, d) / (B, d) of embeddings (use as is; see ``OctoModel.encode_tasks``). With
  ``finetune_encoder=False`` the output is stop-gradiented, so precomputing is exact.
  """

  encoder: Optional[str] = None
  finetune_encoder: bool = False
  proper_pad_mask: bool = True
  t5_config: Any = None  # resolved by the builder from `encoder` (not part of the official config)

  def setup(self) -> None:
    if self.encoder is not None:
      from mjx_octo.octo.hf_config import make_t5_encoder
      self.hf_model = make_t5_encoder(self.encoder, self.t5_config)

  def encode(self, input_ids: jax.Array, attention_mask: jax.Array) -> jax.Array:
    """T5 last_hidden_state (B, L, d_model)."""
    if self.encoder is None:
      raise ValueError("LanguageTokenizer: got token ids but no `encoder` is configured")
    return self.hf_model(jnp.asarray(input_ids, jnp.int32), jnp.asarray(attention_mask, jnp.int32))

  def __call__(self, observations: Mapping[str, Any], tasks: Optional[Mapping[str, Any]] = None,
               train: bool = True) -> Optional[TokenGroup]:
    tasks = tasks or {}
    if "language_instruction" not in tasks:
      log.warning("LanguageTokenizer: no language_instruction in tasks; skipping")
      if not self.proper_pad_mask:
        raise ValueError("LanguageTokenizer: cannot skip with proper_pad_mask=False")
      return None
    lang = tasks["language_instruction"]
    if is_precomputed_language(lang):
      tokens = lang[:, None, :] if lang.ndim == 2 else lang
      if self.encoder is not None and self.is_initializing():
        # create the T5 params even when initialised from embeddings: the tree must stay official
        self.encode(jnp.ones((1, 1), jnp.int32), jnp.ones((1, 1), jnp.int32))
    else:
      if not isinstance(lang, Mapping) or "input_ids" not in lang:
        raise ValueError("tasks['language_instruction'] must be {'input_ids', 'attention_mask'} "
                         f"or an embedding array, got {type(lang).__name__}")
      ids = lang["input_ids"]
      am = lang.get("attention_mask", jnp.ones_like(ids))
      tokens = self.encode(ids, am)
    if not self.finetune_encoder:
      tokens = jax.lax.stop_gradient(tokens)
    if self.proper_pad_mask:
      mask = proper_pad_mask(tokens, tasks.get("pad_mask_dict"), ("language_instruction",))
    else:
      mask = jnp.ones(tokens.shape[:-1], dtype=bool)
    return TokenGroup(tokens, mask)


class BinTokenizer(nn.Module):
  """Per-dimension binning of continuous values in [low, high] (uniform) or N(0,1) quantiles."""

  n_bins: int = 256
  bin_type: str = "uniform"
  low: float = 0.0
  high: float = 1.0

  def _thresholds(self) -> jax.Array:
    if self.bin_type == "uniform":
      return jnp.linspace(self.low, self.high, self.n_bins + 1)
    if self.bin_type == "normal":
      return norm.ppf(jnp.linspace(EPS, 1 - EPS, self.n_bins + 1))
    raise ValueError(f"BinTokenizer.bin_type {self.bin_type!r}: expected 'uniform' or 'normal'")

  def __call__(self, inputs: jax.Array) -> jax.Array:
    th = self._thresholds()
    if self.bin_type == "uniform":
      inputs = jnp.clip(inputs, self.low + EPS, self.high - EPS)
    inputs = inputs[..., None]
    one_hot = (inputs < th[1:]) & (inputs >= th[:-1])
    return jnp.argmax(one_hot, axis=-1)

  def decode(self, inputs: jax.Array) -> jax.Array:
    th = self._thresholds()
    centres = (th[1:] + th[:-1]) / 2
    return jnp.sum(jax.nn.one_hot(inputs, self.n_bins) * centres, axis=-1)


class LowdimObsTokenizer(BinTokenizer):
  """Low-dim observations (B, T, d): one token per dimension, raw value or one-hot bin."""

  obs_keys: Sequence[str] = ()
  discretize: bool = False
  proper_pad_mask: bool = True

  def __call__(self, observations: Mapping[str, Any], *unused_args: Any,
               **unused_kwargs: Any) -> Optional[TokenGroup]:
    if not self.obs_keys:
      raise ValueError("LowdimObsTokenizer: obs_keys is empty")
    keys = sorted(observations.keys())
    if not regex_filter(self.obs_keys, keys):
      log.warning("LowdimObsTokenizer: no observation matching %s; skipping", self.obs_keys)
      if not self.proper_pad_mask:
        raise ValueError("LowdimObsTokenizer: cannot skip with proper_pad_mask=False")
      return None
    parts = []
    for pattern in self.obs_keys:
      for k in keys:
        if re.match(pattern, k):
          if observations[k].ndim != 3:
            raise ValueError(f"observations[{k!r}]: LowdimObsTokenizer needs (B, T, d), got "
                             f"{observations[k].shape}")
          parts.append(observations[k])
    x = jnp.concatenate(parts, axis=-1)
    if self.discretize:
      tokens = jax.nn.one_hot(super().__call__(x), self.n_bins)
    else:
      tokens = x[..., None]
    return TokenGroup(tokens.astype(jnp.float32), jnp.ones(tokens.shape[:-1], dtype=bool))
