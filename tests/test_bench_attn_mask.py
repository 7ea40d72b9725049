"""bench/bench_attn_mask.py: its Octo layout is the model's rule mask, and its block split computes
the same attention as the full mask, forward and backward."""

from __future__ import annotations

import json

import numpy as np
from bench_scripts import load_bench

from mjx_octo.octo.components.block_transformer import rule_mask

bench = load_bench("bench_attn_mask")
SMALL = ["--batch", "3", "--heads", "2", "--head-dim", "8", "--impl", "xla", "--steps", "1",
         "--task-tokens", "4", "--image-tokens", "6,2", "--min-block-rows", "4", "--dtype", "fp32"]


def test_layout_is_the_models_mask_with_readouts_last():
  cfg = bench.BenchAttnMaskConfig(task_tokens=16, image_tokens="256,64", window=2)
  rules, order, groups = bench.octo_layout(cfg)
  assert rules.shape == (690, 690)  # the octo-base b256 step's sequence
  assert groups[-2:] == ["readout_action"] * 2 and "readout_action" not in groups[:-2]
  # the readouts are never attended by the rest; the prefix sees only itself
  assert not rules[:688, 688:].any()
  assert rules[:16, :16].all() and not rules[:16, 16:].any()
  # the first step's observations see the prefix and their own step; the second sees both steps
  assert rules[16:352, :352].all() and not rules[16:352, 352:].any()
  assert rules[352:688, :688].all()
  # each readout sees its step and the earlier steps' tokens, and the readouts up to its own
  assert rules[688, :352].all() and not rules[688, 352:688].any() and rules[688, 688]
  assert not rules[688, 689] and rules[689].all()
  blocks = bench.query_blocks(rules, min_rows=32)
  assert [blk[:3] for blk in blocks] == [(0, 16, None), (16, 352, 352), (352, 688, 688),
                                        (688, 689, None), (689, 690, None)]
  np.testing.assert_array_equal(np.asarray(blocks[0][3]), rules[:16])  # an einsum block's rows
  # the model's own rule_mask, unpermuted, agrees with the permuted one
  prefix = [("task_language", 16, bench.TASK_RULES)]
  steps = [("obs_cam0", 256, bench.OBS_RULES), ("obs_cam1", 64, bench.OBS_RULES),
           ("obs_task_language", 16, bench.OBS_RULES),
           ("readout_action", 1, {**bench.OBS_RULES, "readout_action": "CAUSAL"})]
  np.testing.assert_array_equal(rule_mask(prefix, steps, 2)[np.ix_(order, order)], rules)


def test_key_mask_pads_the_first_steps_cameras_only():
  cfg = bench.BenchAttnMaskConfig(batch=64, task_tokens=4, image_tokens="6,2", seed=1)
  _, order, groups = bench.octo_layout(cfg)
  keys = bench.key_mask(cfg, order)
  padded = ~keys.all(axis=1)
  assert 0 < padded.sum() < 64
  cams_t0 = np.zeros(keys.shape[1], bool)
  cams_t0[np.argsort(order)[4:12]] = True  # where tokens 4..11, step 0's cameras, went
  assert not keys[padded][:, cams_t0].any() and keys[padded][:, ~cams_t0].all()
  assert all(groups[i].startswith("obs_cam") for i in np.flatnonzero(cams_t0))


def test_block_split_equals_the_full_mask(tmp_path):
  out = tmp_path / "attn.json"
  result = bench.main(SMALL + ["--rounds", "2", "--out", str(out)])
  rows = {r["variant"]: r for r in result["rows"]}
  assert set(rows) == set(bench.VARIANTS)
  for name in ("blocks_bias", "blocks_padding", "mask_features"):  # exact: the same attention
    assert rows[name]["max_rel_diff_vs_full_mask"] < 1e-5, rows[name]
  for name in ("no_mask", "rule_b1", "no_mask_padded"):  # not Octo's attention: told apart
    assert rows[name]["max_rel_diff_vs_full_mask"] > 1e-2, rows[name]
  assert all(len(r["times_s"]) == 2 for r in rows.values())
  saved = json.loads(out.read_text())
  assert saved["tokens"] == 4 + 2 * (6 + 2 + 4 + 1)
  assert [b["keys"] for b in saved["blocks"]] == [4, 16, 28, None, None]
