"""Attention masks: official layouts exactly, readouts never attended, no future leaks, padding."""

from __future__ import annotations

import json
from functools import partial

import jax
import numpy as np
import pytest

from mjx_octo.octo import OctoModel, OctoModule, load_config, make_example_batch
from mjx_octo.octo.components import block_transformer as bt
from mjx_octo.octo.octo_module import OBS_RULES, TASK_RULES

from octo_ref import model, nest, npz  # noqa: F401 (model, npz: fixtures)


def layout_meta(layout: dict) -> tuple[np.ndarray, list[str]]:
  """Per token: timestep and group name, from a token_layouts.json entry."""
  ts, names = [], []
  for g in layout["groups"]:
    ts += [g["timestep"]] * g["n_tokens"]
    names += [g["name"]] * g["n_tokens"]
  return np.array(ts), names


def model_rule_mask(monkeypatch, config, example_batch) -> tuple[np.ndarray, list, list]:
  """The rule mask the model itself builds (captured during abstract init)."""
  seen = {}
  real = bt.rule_mask

  def spy(prefix, timestep, horizon, use_correct_attention=True):
    seen.update(prefix=prefix, timestep=timestep)
    seen["mask"] = real(prefix, timestep, horizon, use_correct_attention)
    return seen["mask"]

  monkeypatch.setattr(bt, "rule_mask", spy)
  from mjx_octo.octo import hf_config
  t5 = {"t5-base": hf_config.resolve_t5_config("t5-base")}
  module = OctoModule.from_model_config(config["model"], t5_configs=t5)
  obs, task = example_batch["observation"], example_batch["task"]
  jax.eval_shape(partial(module.init, train=False), jax.random.PRNGKey(0), obs, task,
                 obs["timestep_pad_mask"])
  return seen["mask"], seen["prefix"], seen["timestep"]


def test_octo15_layout_matches_official(monkeypatch, npz, octo_reference):
  config = load_config("octo_small")
  mask, prefix, steps = model_rule_mask(monkeypatch, config, make_example_batch(config))
  np.testing.assert_array_equal(mask, npz["layout.octo15.rule_mask"])
  layouts = json.loads((octo_reference / "token_layouts.json").read_text())
  layout = layouts["octo_1.5_small_and_base"]
  groups = [(n, k) for n, k, _ in prefix] + [(n, k) for n, k, _ in steps] * 2
  assert groups == [(g["name"], g["n_tokens"]) for g in layout["groups"]]
  assert mask.shape == (690, 690)


def test_tiny_rule_mask_and_unpadded_example(model, npz, octo_reference):
  layout = json.loads((octo_reference / "token_layouts.json").read_text())["tiny"]
  prefix = [(g["name"], g["n_tokens"], g["attention_rules"]) for g in layout["groups"][:1]]
  steps = [(g["name"], g["n_tokens"], g["attention_rules"]) for g in layout["groups"][1:5]]
  np.testing.assert_array_equal(bt.rule_mask(prefix, steps, 2), npz["layout.tiny.rule_mask"])
  # batch element 0 of `lang` has no padding, so its mask is the rule mask
  np.testing.assert_array_equal(npz["lang.attention_mask"][0, 0], npz["layout.tiny.rule_mask"])


def test_rules_in_code_are_the_official_ones(octo_reference):
  layout = json.loads((octo_reference / "token_layouts.json").read_text())["tiny"]
  by_name = {g["name"]: g["attention_rules"] for g in layout["groups"]}
  name = lambda r: {k: bt.as_rule(v).name for k, v in r.items()}  # noqa: E731
  assert name(TASK_RULES) == by_name["task_language"]
  assert name(OBS_RULES) == by_name["obs_primary"] == by_name["obs_task_language"]
  assert name({**OBS_RULES, "readout_action": "other.timestep <= self.timestep"}) \
      == by_name["readout_action"]


@pytest.mark.parametrize("which", ["octo15", "tiny"])
def test_readouts_never_attended_and_no_future(npz, octo_reference, which):
  key = {"octo15": "octo_1.5_small_and_base", "tiny": "tiny"}[which]
  ts, names = layout_meta(json.loads((octo_reference / "token_layouts.json").read_text())[key])
  mask = npz[f"layout.{which}.rule_mask"]
  readout = np.array([n.startswith("readout_") for n in names])
  assert not mask[~readout][:, readout].any(), "a non-readout token attends to a readout"
  future = ts[None, :] > ts[:, None]
  assert not (mask & future).any(), "a token attends to a later timestep"
  # readouts see task and obs at <= t, and their own readouts at <= t
  sees = mask[readout]
  expected = (ts[None, :] <= ts[readout][:, None]) & (~readout[None, :] | (
      ts[None, :] <= ts[readout][:, None]))
  np.testing.assert_array_equal(sees, expected)


