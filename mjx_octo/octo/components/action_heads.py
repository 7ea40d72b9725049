"""Action heads reading the readout tokens: the diffusion head (Octo 1.5) and regression heads.

DiffusionActionHead sampling runs one ``lax.scan`` over the denoising steps, vectorised over the
batch and an optional ``sample_shape``. The random draws are the official ones, in the official
order: ``rng, k = split(rng); x = normal(k, (*S, B, W, H*A))`` then per step
``rng, k = split(rng); z = normal(k, same shape)``. Only the last window step is returned, so only
it is denoised (the other steps never affect it); its draws are the same slice of the full draw.
"""

from __future__ import annotations

import logging
from typing import Any, Mapping, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mjx_octo.octo.components.base import TokenGroup
from mjx_octo.octo.components.diffusion import ScoreActor, cosine_beta_schedule
from mjx_octo.octo.components.transformer import MAPHead

log = logging.getLogger(__name__)


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
  mask = jnp.broadcast_to(mask, x.shape).astype(x.dtype)
  return jnp.mean(x * mask) / jnp.clip(jnp.mean(mask), 1e-5, None)


def continuous_loss(pred: jax.Array, target: jax.Array, mask: jax.Array,
                    loss_type: str = "mse") -> tuple[jax.Array, dict[str, jax.Array]]:
  if loss_type == "mse":
    loss = jnp.square(pred - target)
  elif loss_type == "l1":
    loss = jnp.abs(pred - target)
  else:
    raise ValueError(f"loss_type {loss_type!r}: expected 'mse' or 'l1'")
  loss = masked_mean(loss, mask)
  mse = masked_mean(jnp.square(pred - target), mask)
  return loss, {"loss": loss, "mse": mse}


def _readout(tokens: Mapping[str, TokenGroup], key: str) -> TokenGroup:
  if key not in tokens:
    raise KeyError(f"action head: readout_key {key!r} not in transformer outputs "
                   f"({sorted(tokens)})")
  group = tokens[key]
  if group.tokens.ndim != 4:
    raise ValueError(f"{key}: expected tokens (B, W, n, D), got {group.tokens.shape}")
  return group


