"""Resolution decoupling: the dataset stays 256/128, the model reads its own sizes, and the train
step and the eval policy resize a frame to the very same array (one shared function)."""

from __future__ import annotations

import dataclasses
import logging

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mjx_octo.finetune import parallel
from mjx_octo.finetune import step as step_lib
from mjx_octo.finetune.config import AugmentConfig
from mjx_octo.finetune.data import sample_window_index
from mjx_octo.finetune.resize import (ResizeError, check_resizable, image_sizes_of,
                                      resize_cameras, resize_images)
from mjx_octo.finetune.state import create_state, step_keys
from test_finetune_data import make_arrays, place
from test_finetune_e2e import FakeModule

MODEL = {"image_primary": (64, 64, 3), "image_wrist": (32, 32, 3)}


def area_reference(x: np.ndarray, f: int) -> np.ndarray:
  """Box average over f x f blocks, rounded half up (numpy, float64)."""
  *lead, h, w, c = x.shape
  m = x.reshape(*lead, h // f, f, w // f, f, c).astype(np.float64).mean(axis=(-4, -2))
  return np.floor(m + 0.5).astype(np.uint8)


def step_model_inputs(monkeypatch, arrays, batch: int, sizes):
  """(images the model got in one train step, the window frame indices), augmentation off."""
  seen = {}

  def fake_loss(module, params, batch_, tasks, key, *, train=True):
    obs = batch_["observation"]
    for k in ("image_primary", "image_wrist"):
      jax.debug.callback(lambda x, k=k: seen.__setitem__(k, np.asarray(x)), obs[k])
    return jnp.sum(params["w"]) * 0.0, {}

  monkeypatch.setattr(step_lib, "octo_loss", fake_loss)
  mesh = parallel.make_mesh(jax.devices()[:1])
  tx = optax.sgd(0.1)
  fn = step_lib.make_train_step(
      None, tx, lambda s: 0.1, batch_size=batch, window=2, horizon=4,
      augment=dataclasses.replace(AugmentConfig(), enabled=False), mesh=mesh, frozen_keys=(),
      image_sizes=sizes)
  state = create_state({"w": jnp.zeros(1)}, tx, seed=3)
  data = place(arrays)
  jax.block_until_ready(jax.jit(fn)(state, {}, data, {}))
  jax.effects_barrier()
  wi = sample_window_index(step_keys(state.rng, 0)[0], data.index, batch, 2, 4)
  return seen, np.asarray(wi.obs)


def test_step_and_policy_resize_a_frame_identically(monkeypatch):
  from mjx_octo.finetune.policy import OctoPolicy

  arrays = make_arrays(hw=256)  # 256x256 primary, 128x128 wrist: the demo dataset's sizes
  seen, frames = step_model_inputs(monkeypatch, arrays, 8, MODEL)
  assert seen["image_primary"].shape == (8, 2, 64, 64, 3)
  assert seen["image_wrist"].shape == (8, 2, 32, 32, 3)
  assert seen["image_primary"].dtype == np.uint8

  # the policy, fed every dataset frame as one env's first render (the window is that frame)
  n = arrays.num_frames
  pol = OctoPolicy(FakeModule(), {}, {}, np.zeros(7), np.ones(7), window=2, action_horizon=4,
                   action_dim=7, image_shapes=MODEL)
  obs = {"state": np.zeros((n, 20), np.float32), **{k: np.asarray(v)
                                                     for k, v in arrays.images.items()}}
  carry, _ = pol.act(pol.init_carry(n), obs, jax.random.PRNGKey(0))
  for key, f in (("image_primary", 4), ("image_wrist", 4)):
    policy_view = np.asarray(carry["hist"][key])[:, -1]  # (n, h, w, 3)
    np.testing.assert_array_equal(policy_view, area_reference(arrays.images[key], f))
    np.testing.assert_array_equal(seen[key], policy_view[frames])  # bit-identical


def test_same_size_is_the_identity(monkeypatch):
  x = jnp.asarray(np.random.default_rng(0).integers(0, 256, (2, 3, 64, 64, 3), np.uint8))
  assert resize_images(x, (64, 64)) is x
  assert resize_images(x, (64, 64, 3)) is x
  assert jax.make_jaxpr(lambda y: resize_images(y, (64, 64)))(x).eqns == []
  cams = {"image_primary": x}
  assert resize_cameras(cams, {"image_primary": (64, 64, 3)})["image_primary"] is x
  assert resize_cameras(cams, None)["image_primary"] is x
  # in the step: dataset frames already at the model's sizes reach the model untouched
  arrays = make_arrays(hw=64)
  seen, frames = step_model_inputs(monkeypatch, arrays, 4, MODEL)
  np.testing.assert_array_equal(seen["image_primary"], arrays.images["image_primary"][frames])
  np.testing.assert_array_equal(seen["image_wrist"], arrays.images["image_wrist"][frames])


def test_other_ratios_and_errors():
  rng = np.random.default_rng(1)
  x = jnp.asarray(rng.integers(0, 256, (2, 100, 80, 3), np.uint8))
  y = resize_images(x, (64, 48))  # not a whole factor: antialiased bilinear
  assert y.shape == (2, 64, 48, 3) and y.dtype == jnp.uint8
  flat = jnp.full((1, 100, 80, 3), 77, jnp.uint8)
  assert np.all(np.asarray(resize_images(flat, (64, 48))) == 77)
  assert np.all(np.asarray(resize_images(flat[:, :16, :16], (32, 32))) == 77)  # upscale
  f = resize_images(jnp.ones((1, 8, 8, 3), jnp.float32) * 0.5, (4, 4))
  assert f.dtype == jnp.float32 and np.allclose(f, 0.5)
  with pytest.raises(ResizeError, match="frames have 4 channels"):
    check_resizable("image_primary", (256, 256, 4), (64, 64, 3), "here")
  with pytest.raises(ResizeError, match="must be .H, W, C. images"):
    check_resizable("image_primary", (256, 256), (64, 64, 3), "here")
  check_resizable("image_primary", (256, 256, 3), (64, 64, 3), "here")


def test_octo_ft_keeps_the_model_sizes_and_logs_once(caplog):
  from mjx_octo.finetune.config import FinetuneConfig
  from mjx_octo.octo import load_config, make_example_batch
  from train import octo_ft

  arrays = make_arrays(hw=256)
  cfg = FinetuneConfig(model="octo_cpu")
  with caplog.at_level(logging.INFO, logger="octo_ft"):
    config = octo_ft.model_config_for(cfg, load_config("octo_cpu"), arrays, "--model octo_cpu")
  sizes = config["dataset_kwargs"]["frame_transform_kwargs"]["resize_size"]
  assert sizes == {"primary": [64, 64], "wrist": [32, 32]}
  lines = [r.getMessage() for r in caplog.records]
  assert "images: dataset 256x256 → model 64x64 for primary" in lines
  assert "images: dataset 128x128 → model 32x32 for wrist" in lines
  assert image_sizes_of(make_example_batch(config)) == MODEL
  meta = octo_ft.run_meta(cfg, arrays, octo_ft.model_input_shapes(cfg))
  assert meta["image_shapes"] == {"image_primary": [64, 64, 3], "image_wrist": [32, 32, 3]}
  assert meta["dataset_image_shapes"]["image_primary"] == [256, 256, 3]
  # a pretrained checkpoint: its example batch fixes the sizes; only a channel change fails
  batch = make_example_batch(config)
  octo_ft.check_pretrained_cameras(batch, arrays, "--pretrained X")
  batch["observation"]["image_wrist"] = batch["observation"]["image_wrist"][..., :1]
  with pytest.raises(octo_ft.InputMismatch, match="image_wrist frames have 3 channels"):
    octo_ft.check_pretrained_cameras(batch, arrays, "--pretrained X")


def test_octo_cpu_preset_shape():
  """The CPU preset: shipped tiny T5 found by name, 16 + 4 image tokens per step, 90 tokens."""
  from mjx_octo.octo import OctoModel, OctoModule, hf_config, load_config, make_example_batch

  t5 = hf_config.resolve_t5_config("t5-tiny")
  assert (t5.d_model, t5.num_layers, t5.num_heads, t5.vocab_size) == (32, 1, 2, 32128)
  config = load_config("octo_cpu")
  batch = make_example_batch(config)
  assert image_sizes_of(batch) == MODEL
  params = OctoModel.abstract_params(config, batch)
  n = lambda tree: sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))
  t = params["octo_transformer"]
  without_t5 = n(params) - n(t["task_tokenizers_language"]["hf_model"])
  assert 300_000 < without_t5 < 1_500_000, without_t5
  module = OctoModule.from_model_config(config["model"], t5_configs={"t5-tiny": t5})
  obs, task = batch["observation"], batch["task"]
  out = jax.eval_shape(lambda p: module.apply({"params": p}, obs, task, obs["timestep_pad_mask"],
                                              train=False, method="octo_transformer"), params)
  counts = {k: v.tokens.shape[2] for k, v in out.items() if k.startswith("obs_")}
  assert counts["obs_primary"] == 16 and counts["obs_wrist"] == 4