@pytest.mark.parametrize("sc", ["lang", "goal"])
def test_pad_masks_drop_what_they_should(model, npz, sc):
  obs, tasks = nest(npz, "inputs.observation"), nest(npz, f"inputs.task_{sc}")
  out = model.run_transformer(obs, tasks)
  full = npz[f"{sc}.attention_mask"][:, 0]
  ts, names = layout_meta(json.loads(npz["layout.tiny.json"].item()))
  names = np.array(names)
  # element 1: timestep 0 is padding, and it has no wrist camera at all
  dead = ((ts == 0) & np.isin(names, ["obs_primary", "obs_wrist"])) | (names == "obs_wrist")
  assert not full[1][:, dead].any()
  assert full[1][:, ~dead & (names != "task_language") & (names != "obs_task_language")].any()
  assert not np.asarray(out["obs_wrist"].mask)[1].any()
  assert np.asarray(out["readout_action"].mask).all()
  lang_valid = tasks["pad_mask_dict"]["language_instruction"]
  for b in range(2):  # one flag per example masks all 16 language tokens, at every timestep
    cols = np.isin(names, ["task_language", "obs_task_language"])
    assert full[b][:, cols].any() == bool(lang_valid[b])
  # obs_task_language is not AND-ed with timestep padding
  np.testing.assert_array_equal(np.asarray(out["obs_task_language"].mask)[:, :, 0],
                                np.broadcast_to(lang_valid[:, None], (2, 2)))


def test_padding_and_future_do_not_leak_into_outputs(model, npz):
  obs, tasks = nest(npz, "inputs.observation"), nest(npz, "inputs.task_lang")
  base = model.run_transformer(obs, tasks)
  future = jax.tree_util.tree_map(np.copy, obs)
  future["image_primary"][:, 1] = 255 - future["image_primary"][:, 1]
  future["image_wrist"][:, 1] = 255 - future["image_wrist"][:, 1]
  out = model.run_transformer(future, tasks)
  for g in ("obs_primary", "obs_wrist", "obs_task_language", "readout_action"):
    np.testing.assert_allclose(np.asarray(out[g].tokens)[:, 0], np.asarray(base[g].tokens)[:, 0],
                               atol=1e-6, err_msg=f"{g} at t=0 saw t=1")
  padded = jax.tree_util.tree_map(np.copy, obs)
  padded["image_primary"][1, 0] = 7  # element 1's padded timestep
  padded["image_wrist"][1] = 99  # element 1's missing camera
  out = model.run_transformer(padded, tasks)
  for g in ("obs_primary", "readout_action"):
    np.testing.assert_allclose(np.asarray(out[g].tokens)[1, 1], np.asarray(base[g].tokens)[1, 1],
                               atol=1e-6, err_msg=f"padding leaked into {g}")


def test_readouts_do_not_change_the_backbone(model, npz):
  # `lang`: in `goal` the fully masked task_language rows average over every key, readouts too
  obs, tasks = nest(npz, "inputs.observation"), nest(npz, "inputs.task_lang")
  params = jax.tree_util.tree_map(np.array, model.params)
  pos = params["octo_transformer"]["readout_action_pos_embedding"]
  pos += np.random.default_rng(0).normal(size=pos.shape).astype(pos.dtype)
  a = model.run_transformer(obs, tasks)
  b = model.replace(params=params).run_transformer(obs, tasks)
  for g in ("task_language", "obs_primary", "obs_wrist", "obs_task_language"):
    np.testing.assert_allclose(np.asarray(a[g].tokens), np.asarray(b[g].tokens), atol=1e-6)
  assert np.abs(np.asarray(a["readout_action"].tokens) - np.asarray(b["readout_action"].tokens)
                ).max() > 1e-3


def test_legacy_attention_shifts_group_boundaries():
  prefix = [("task_l", 2, TASK_RULES)]
  steps = [("obs_a", 2, OBS_RULES), ("readout_x", 1, {**OBS_RULES, "readout_x": "CAUSAL"})]
  new, old = bt.rule_mask(prefix, steps, 1, True), bt.rule_mask(prefix, steps, 1, False)
  assert not new[:4, 4].any()  # nothing but the readout sees the readout
  assert old[2:4, 4].all()  # legacy: the readout's token was counted as obs_a, so obs saw it
  np.testing.assert_array_equal(new[:, :4], old[:, :4])


def test_all_rule_breaks_causality():
  g = bt.TimestepGroup(np.zeros((1, 1, 1, 4)), np.ones((1, 1, 1), bool), name="obs_a",
                       attention_rules={"obs_*": bt.AttentionRule.ALL})
  with pytest.raises(ValueError, match="causality"):
    bt.verify_causality([], [g])
