"""Our presets give exactly the official octo-small/base-1.5 param trees (paths, shapes, counts)."""

from __future__ import annotations

import json
from functools import partial

import flax.traverse_util as tu
import jax
import numpy as np
import pytest

from mjx_octo.octo import OctoModule, load_config, make_example_batch, param_count
from mjx_octo.octo import hf_config
from mjx_octo.octo.checkpoint import read_config, read_example_batch

EXPECTED = {"small": 27_042_060, "base": 92_830_092}


def abstract_params(config, example_batch, t5_configs):
  module = OctoModule.from_model_config(config["model"], t5_configs=t5_configs)
  obs, task = example_batch["observation"], example_batch["task"]
  return jax.eval_shape(partial(module.init, train=False), jax.random.PRNGKey(0), obs, task,
                        obs["timestep_pad_mask"])["params"]


def manifest(path) -> tuple[dict[str, tuple], dict]:
  data = json.loads(path.read_text())
  meta = data.pop("_meta")
  return {k: tuple(v["shape"]) for k, v in data.items()}, meta


def flat_shapes(tree) -> dict[str, tuple]:
  return {"/".join(k): tuple(v.shape) for k, v in tu.flatten_dict(tree).items()}


@pytest.mark.parametrize("size", ["small", "base"])
def test_preset_matches_official_manifest(octo_reference, size):
  config = load_config(f"octo_{size}")
  t5 = {"t5-base": hf_config.resolve_t5_config("t5-base")}
  shapes = abstract_params(config, make_example_batch(config), t5)
  ours = flat_shapes(shapes)
  ref, meta = manifest(octo_reference / f"octo_{size}_1.5.params.json")
  assert len(ref) == meta["num_arrays"] == 366
  assert sorted(set(ref) - set(ours)) == [], "missing from ours"
  assert sorted(set(ours) - set(ref)) == [], "not in the official tree"
  assert {k: v for k, v in ours.items() if ref[k] != v} == {}
  assert param_count(shapes) == EXPECTED[size] == meta["total_params_excluding_hf_model"]
  assert param_count(shapes, None) == meta["total_params"]
  assert all(str(v.dtype) == "float32" for v in jax.tree_util.tree_leaves(shapes))


def test_tiny_checkpoint_config_matches_its_manifest(octo_reference):
  ckpt = octo_reference / "tiny_ckpt"
  config, batch = read_config(ckpt), read_example_batch(ckpt)
  t5 = {"tiny_t5_config": hf_config.resolve_t5_config("tiny_t5_config",
                                                      [octo_reference / "hf_configs"])}
  shapes = abstract_params(config, batch, t5)
  ref, meta = manifest(octo_reference / "tiny_ckpt.params.json")
  assert flat_shapes(shapes) == ref
  assert param_count(shapes) == meta["total_params_excluding_hf_model"]


def test_tiny_preset_builds():
  config = load_config("octo_tiny")
  t5 = {"t5-base": hf_config.resolve_t5_config("t5-base")}
  shapes = abstract_params(config, make_example_batch(config, batch_size=2), t5)
  flat = flat_shapes(shapes)
  assert flat["octo_transformer/obs_primary_pos_embedding"] == (1, 10, 256, 192)
  assert flat["octo_transformer/obs_wrist_pos_embedding"] == (1, 10, 64, 192)
  assert flat["heads_action/diffusion_model/reverse_network/Dense_0/kernel"] == (32 + 192 + 28, 256)
  assert len([k for k in flat if k.endswith("LayerNorm_0/scale") and "encoderblock" in k]) == 12
  assert 5_000_000 < param_count(shapes) < 12_000_000


def test_finetune_style_config_proprio_and_l1_head(octo_reference):
  """The official finetuning example's shape: new proprio tokenizer and an L1 (MAP) head."""
  from mjx_octo.octo import OctoModel
  ckpt = octo_reference / "tiny_ckpt"
  config, batch = read_config(ckpt), read_example_batch(ckpt)
  model = config["model"]
  model["observation_tokenizers"]["proprio"] = {
      "module": "octo.model.components.tokenizers", "name": "LowdimObsTokenizer", "args": [],
      "kwargs": {"obs_keys": ["proprio"], "n_bins": 256, "bin_type": "normal", "low": -2.0,
                 "high": 2.0}}
  model["heads"]["action"] = {
      "module": "octo.model.components.action_heads", "name": "L1ActionHead", "args": [],
      "kwargs": {"readout_key": "readout_action", "action_horizon": 50, "action_dim": 14}}
  batch["observation"]["proprio"] = np.zeros((1, 2, 8), np.float32)
  dirs = [octo_reference / "hf_configs"]
  flat = flat_shapes(OctoModel.abstract_params(config, batch, hf_config_dirs=dirs))
  assert flat["octo_transformer/obs_proprio_projection/kernel"] == (1, 64)
  assert flat["octo_transformer/obs_proprio_pos_embedding"] == (1, 10, 8, 64)
  assert flat["heads_action/map_head/probe"] == (1, 1, 64)
  assert flat["heads_action/map_head/MultiHeadDotProductAttention_0/query/kernel"] == (64, 8, 8)
  assert flat["heads_action/map_head/MlpBlock_0/Dense_0/kernel"] == (64, 256)
  assert flat["heads_action/mean_proj/kernel"] == (64, 700)
  module, _ = OctoModel.build_module(config, hf_config_dirs=dirs)
  obs, task = batch["observation"], batch["task"]
  variables = jax.eval_shape(partial(module.init, train=False), jax.random.PRNGKey(0), obs, task,
                             obs["timestep_pad_mask"])
  out = jax.eval_shape(lambda v: module.apply(v, obs, task, obs["timestep_pad_mask"],
                                              train=False)[1]["action"], variables)
  assert out.shape == (1, 2, 50, 14)
