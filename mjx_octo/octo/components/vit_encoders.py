"""Convolutional image stems in front of the ViT (official names: SmallStem16, SmallStem32, ...).

SmallStem: 4 x [StdConv 3x3 stride 2 pad 1 -> GroupNorm(32, eps 1e-6) -> ReLU], then a
(patch/16)x(patch/16) conv named ``embedding``. A 256^2 image gives a 16x16 grid (256 tokens).
StdConv standardises its kernel per output channel over (kh, kw, in) with the population std and
eps 1e-5 added to the std, every call (the stored param is the raw kernel).
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any


def normalize_images(img: jax.Array, img_norm_type: str = "default") -> jax.Array:
  """uint8 -> float32: [-1, 1] ("default") or ImageNet mean/std ("imagenet")."""
  if img_norm_type == "default":
    return img.astype(jnp.float32) / 127.5 - 1.0
  if img_norm_type == "imagenet":
    img = img.astype(jnp.float32) / 255.0
    if img.shape[-1] % 3:
      raise ValueError(f"imagenet normalisation needs stacked RGB channels, got {img.shape[-1]}")
    reps = img.shape[-1] // 3
    mean = jnp.tile(jnp.array([0.485, 0.456, 0.406]), reps)
    std = jnp.tile(jnp.array([0.229, 0.224, 0.225]), reps)
    return (img - mean) / std
  raise ValueError(f"img_norm_type {img_norm_type!r}: expected 'default' or 'imagenet'")


def weight_standardize(w: jax.Array, axis: Sequence[int], eps: float) -> jax.Array:
  w = w - jnp.mean(w, axis=axis)
  return w / (jnp.std(w, axis=axis) + eps)


class StdConv(nn.Module):
  """Conv with weight standardisation (BiT); params ``kernel`` (HWIO) and ``bias``."""

  features: int
  kernel_size: tuple[int, int]
  strides: tuple[int, int] = (1, 1)
  padding: Any = "SAME"
  use_bias: bool = True
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    kh, kw = self.kernel_size
    kernel = self.param("kernel", nn.initializers.lecun_normal(),
                        (kh, kw, x.shape[-1], self.features), jnp.float32)
    kernel = weight_standardize(kernel, axis=(0, 1, 2), eps=1e-5)
    pad = self.padding
    if isinstance(pad, int):
      pad = ((pad, pad), (pad, pad))
    y = jax.lax.conv_general_dilated(
        x.astype(self.dtype), kernel.astype(self.dtype), window_strides=tuple(self.strides),
        padding=pad, dimension_numbers=("NHWC", "HWIO", "NHWC"))
    if self.use_bias:
      bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
      y = y + bias.astype(self.dtype)
    return y


def _no_film(use_film: bool, cond_var: Any, name: str) -> None:
  if use_film or cond_var is not None:
    raise NotImplementedError(f"{name}: FiLM conditioning (use_film / task_film_keys) is not "
                              "supported by mjx_octo")


class SmallStem(nn.Module):
  """Light conv stem before patchifying (Xiao et al., early convolutions help ViTs)."""

  use_film: bool = False
  patch_size: int = 32
  kernel_sizes: tuple = (3, 3, 3, 3)
  strides: tuple = (2, 2, 2, 2)
  features: tuple = (32, 96, 192, 384)
  padding: tuple = (1, 1, 1, 1)
  num_features: int = 512
  img_norm_type: str = "default"
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, observations: jax.Array, train: bool = True,
               cond_var: Any = None) -> jax.Array:
    _no_film(self.use_film, cond_var, type(self).__name__)
    x = normalize_images(observations, self.img_norm_type)
    for i, (k, s, f, p) in enumerate(zip(self.kernel_sizes, self.strides, self.features,
                                         self.padding)):
      x = StdConv(features=f, kernel_size=(k, k), strides=(s, s), padding=p, dtype=self.dtype,
                  name=f"StdConv_{i}")(x)
      x = nn.GroupNorm(num_groups=32, epsilon=1e-6, dtype=self.dtype, name=f"GroupNorm_{i}")(x)
      x = nn.relu(x)
    p = self.patch_size // 16
    return nn.Conv(features=self.num_features, kernel_size=(p, p), strides=(p, p),
                   padding="VALID", dtype=self.dtype, name="embedding")(x)


class SmallStem16(SmallStem):
  patch_size: int = 16


class SmallStem32(SmallStem):
  patch_size: int = 32


class PatchEncoder(nn.Module):
  """Plain ViT patchify: one (patch x patch) conv named ``embedding``."""

  use_film: bool = False
  patch_size: int = 32
  num_features: int = 512
  img_norm_type: str = "default"
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, observations: jax.Array, train: bool = True,
               cond_var: Any = None) -> jax.Array:
    _no_film(self.use_film, cond_var, type(self).__name__)
    x = normalize_images(observations, self.img_norm_type)
    p = self.patch_size
    return nn.Conv(features=self.num_features, kernel_size=(p, p), strides=(p, p),
                   padding="VALID", dtype=self.dtype, name="embedding")(x)
