"""The diffusion head's two updates: the official one, and the one with the predicted x0 clipped.

A point-mass action distribution has a known exact eps. A learnt denoiser is close to it in
distribution and bounded off it (an MLP with layer norms cannot follow eps out to |x| ~ 5):
octo's update multiplies a small bias by ~32 at the first (beta = 0.999) step, lands at the
+-max_action clip, far off distribution, and the bounded eps never brings it back. The
clipped posterior step keeps x in distribution. This is what a fresh head trained for a few
thousand steps does (docs/FINETUNE.md), and why eval samples with ``clip_x0``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_octo.octo.components.action_heads import DiffusionActionHead
from mjx_octo.octo.components.base import TokenGroup

from octo_ref import model, nest, npz  # noqa: F401 (model, npz: fixtures)

HORIZON, DIM = 2, 3
TARGET = np.linspace(-0.8, 0.8, HORIZON * DIM).astype(np.float32)  # normalised actions


class PointMassHead(DiffusionActionHead):
  """eps for data that is always TARGET, plus a bias ``err``, bounded by ``bound`` (a learnt head)."""

  err: float = 0.0
  bound: float = 1e9

  def denoise(self, embeddings, noisy_actions, time, train=False):
    ah = self.alpha_hats[time[..., 0]][..., None]
    exact = (noisy_actions - jnp.sqrt(ah) * TARGET) / jnp.sqrt(1 - ah)
    return jnp.clip(exact + self.err, -self.bound, self.bound)


def sample(err: float, clip_x0: float | None, bound: float = 1e9, batch: int = 64) -> np.ndarray:
  head = PointMassHead(readout_key="readout_action", action_horizon=HORIZON, action_dim=DIM,
                       err=err, bound=bound)
  outputs = {"readout_action": TokenGroup.create(jnp.zeros((batch, 1, 1, 8)))}
  kwargs = {} if clip_x0 is None else {"clip_x0": clip_x0}
  out = head.apply({"params": {}}, outputs, rng=jax.random.PRNGKey(0), method="predict_action",
                   **kwargs)
  return np.asarray(out).reshape(batch, -1)


def test_exact_denoiser_recovers_the_data_with_both_updates():
  for clip in (None, 5.0):
    np.testing.assert_allclose(sample(0.0, clip), np.broadcast_to(TARGET, (64, 6)), atol=0.1)


def rms_error(x: np.ndarray) -> float:
  return float(np.sqrt(((x - TARGET) ** 2).mean()))


def test_exact_denoiser_recovers_even_from_the_clip():
  """An exact eps (unbounded) pulls any x back: the first step's blow-up alone is harmless."""
  assert rms_error(sample(0.2, None)) < 0.05 and rms_error(sample(0.2, 5.0)) < 0.05


def test_bounded_biased_denoiser_breaks_the_official_update_not_the_clipped_one():
  official, clipped = sample(0.1, None, bound=2.0), sample(0.1, 5.0, bound=2.0)
  assert rms_error(official) > 1.5, rms_error(official)
  assert rms_error(clipped) < 0.5, rms_error(clipped)
  assert rms_error(sample(0.0, 5.0, bound=2.0)) < rms_error(sample(0.0, None, bound=2.0))


def test_unclipped_posterior_form_is_the_official_update(model, npz):
  """clip_x0 = inf is the same step written as a posterior: the official samples, to float error."""
  obs, tasks = nest(npz, "inputs.observation"), nest(npz, "inputs.task_lang")
  noise = (npz["diffusion.noise_init"], npz["diffusion.z"])
  official = model.sample_actions(obs, tasks, noise=noise)
  posterior = model.sample_actions(obs, tasks, noise=noise, clip_x0=1e30)
  np.testing.assert_allclose(np.asarray(posterior), np.asarray(official), atol=5e-5)
  np.testing.assert_allclose(np.asarray(official), npz["lang.sample_actions.normalized"],
                             atol=5e-4, rtol=5e-4)
