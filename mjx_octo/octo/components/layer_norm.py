"""A LayerNorm with a hand-written backward pass, for the transformer's bf16 training step.

The b256 octo-base step's profile (bench/hlo_fusions.py, 2026-12-24, docs/BENCHMARKS.md) charges
~45 ms of its ~315 ms to the backward passes of the blocks' two LayerNorms: XLA differentiates
flax's LayerNorm into f32 copies of the (B, N, D) activations, transposed to a batch-minor layout
and reduced there. This one saves the input with its per-token mean and 1/std and writes the
gradient as three reductions (over the width for the input's gradient, over batch and tokens for
scale and bias), so the step holds fewer full-size f32 tensors. Same parameters (``scale``,
``bias``) and the same forward as ``flax.linen.LayerNorm`` up to rounding; the class keeps the name
``LayerNorm`` so that flax names its instances ``LayerNorm_0``, ``LayerNorm_1`` as before.

Opt-in for now (``MJX_OCTO_LAYER_NORM=fused``), until a GPU run says whether it is faster.
"""

from __future__ import annotations

import os
from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

LAYER_NORM_ENV = "MJX_OCTO_LAYER_NORM"
LAYER_NORM_IMPLS = ("flax", "fused")


def layer_norm_impl() -> str:
  """The LayerNorm the transformer blocks use: $MJX_OCTO_LAYER_NORM, 'flax' when unset."""
  impl = os.environ.get(LAYER_NORM_ENV, "flax") or "flax"
  if impl not in LAYER_NORM_IMPLS:
    raise ValueError(f"${LAYER_NORM_ENV}={impl!r}: expected one of {LAYER_NORM_IMPLS}")
  return impl


def _stats(x: jax.Array, eps: float) -> tuple[jax.Array, jax.Array, jax.Array]:
  xf = x.astype(jnp.float32)
  mean = jnp.mean(xf, axis=-1, keepdims=True)
  centred = xf - mean
  rstd = jax.lax.rsqrt(jnp.mean(centred * centred, axis=-1, keepdims=True) + eps)
  return centred, mean, rstd


def _forward(x, scale, bias, eps, out_dtype):
  centred, mean, rstd = _stats(x, eps)
  y = centred * rstd * scale.astype(jnp.float32) + bias.astype(jnp.float32)
  return y.astype(out_dtype), (x, mean, rstd, scale, bias)


@partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _layer_norm(x, scale, bias, eps, out_dtype):
  return _forward(x, scale, bias, eps, out_dtype)[0]


def _layer_norm_fwd(x, scale, bias, eps, out_dtype):
  return _forward(x, scale, bias, eps, out_dtype)


def _layer_norm_bwd(eps, out_dtype, residuals, g):
  del eps, out_dtype
  x, mean, rstd, scale, bias = residuals
  width = x.shape[-1]
  xhat = (x.astype(jnp.float32) - mean) * rstd
  gf = g.astype(jnp.float32)
  gs = gf * scale.astype(jnp.float32)
  dx = rstd * (gs - jnp.mean(gs, axis=-1, keepdims=True)
               - xhat * jnp.mean(gs * xhat, axis=-1, keepdims=True))
  flat_g, flat_xhat = gf.reshape(-1, width), xhat.reshape(-1, width)
  dscale = jnp.sum(flat_g * flat_xhat, axis=0).astype(scale.dtype)
  dbias = jnp.sum(flat_g, axis=0).astype(bias.dtype)
  return dx.astype(x.dtype), dscale, dbias


_layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)


class LayerNorm(nn.Module):
  """Normalises the last axis in f32; returns ``dtype`` (as flax: x and params promoted if None)."""

  epsilon: float = 1e-6
  dtype: Any = None
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    width = x.shape[-1]
    scale = self.param("scale", nn.initializers.ones, (width,), self.param_dtype)
    bias = self.param("bias", nn.initializers.zeros, (width,), self.param_dtype)
    dtype = jnp.dtype(self.dtype or jnp.result_type(x, scale))
    return _layer_norm(x, scale, bias, float(self.epsilon), dtype)
