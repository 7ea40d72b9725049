"""Diffusion denoiser pieces: cosine beta schedule, learnable Fourier time features, MLP-ResNet.

Param names follow the official ScoreActor: ``time_preprocess/kernel`` (time_dim/2, 1),
``cond_encoder/Dense_{0,1}``, ``reverse_network/{Dense_0, MLPResNetBlock_i/{LayerNorm_0, Dense_0,
Dense_1}, Dense_1}``. Time is the raw integer step (0..steps-1), not normalised.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

default_init = nn.initializers.xavier_uniform


def cosine_beta_schedule(timesteps: int, s: float = 0.008) -> jax.Array:
  """Nichol & Dhariwal cosine schedule, float32 like the official code, betas clipped at 0.999."""
  t = jnp.linspace(0, timesteps, timesteps + 1) / timesteps
  alphas_cumprod = jnp.cos((t + s) / (1 + s) * jnp.pi * 0.5) ** 2
  alphas_cumprod = alphas_cumprod / alphas_cumprod[0]
  betas = 1 - (alphas_cumprod[1:] / alphas_cumprod[:-1])
  return jnp.clip(betas, 0, 0.999)


class FourierFeatures(nn.Module):
  """[cos(2 pi t W^T), sin(2 pi t W^T)] with learnable W (output_size/2, in)."""

  output_size: int
  learnable: bool = True

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    x = x.astype(jnp.float32)
    if self.learnable:
      w = self.param("kernel", nn.initializers.normal(0.2),
                     (self.output_size // 2, x.shape[-1]), jnp.float32)
      f = 2 * jnp.pi * x @ w.T
    else:
      half = self.output_size // 2
      f = x * jnp.exp(jnp.arange(half) * -(jnp.log(10000.0) / (half - 1)))
    return jnp.concatenate([jnp.cos(f), jnp.sin(f)], axis=-1)


class MLP(nn.Module):
  hidden_dims: Sequence[int]
  activation: Callable = nn.swish
  activate_final: bool = False
  use_layer_norm: bool = False
  dropout_rate: Optional[float] = None

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    for i, size in enumerate(self.hidden_dims):
      x = nn.Dense(size, kernel_init=default_init())(x)
      if i + 1 < len(self.hidden_dims) or self.activate_final:
        if self.dropout_rate:
          x = nn.Dropout(rate=self.dropout_rate)(x, deterministic=not train)
        if self.use_layer_norm:
          x = nn.LayerNorm()(x)
        x = self.activation(x)
    return x


class MLPResNetBlock(nn.Module):
  features: int
  act: Callable
  dropout_rate: Optional[float] = None
  use_layer_norm: bool = False

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    residual = x
    if self.dropout_rate:
      x = nn.Dropout(rate=self.dropout_rate)(x, deterministic=not train)
    if self.use_layer_norm:
      x = nn.LayerNorm()(x)
    x = nn.Dense(self.features * 4)(x)
    x = self.act(x)
    x = nn.Dense(self.features)(x)
    if residual.shape != x.shape:
      residual = nn.Dense(self.features)(residual)
    return residual + x


class MLPResNet(nn.Module):
  num_blocks: int
  out_dim: int
  dropout_rate: Optional[float] = None
  use_layer_norm: bool = False
  hidden_dim: int = 256
  activation: Callable = nn.swish

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    x = nn.Dense(self.hidden_dim, kernel_init=default_init())(x)
    for _ in range(self.num_blocks):
      x = MLPResNetBlock(self.hidden_dim, act=self.activation, use_layer_norm=self.use_layer_norm,
                         dropout_rate=self.dropout_rate)(x, train=train)
    x = self.activation(x)
    return nn.Dense(self.out_dim, kernel_init=default_init())(x)


class ScoreActor(nn.Module):
  """eps(x_t, t | obs): cond = MLP(Fourier(t)); eps = MLPResNet([cond, obs, x_t])."""

  out_dim: int
  time_dim: int = 32
  num_blocks: int = 3
  dropout_rate: Optional[float] = None
  hidden_dim: int = 256
  use_layer_norm: bool = True

  def setup(self) -> None:
    self.time_preprocess = FourierFeatures(self.time_dim, learnable=True)
    self.cond_encoder = MLP((2 * self.time_dim, self.time_dim))
    self.reverse_network = MLPResNet(self.num_blocks, self.out_dim, dropout_rate=self.dropout_rate,
                                     hidden_dim=self.hidden_dim,
                                     use_layer_norm=self.use_layer_norm)

  def __call__(self, obs_enc: jax.Array, actions: jax.Array, time: jax.Array,
               train: bool = False) -> jax.Array:
    """obs_enc (..., D) broadcastable to actions (..., A); time (..., 1)."""
    cond = self.cond_encoder(self.time_preprocess(time), train=train)
    if obs_enc.shape[:-1] != cond.shape[:-1]:
      obs_enc = jnp.broadcast_to(obs_enc, cond.shape[:-1] + obs_enc.shape[-1:])
    x = jnp.concatenate([cond, obs_enc.astype(cond.dtype), actions.astype(cond.dtype)], axis=-1)
    return self.reverse_network(x, train=train)
