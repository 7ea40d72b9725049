"""A held-out loss: the Octo loss on fixed windows of demos the model never trains on.

The train loss is one noisy batch, on frames the model has seen, so it drops as a
small dataset is memorised (the 100-demo CPU run's loss was lower than the
1000-demo run's, and its success far lower). The val loss reads demos the run
never samples: the last ``--val-episodes`` of the dataset (held out of training)
or a separate ``--val-dataset``. Its windows, diffusion noise and timesteps are
fixed for the run, there is no augmentation and no dropout, so two rows of
``val_loss`` differ only because the params did.

It is still not the closed-loop success rate (docs/FINDINGS.md); it tells
memorising from generalising, which the train loss cannot.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from mjx_octo.finetune import parallel
from mjx_octo.finetune.data import (DemoArrays, DeviceData, FrameIndex, assemble_batch,
                                    frame_index, gather_frames, normalize_actions,
                                    normalized_proprio, window_index_at)
from mjx_octo.finetune.optim import merge_frozen
from mjx_octo.finetune.resize import resize_cameras
from mjx_octo.finetune.step import broadcast_tasks, octo_loss

# The val noise key: the run seed's key at a step no run reaches (int32 max), so no train
# step's keys (``step_keys``: split(fold_in(rng, step))) can equal it.
VAL_KEY_STEP = 2**31 - 1


class ValSplitError(ValueError):
  """A held-out split that cannot be made (too many episodes held out, ...)."""


def hold_out(arrays: DemoArrays, num_episodes: int, where: str) -> tuple[DemoArrays, DemoArrays]:
  """(train, val): the last ``num_episodes`` episodes become val and leave the train support.

  Both views share the frame arrays (memmaps stay memmaps); only the episode lists
  differ, so the train sampler never draws a val frame. The action statistics stay
  those of the whole dataset: they are the normalisation the exported model ships.
  """
  n_ep = len(arrays.episode_starts)
  if not 1 <= num_episodes < n_ep:
    raise ValSplitError(f"{where}: --val-episodes {num_episodes} must be in [1, {n_ep - 1}] "
                        f"(the dataset has {n_ep} episodes and training needs at least one)")
  cut = n_ep - num_episodes
  train = dataclasses.replace(arrays, episode_starts=arrays.episode_starts[:cut],
                              episode_lengths=arrays.episode_lengths[:cut])
  val = dataclasses.replace(arrays, episode_starts=arrays.episode_starts[cut:],
                            episode_lengths=arrays.episode_lengths[cut:])
  return train, val


def val_frames(support: np.ndarray, num_windows: int, multiple: int) -> np.ndarray:
  """Current frames of the fixed val windows: evenly spread over ``support`` (every frame of
  the val episodes, ``frame_index(...)["frames"]``), ``num_windows`` of them (fewer if there
  are fewer frames), rounded up to a multiple of ``multiple`` (the batch) by repeating frames
  (they then weigh a little more)."""
  n = min(num_windows, support.size)
  n = -(-n // multiple) * multiple
  pick = np.round(np.linspace(0, support.size - 1, n)).astype(np.int64)
  return support[pick]


@dataclasses.dataclass(frozen=True)
class ValSet:
  """The fixed val batch, on the device: (C, B, ...) leaves, C chunks of the train batch."""

  batch: Mapping[str, Any]
  num_windows: int
  num_episodes: int
  num_frames: int
  source: str


def make_val_set(arrays: DemoArrays, mean: np.ndarray, std: np.ndarray, *, num_windows: int,
                 batch_size: int, window: int, horizon: int, mesh: Mesh, source: str,
                 proprio: tuple[np.ndarray, np.ndarray] | None = None) -> ValSet:
  """Gather the val windows once, on the host (they never change), and place them.

  ``proprio`` is the training run's (mean, std): val proprio is normalised as the train's."""
  idx = frame_index(arrays.episode_starts, arrays.episode_lengths, arrays.num_frames)
  index = FrameIndex(*(jnp.asarray(idx[k]) for k in FrameIndex._fields))
  t = val_frames(idx["frames"], num_windows, batch_size)
  wi = jax.device_get(window_index_at(index, jnp.asarray(t, jnp.int32), window, horizon))
  obs = np.asarray(wi.obs)
  images = {k: gather_frames(arr, obs) for k, arr in arrays.images.items()}
  actions = normalize_actions(arrays.actions, mean, std)
  host = DeviceData(index=None, actions=actions, images={},
                    proprio=normalized_proprio(arrays, proprio, "make_val_set"))
  batch = jax.device_get(assemble_batch(host, jax.tree.map(np.asarray, wi), images))
  chunks = len(t) // batch_size
  batch = jax.tree.map(lambda x: np.asarray(x).reshape((chunks, batch_size) + x.shape[1:]),
                       batch)
  placed = jax.tree.map(lambda x: parallel.put_batch(x, mesh, leading=1), batch)
  n_frames = int(np.sum(arrays.episode_lengths))
  return ValSet(placed, len(t), len(arrays.episode_starts), n_frames, source)


def make_val_loss(module: nn.Module, mesh: Mesh, batch_size: int,
                  image_sizes: Mapping[str, Any] | None) -> Callable[..., jax.Array]:
  """Jitted ``val_loss(params, frozen, val_batch, tasks, seed) -> mean loss`` over the chunks.

  The train step's ``octo_loss`` runs with ``train=False`` (no dropout) and the chunk's
  fixed key, and the frames are resized as in training.
  """

  def one(params, tasks, key, chunk):
    chunk = parallel.constrain_batch(chunk, mesh)
    obs = dict(chunk["observation"])
    cams = {k: v for k, v in obs.items() if k.startswith("image_")}
    obs.update(resize_cameras(cams, image_sizes))
    loss, _ = octo_loss(module, params, {**chunk, "observation": obs}, tasks, key, train=False)
    return loss

  def val_loss(params, frozen, val_batch, tasks, seed):
    full = merge_frozen(params, frozen)
    tasks_b = broadcast_tasks(tasks, batch_size)
    base = jax.random.fold_in(jax.random.PRNGKey(seed), VAL_KEY_STEP)
    n = jax.tree.leaves(val_batch)[0].shape[0]
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))
    losses = jax.lax.map(lambda kc: one(full, tasks_b, kc[0], kc[1]), (keys, val_batch))
    return jnp.mean(losses)

  return jax.jit(val_loss, out_shardings=parallel.replicated(mesh), static_argnums=(4,))