class DiffusionActionHead(nn.Module):
  """DDPM head: eps-prediction MLP-ResNet conditioned on the mean readout embedding."""

  readout_key: str
  use_map: bool = False
  action_horizon: int = 1
  action_dim: int = 7
  max_action: float = 5.0
  loss_type: str = "mse"
  time_dim: int = 32
  num_blocks: int = 3
  dropout_rate: float = 0.0
  hidden_dim: int = 256
  use_layer_norm: bool = True
  diffusion_steps: int = 20
  n_diffusion_samples: int = 1

  def setup(self) -> None:
    if self.use_map:
      self.map_head = MAPHead()
    self.diffusion_model = ScoreActor(self.action_dim * self.action_horizon,
                                      time_dim=self.time_dim, num_blocks=self.num_blocks,
                                      dropout_rate=self.dropout_rate, hidden_dim=self.hidden_dim,
                                      use_layer_norm=self.use_layer_norm)
    self.betas = cosine_beta_schedule(self.diffusion_steps)
    self.alphas = 1 - self.betas
    self.alpha_hats = jnp.cumprod(self.alphas)

  def embed(self, transformer_outputs: Mapping[str, TokenGroup], train: bool = False) -> jax.Array:
    """(B, W, D) conditioning: mean over readout tokens (or MAP pooling)."""
    group = _readout(transformer_outputs, self.readout_key)
    if self.use_map:
      return self.map_head(group, train=train)[:, :, 0]
    return group.tokens.astype(jnp.float32).mean(axis=-2)

  def denoise(self, embeddings: jax.Array, noisy_actions: jax.Array, time: jax.Array,
              train: bool = False) -> jax.Array:
    """eps prediction for flat noisy actions (..., H*A) at integer time (..., 1)."""
    return self.diffusion_model(embeddings, noisy_actions, time, train=train)

  def __call__(self, transformer_outputs: Mapping[str, TokenGroup],
               time: Optional[jax.Array] = None, noisy_actions: Optional[jax.Array] = None,
               train: bool = True) -> jax.Array:
    """One denoiser pass: pred_eps (..., B, W, H*A)."""
    emb = self.embed(transformer_outputs, train=train)
    if time is None or noisy_actions is None:
      if not self.is_initializing():
        raise ValueError("DiffusionActionHead: pass time and noisy_actions")
      time = jnp.zeros((*emb.shape[:2], 1), jnp.float32)
      noisy_actions = jnp.zeros((*emb.shape[:2], self.action_dim * self.action_horizon),
                                jnp.float32)
    return self.denoise(emb, noisy_actions, time, train=train)

  def loss(self, transformer_outputs: Mapping[str, TokenGroup], actions: jax.Array,
           timestep_pad_mask: jax.Array, action_pad_mask: jax.Array, train: bool = True,
           rng: Optional[jax.Array] = None) -> tuple[jax.Array, dict[str, jax.Array]]:
    """eps-MSE on actions (B, W, H, A); padded timesteps / action dims do not count.

    ``rng`` defaults to the "dropout" stream, as in the official code.
    """
    b, w = timestep_pad_mask.shape
    flat = jnp.clip(actions.reshape(b, w, -1), -self.max_action, self.max_action)
    rng = self.make_rng("dropout") if rng is None else rng
    time_key, noise_key = jax.random.split(rng)
    time = jax.random.randint(time_key, (self.n_diffusion_samples, b, w, 1), 0,
                              self.diffusion_steps)
    noise = jax.random.normal(noise_key, (self.n_diffusion_samples,) + flat.shape)
    ahat = self.alpha_hats[time]
    noisy = jnp.sqrt(ahat) * flat[None] + jnp.sqrt(1 - ahat) * noise
    pred = self(transformer_outputs, time=time, noisy_actions=noisy, train=train)
    mask = timestep_pad_mask[:, :, None, None] & action_pad_mask.astype(bool)
    mask = mask.reshape(b, w, -1)[None]
    loss, metrics = continuous_loss(pred, noise, mask, loss_type=self.loss_type)
    return loss * self.action_dim, {k: v * self.action_dim for k, v in metrics.items()}

  def predict_action(self, transformer_outputs: Mapping[str, TokenGroup],
                     rng: Optional[jax.Array] = None, train: bool = False,
                     embodiment_action_dim: Optional[int] = None, *args: Any,
                     sample_shape: Sequence[int] = (), noise: Optional[tuple] = None,
                     return_trace: bool = False, clip_x0: Optional[float] = None,
                     **kwargs: Any) -> Any:
    """Sample actions for the last window step: (*sample_shape, B, horizon, action_dim).

    ``noise=(x_init, z)`` replaces the random draws: ``x_init`` (*S, B, [W,] H*A) and ``z``
    (steps, *S, B, [W,] H*A); with W present the last step is used. ``return_trace`` also returns
    x before each step and the final x (steps+1, ...) and each step's eps (steps, ...).

    ``clip_x0=None`` is the official update, ``x <- (x - (1-a)/sqrt(1-a_hat) eps) / sqrt(a)``.
    At the first step (beta 0.999) that multiplies any eps error by ~32, so a head that has not
    yet learnt eps = x at pure noise samples garbage at the +-max_action clip. ``clip_x0=c``
    takes the same step in its posterior form with the predicted x0 clipped to [-c, c] (DDPM's
    ``clip_denoised``, Ho et al. 2020): identical while x0 stays inside, bounded when not.
    """
    sample_shape = tuple(sample_shape)
    emb = self.embed(transformer_outputs, train=train)
    b, w = emb.shape[:2]
    flat_dim = self.action_dim * self.action_horizon
    full = (*sample_shape, b, w, flat_dim)
    steps = jnp.arange(self.diffusion_steps - 1, -1, -1)
    if noise is None:
      if rng is None:
        raise ValueError("DiffusionActionHead.predict_action: pass rng (or noise)")
      rng, key = jax.random.split(rng)
      x0 = jax.random.normal(key, full)[..., -1, :]
      zs = None
    else:
      x0, zs = (jnp.asarray(n, jnp.float32) for n in noise)
      if x0.shape == full:
        x0, zs = x0[..., -1, :], zs[..., -1, :]
      if x0.shape != (*sample_shape, b, flat_dim) or zs.shape != (self.diffusion_steps, *x0.shape):
        raise ValueError(f"noise shapes {x0.shape}, {zs.shape} do not fit sample {full}")
    emb_last = emb[:, -1]
    action_mask = jnp.ones((self.action_horizon, self.action_dim), bool)
    if embodiment_action_dim is not None:
      action_mask = action_mask.at[:, embodiment_action_dim:].set(False)
    flat_mask = action_mask.reshape(-1)
    betas, alphas, alpha_hats = self.betas, self.alphas, self.alpha_hats
    module, variables = self.unbind()

    def step(carry, inputs):
      x, key = carry
      t, z = inputs
      time = jnp.broadcast_to(t, (*x.shape[:-1], 1))
      eps = module.apply(variables, emb_last, x, time, train=train, method="denoise")
      if clip_x0 is None:
        alpha_1 = 1 / jnp.sqrt(alphas[t])
        alpha_2 = (1 - alphas[t]) / jnp.sqrt(1 - alpha_hats[t])
        x_new = alpha_1 * (x - alpha_2 * eps)
      else:
        ah_t = alpha_hats[t]
        ah_prev = jnp.where(t > 0, alpha_hats[jnp.maximum(t - 1, 0)], 1.0)
        x0_hat = jnp.clip((x - jnp.sqrt(1 - ah_t) * eps) / jnp.sqrt(ah_t), -clip_x0, clip_x0)
        x_new = (jnp.sqrt(ah_prev) * betas[t] / (1 - ah_t) * x0_hat
                 + jnp.sqrt(alphas[t]) * (1 - ah_prev) / (1 - ah_t) * x)
      if z is None:
        key, zkey = jax.random.split(key)
        z = jax.random.normal(zkey, full)[..., -1, :]
      x_new = x_new + (t > 0) * (jnp.sqrt(betas[t]) * z)
      x_new = jnp.clip(x_new, -self.max_action, self.max_action)
      x_new = jnp.where(flat_mask, x_new, jnp.sqrt(1 - alpha_hats[t]) * z)
      return (x_new, key), ((x, eps) if return_trace else None)

    key0 = rng if rng is not None else jax.random.PRNGKey(0)
    if zs is None:
      (x, _), trace = jax.lax.scan(lambda c, t: step(c, (t, None)), (x0, key0), steps)
    else:
      (x, _), trace = jax.lax.scan(step, (x0, key0), (steps, zs))
    actions = x.reshape(*x.shape[:-1], self.action_horizon, self.action_dim)
    if return_trace:
      xs, eps = trace
      return actions, {"x": jnp.concatenate([xs, x[None]], axis=0), "eps": eps}
    return actions


