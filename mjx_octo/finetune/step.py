"""The jitted train step: sample -> augment -> Octo loss -> grads -> AdamW, end to end on device.

Everything a step needs is an argument (the state, the on-device data, the task
embeddings), so it compiles once, donates the state, and can be fused ``n`` times
into one ``lax.scan`` call. Mixed precision is the module's: built with
``dtype=bfloat16`` (see ``compute_dtype``), stems, projections and transformer
compute in bf16 from the fp32 params, the diffusion head stays fp32, gradients
arrive in fp32, and the optimiser state is fp32.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh

from mjx_octo.finetune import parallel
from mjx_octo.finetune.augment import augment_images
from mjx_octo.finetune.config import AugmentConfig
from mjx_octo.finetune.data import DeviceData, assemble_batch, sample_window_index
from mjx_octo.finetune.optim import TRAINABLE, merge_frozen, param_labels
from mjx_octo.finetune.resize import resize_cameras
from mjx_octo.finetune.state import TrainState, step_keys

Metrics = dict[str, jax.Array]
StepFn = Callable[..., tuple[TrainState, Metrics]]


def compute_dtype(bf16: bool | None) -> Any:
  """bf16 on accelerators unless told otherwise; fp32 on CPU (no bf16 speedup there)."""
  if bf16 is None:
    bf16 = jax.default_backend() != "cpu"
  return jnp.bfloat16 if bf16 else jnp.float32


def attention_supported(impl: str, batch: int, tokens: int, heads: int, head_dim: int,
                        dtype: Any) -> tuple[bool, str]:
  """Whether ``jax.nn.dot_product_attention(implementation=impl)`` compiles, forward and
  backward, at the model's shapes (cuDNN fused attention depends on GPU, dtype and shapes)."""
  if impl == "einsum":
    return True, "einsum"
  q = jax.ShapeDtypeStruct((batch, tokens, heads, head_dim), dtype)
  mask = jax.ShapeDtypeStruct((batch, 1, tokens, tokens), jnp.bool_)

  def f(q, k, v, m):
    return jax.nn.dot_product_attention(q, k, v, mask=m, implementation=impl).astype(
        jnp.float32).sum()

  try:
    jax.jit(jax.grad(f, argnums=(0, 1, 2))).lower(q, q, q, mask).compile()
  except Exception as e:  # noqa: BLE001 - any failure means: do not use it
    return False, f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
  return True, impl


def broadcast_tasks(tasks: Mapping[str, Any], batch_size: int) -> Any:
  """Tasks made once for one instruction (batch 1) -> the train batch."""
  return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch_size,) + x.shape[1:]), tasks)


def octo_loss(module: nn.Module, params: Any, batch: Mapping[str, Any], tasks: Any,
              key: jax.Array, *, train: bool = True) -> tuple[jax.Array, dict[str, Any]]:
  """The official two-stage loss: transformer readouts, then the action head's loss."""
  obs = batch["observation"]
  bound = module.bind({"params": params}, rngs={"dropout": key})
  out = bound.octo_transformer(obs, tasks, obs["timestep_pad_mask"], train=train)
  loss, metrics = bound.heads["action"].loss(out, batch["action"], obs["timestep_pad_mask"],
                                             batch["action_pad_mask"], train=train)
  return jnp.asarray(loss, jnp.float32), metrics


def make_train_step(module: nn.Module, tx: optax.GradientTransformation,
                    schedule: optax.Schedule, *, batch_size: int, window: int, horizon: int,
                    augment: AugmentConfig, mesh: Mesh,
                    frozen_keys: tuple[str, ...],
                    image_sizes: Mapping[str, Any] | None = None) -> StepFn:
  """``train_step(state, frozen, data, tasks, images=None) -> (state, metrics)``, not jitted.

  ``state.params`` holds the trainable params; ``frozen`` (T5, ...) is a separate
  argument, never donated, differentiated or updated, so it costs the step nothing.
  ``images`` ({camera: (B, W, H, W, 3) u8}) are the host-prefetched frames of this
  step; None means gather them from ``data.images`` on the device. ``image_sizes``
  ({camera: (h, w[, c])}, the model's input sizes) resizes the gathered dataset frames
  on the device before augmentation, with the eval policy's function
  (``mjx_octo.finetune.resize``); cameras already at size are untouched.
  """

  def loss_fn(params, frozen, batch, tasks, key):
    full = merge_frozen(params, jax.lax.stop_gradient(frozen))
    return octo_loss(module, full, batch, tasks, key, train=True)

  def train_step(state: TrainState, frozen: Any, data: DeviceData, tasks: Any,
                 images: Mapping[str, jax.Array] | None = None) -> tuple[TrainState, Metrics]:
    k_sample, k_aug, k_model = step_keys(state.rng, state.step)
    wi = parallel.constrain_batch(
        sample_window_index(k_sample, data.index, batch_size, window, horizon), mesh)
    if images is not None:
      images = parallel.constrain_batch(dict(images), mesh)
    batch = parallel.constrain_batch(assemble_batch(data, wi, images), mesh)
    cams = {k: v for k, v in batch["observation"].items() if k.startswith("image_")}
    cams = resize_cameras(cams, image_sizes)
    batch["observation"].update(augment_images(k_aug, cams, augment))
    tasks_b = parallel.constrain_batch(broadcast_tasks(tasks, batch_size), mesh)
    (loss, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        state.params, frozen, batch, tasks_b, k_model)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    labels = jax.tree.leaves(param_labels(grads, frozen_keys))
    trainable = [g for g, lab in zip(jax.tree.leaves(grads), labels) if lab == TRAINABLE]
    metrics = {"loss": loss, "grad_norm": optax.tree.norm(trainable),
               "lr": jnp.asarray(schedule(state.step), jnp.float32)}
    new = state.replace(step=state.step + 1, params=params, opt_state=opt_state)
    return new, metrics

  return train_step


def scan_steps(train_step: StepFn, num: int) -> StepFn:
  """``num`` train steps in one call; metrics gain a leading (num,) axis.

  Host-prefetched ``images`` then carry a leading (num,) axis too.
  """
  def multi(state, frozen, data, tasks, images=None):
    def body(s, imgs):
      return train_step(s, frozen, data, tasks, imgs)
    return jax.lax.scan(body, state, images, length=num)
  return multi


def jit_step(fn: StepFn, mesh: Mesh) -> StepFn:
  """Jit with the state donated (not on CPU, which cannot donate) and outputs replicated."""
  rep = parallel.replicated(mesh)
  donate = (0,) if jax.default_backend() != "cpu" else ()
  return jax.jit(fn, donate_argnums=donate, out_shardings=(rep, rep))
