"""Dataset frames -> the model's input size: ONE function for the train step and the eval policy.

The dataset is rendered at its own sizes (256x256 overhead, 128x128 wrist); a model's input
sizes are fixed by its ``example_batch`` (they set its token counts). Both the jitted train step
(before augmentation) and ``OctoPolicy`` (on the rendered frames) call ``resize_images``, so a
policy sees exactly the preprocessing it was trained on. Sizes that already match are returned
untouched: no op is added, and the full-resolution (GPU) path is unchanged.

Downscaling by whole factors (256 -> 64) is an area average computed in integers with
round-half-up, so it is bit-identical in any program and on any backend. Other ratios (and
upscaling) use ``jax.image.resize`` bilinear with antialiasing, in float32.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np


class ResizeError(ValueError):
  """Frames that no spatial resize can turn into what the model reads (rank or channels)."""


def _hw(size: Sequence[int]) -> tuple[int, int]:
  h, w = (int(s) for s in tuple(size)[:2])
  if h < 1 or w < 1:
    raise ResizeError(f"resize: target size {tuple(size)} must be positive")
  return h, w


def resize_images(x: jax.Array, size: Sequence[int]) -> jax.Array:
  """``(..., H, W, C)`` frames -> ``(..., h, w, C)``, same dtype (uint8 stays uint8).

  ``size`` is ``(h, w)`` or ``(h, w, C)``. Identity (the same array) when ``(H, W) == (h, w)``.
  """
  if x.ndim < 3:
    raise ResizeError(f"resize: frames must be (..., H, W, C), got shape {tuple(x.shape)}")
  th, tw = _hw(size)
  h, w, c = x.shape[-3:]
  if (h, w) == (th, tw):
    return x
  lead = x.shape[:-3]
  is_int = jnp.issubdtype(x.dtype, jnp.integer)
  if h % th == 0 and w % tw == 0:  # whole-factor downscale: area average
    fh, fw = h // th, w // tw
    blocks = x.reshape(*lead, th, fh, tw, fw, c)
    if is_int:
      n = fh * fw
      # uint8 blocks of <= 256 pixels sum in uint16 (4x faster than int32 on CPU); one axis at
      # a time, which XLA reduces faster than both at once.
      acc = jnp.uint16 if x.dtype == jnp.uint8 and n * 255 + n // 2 <= 65535 else jnp.int32
      s = blocks.astype(acc).sum(axis=-2, dtype=acc).sum(axis=-3, dtype=acc)
      return ((s + n // 2) // n).astype(x.dtype)  # exact: round half up, in integers
    return blocks.mean(axis=(-4, -2), dtype=jnp.float32).astype(x.dtype)
  y = jax.image.resize(x.astype(jnp.float32), (*lead, th, tw, c), method="linear",
                       antialias=True)
  if is_int:
    info = jnp.iinfo(x.dtype)
    y = jnp.clip(jnp.round(y), info.min, info.max)
  return y.astype(x.dtype)


def resize_cameras(images: Mapping[str, jax.Array],
                   sizes: Mapping[str, Sequence[int]] | None) -> dict[str, jax.Array]:
  """``resize_images`` per camera key; keys without a size (or ``sizes=None``) pass through."""
  if not sizes:
    return dict(images)
  return {k: resize_images(v, sizes[k]) if k in sizes else v for k, v in images.items()}


def image_sizes_of(example_batch: Mapping[str, Any]) -> dict[str, tuple[int, int, int]]:
  """{"image_<cam>": (H, W, C)} the model reads, from its example batch ((B, T, H, W, C))."""
  obs = example_batch["observation"]
  return {k: tuple(int(d) for d in np.shape(v)[2:]) for k, v in obs.items()
          if k.startswith("image_")}


def check_resizable(key: str, frames: Sequence[int], model: Sequence[int], where: str) -> None:
  """Raise ``ResizeError`` unless ``frames`` (H, W, C) can be resized to ``model`` (h, w, c)."""
  frames, model = tuple(frames), tuple(model)
  if len(frames) != 3 or len(model) != 3:
    raise ResizeError(f"{where}: {key} frames are {frames} but the model reads {model}; both "
                      "must be (H, W, C) images")
  if frames[-1] != model[-1]:
    raise ResizeError(f"{where}: {key} frames have {frames[-1]} channels {frames} but the model "
                      f"reads {model[-1]} {model}; resizing changes only height and width")


def describe(key: str, frames: Sequence[int], model: Sequence[int],
             source: str = "dataset") -> str:
  """One log line: ``dataset 256x256 → model 64x64 for primary``."""
  cam = key.removeprefix("image_")
  a, b = f"{frames[0]}x{frames[1]}", f"{model[0]}x{model[1]}"
  if tuple(frames[:2]) == tuple(model[:2]):
    return f"{source} {a} = model {b} for {cam} (no resize)"
  return f"{source} {a} → model {b} for {cam}"