class ContinuousActionHead(nn.Module):
  """Regression head: tanh-squashed linear map of the readout embedding to the action chunk."""

  readout_key: str
  use_map: bool = False
  action_horizon: int = 1
  action_dim: int = 7
  max_action: float = 5.0
  loss_type: str = "mse"

  def setup(self) -> None:
    if self.use_map:
      self.map_head = MAPHead()
    self.mean_proj = nn.Dense(self.action_horizon * self.action_dim)

  def __call__(self, transformer_outputs: Mapping[str, TokenGroup],
               train: bool = True) -> jax.Array:
    group = _readout(transformer_outputs, self.readout_key)
    if self.use_map:
      emb = self.map_head(group, train=train)[:, :, 0]
    else:
      emb = group.tokens.astype(jnp.float32).mean(axis=-2)
    mean = self.mean_proj(emb)
    mean = mean.reshape(*mean.shape[:2], self.action_horizon, self.action_dim)
    return jnp.tanh(mean / self.max_action) * self.max_action

  def loss(self, transformer_outputs: Mapping[str, TokenGroup], actions: jax.Array,
           timestep_pad_mask: jax.Array, action_pad_mask: jax.Array, train: bool = True,
           rng: Optional[jax.Array] = None) -> tuple[jax.Array, dict[str, jax.Array]]:
    mean = self(transformer_outputs, train=train)
    mask = timestep_pad_mask[:, :, None, None] & action_pad_mask.astype(bool)
    loss, metrics = continuous_loss(mean, actions, mask, loss_type=self.loss_type)
    return loss * self.action_dim, {k: v * self.action_dim for k, v in metrics.items()}

  def predict_action(self, transformer_outputs: Mapping[str, TokenGroup], rng: Any = None,
                     train: bool = False, *args: Any, sample_shape: Sequence[int] = (),
                     **kwargs: Any) -> jax.Array:
    mean = self(transformer_outputs, train=train)[:, -1]
    return jnp.broadcast_to(mean, tuple(sample_shape) + mean.shape)


class MSEActionHead(ContinuousActionHead):
  max_action: float = 5.0
  loss_type: str = "mse"
  use_map: bool = True


class L1ActionHead(ContinuousActionHead):
  max_action: float = 5.0
  loss_type: str = "l1"
  use_map: bool = True
