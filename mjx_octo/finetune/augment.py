"""Image augmentation inside the jitted train step, one key per example.

Octo's finetuning recipe: a random resized crop (scale 0.8-1, aspect 0.9-1.1) on the
primary camera, then brightness, contrast, saturation and hue jitter on every camera,
each clipped to [0, 1]. One draw per example is shared by all frames of its window,
so the history stays a consistent view. Saturation and hue are one 3x3 colour
matrix in YIQ space (a scale and a rotation of the chroma plane) rather than tf's
HSV round trip: the same family of changes, with no branches, at matmul cost.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_octo.finetune.config import AugmentConfig

_RGB_TO_YIQ = np.array([[0.299, 0.587, 0.114],
                        [0.596, -0.274, -0.322],
                        [0.211, -0.523, 0.312]], np.float32)
_YIQ_TO_RGB = np.linalg.inv(_RGB_TO_YIQ).astype(np.float32)


def _interp(x: jax.Array, coords: jax.Array, axis: int) -> jax.Array:
  """Linear interpolation of ``x`` at fractional pixel ``coords`` along ``axis``."""
  n = x.shape[axis]
  c = jnp.clip(coords, 0.0, n - 1.0)
  lo = jnp.floor(c).astype(jnp.int32)
  hi = jnp.minimum(lo + 1, n - 1)
  w = c - lo
  shape = [1] * x.ndim
  shape[axis] = -1
  w = w.reshape(shape)
  return jnp.take(x, lo, axis=axis) * (1.0 - w) + jnp.take(x, hi, axis=axis) * w


def random_resized_crop(key: jax.Array, img: jax.Array, scale: Sequence[float],
                        ratio: Sequence[float]) -> jax.Array:
  """Crop a random box of area ``scale`` and aspect ``ratio``, resize back (bilinear).

  ``img``: (T, H, W, C) float; the same box for all T frames.
  """
  _, h, w, _ = img.shape
  ks, kr, ky, kx = jax.random.split(key, 4)
  area = jax.random.uniform(ks, (), minval=scale[0], maxval=scale[1])
  log_r = jax.random.uniform(kr, (), minval=math.log(ratio[0]), maxval=math.log(ratio[1]))
  r = jnp.exp(log_r)
  ch = jnp.minimum(jnp.sqrt(area / r), 1.0)  # box height, fraction of the image
  cw = jnp.minimum(jnp.sqrt(area * r), 1.0)
  y0 = jax.random.uniform(ky, ()) * (1.0 - ch)
  x0 = jax.random.uniform(kx, ()) * (1.0 - cw)
  ys = (y0 + (jnp.arange(h) + 0.5) / h * ch) * h - 0.5  # source pixel centres
  xs = (x0 + (jnp.arange(w) + 0.5) / w * cw) * w - 0.5
  return _interp(_interp(img, ys, axis=1), xs, axis=2)


def color_jitter(key: jax.Array, img: jax.Array, cfg: AugmentConfig) -> jax.Array:
  """Brightness, contrast, saturation, hue; ``img`` (T, H, W, 3) in [0, 1]."""
  kb, kc, ks, kh = jax.random.split(key, 4)
  b = jax.random.uniform(kb, (), minval=-cfg.brightness, maxval=cfg.brightness)
  img = jnp.clip(img + b, 0.0, 1.0)
  c = jax.random.uniform(kc, (), minval=cfg.contrast[0], maxval=cfg.contrast[1])
  mean = img.mean(axis=(1, 2), keepdims=True)  # per frame and channel, as tf.adjust_contrast
  img = jnp.clip((img - mean) * c + mean, 0.0, 1.0)
  s = jax.random.uniform(ks, (), minval=cfg.saturation[0], maxval=cfg.saturation[1])
  theta = 2.0 * jnp.pi * jax.random.uniform(kh, (), minval=-cfg.hue, maxval=cfg.hue)
  cos, sin = s * jnp.cos(theta), s * jnp.sin(theta)
  chroma = jnp.array([[1.0, 0.0, 0.0], [0.0, cos, -sin], [0.0, sin, cos]])
  m = jnp.asarray(_YIQ_TO_RGB) @ chroma @ jnp.asarray(_RGB_TO_YIQ)
  return jnp.clip(jnp.einsum("...c,dc->...d", img, m), 0.0, 1.0)


def augment_images(key: jax.Array, images: Mapping[str, jax.Array], cfg: AugmentConfig,
                   crop_keys: Sequence[str] = ("image_primary",)) -> dict[str, jax.Array]:
  """Augment {camera: (B, T, H, W, 3) uint8}; per-example keys, uint8 out."""
  if not cfg.enabled:
    return dict(images)
  out = {}
  for i, (name, x) in enumerate(sorted(images.items())):
    keys = jax.random.split(jax.random.fold_in(key, i), x.shape[0])
    crop = name in crop_keys

    def one(k, img, crop=crop):
      kc, kj = jax.random.split(k)
      img = img.astype(jnp.float32) / 255.0
      if crop:
        img = random_resized_crop(kc, img, cfg.crop_scale, cfg.crop_ratio)
      img = color_jitter(kj, img, cfg)
      return jnp.round(img * 255.0).astype(jnp.uint8)

    out[name] = jax.vmap(one)(keys, x)
  return out
