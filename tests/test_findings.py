"""train.findings: overrides -> stage flags, variant validation (fast, no JAX work), the report,
and one end-to-end run of the finding_cpu_smoke preset (shared dataset, two variants)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from mjx_octo.config import ConfigError, cli
from mjx_octo.finetune.config import FinetuneConfig
from train import compare
from train import findings as F
from train.collect_demos import CollectDemosConfig
from train.eval import EvalConfig

REPO = Path(__file__).resolve().parents[1]
PRESETS = ("finding_cameras", "finding_demo_mode", "finding_num_demos", "finding_dart",
           "finding_proprio", "finding_train_seed", "finding_recipe", "finding_dart_recipe",
           "finding_model_size", "finding_augment", "finding_chunk_exec", "finding_cpu_smoke")


# ------------------------------------------------------------------ flags


def _value(args, flag, default=None):
  """The value a stage's argument list gives ``flag``, or ``default`` where it has none."""
  return args[args.index(flag) + 1] if flag in args else default


def _ft_args_pathless(step):
  """A plan step's finetune arguments without where it writes (its run dir) or reads demos, so
  two experiments' runs of one recipe compare equal."""
  out = str(Path(step["ft_dir"]).parent)
  return [a.replace(out, "OUT") for a in step["ft_args"] if "/demos/" not in a]


def _eval_args_pathless(step, without=()):
  """A plan step's eval arguments without its experiment's paths (its checkpoint, which may be
  another variant's run, and its out), its name, and the flags in ``without`` with their values,
  so two experiments' evals on the same episodes compare equal."""
  args = list(step["eval_args"])
  for flag in without:
    if flag in args:
      i = args.index(flag)
      del args[i:i + 2]
  out = str(Path(step["eval_dir"]).parents[1])
  return [a for a in args if out not in a and a != step["variant"]["name"]]


def test_flags_lists_bools_nested_none():
  flags = F.to_flags({"cameras": ["primary"], "remat": True, "bf16": False,
                      "optim": {"lr": 1e-4, "frozen_keys": []},
                      "augment": {"enabled": False}, "eval_max_steps": None,
                      "batch-size": 8, "_doc": "ignored"}, FinetuneConfig, "x.json")
  assert flags == ["--cameras", "primary", "--remat", "--bf16", "False", "--optim.lr", "0.0001",
                   "--optim.frozen-keys", "--augment.no-enabled", "--eval-max-steps", "None",
                   "--batch-size", "8"]
  # the flags are what the stage's own CLI reads
  cfg = cli(FinetuneConfig, flags)
  assert cfg.cameras == ("primary",) and cfg.remat and cfg.bf16 is False
  assert cfg.optim.lr == 1e-4 and cfg.optim.frozen_keys == () and not cfg.augment.enabled
  assert cfg.eval_max_steps is None and cfg.batch_size == 8
  demos = cli(CollectDemosConfig, F.to_flags({"deterministic": False, "fsync": False,
                                              "num_episodes": 7}, CollectDemosConfig, "d"))
  assert (demos.deterministic, demos.fsync, demos.num_episodes) == (False, False, 7)
  ev = cli(EvalConfig, F.to_flags({"deterministic": False, "actions_per_chunk": 2}, EvalConfig,
                                  "e"))
  assert ev.deterministic is False and ev.actions_per_chunk == 2


def test_flags_unknown_keys_name_where_and_key():
  with pytest.raises(ConfigError, match=r"my\.json: unknown key 'camras' for FinetuneConfig"):
    F.to_flags({"camras": ["primary"]}, FinetuneConfig, "my.json")
  with pytest.raises(ConfigError, match=r"unknown key 'optim\.lrr' for OptimConfig"):
    F.to_flags({"optim": {"lrr": 1.0}}, FinetuneConfig, "my.json")
  with pytest.raises(ConfigError, match=r"'optim' is a group of OptimConfig fields"):
    F.to_flags({"optim": 3}, FinetuneConfig, "my.json")
  with pytest.raises(ConfigError, match=r"'cameras' is not a group"):
    F.to_flags({"cameras": {"a": 1}}, FinetuneConfig, "my.json")


# ------------------------------------------------------------------ variants


def test_check_variants_errors_name_file_and_key():
  ok = F.check_variants([{"name": "Overhead + wrist", "ft": {"cameras": ["primary", "wrist"]}},
                         {"name": "deterministic", "demos": {"deterministic": True}}], "p.json")
  assert [v["slug"] for v in ok] == ["overhead_wrist", "deterministic"]
  assert ok[1]["demos"] == {"deterministic": True} and ok[1]["ft"] == {}
  bad = [
      ([{"name": "a", "finetune": {}}], r"p\.json: variants\[0\]: unknown key 'finetune'"),
      ([{"ft": {}}], r"variants\[0\]: needs a non-empty string \"name\""),
      ([{"name": "a", "ft": {"camras": []}}], r"variant 'a': ft: unknown key 'camras'"),
      ([{"name": "a", "demos": {"num_episode": 3}}],
       r"variant 'a': demos: unknown key 'num_episode'"),
      ([{"name": "a", "eval": {"seeds": "0"}}], r"variant 'a': eval: key 'seeds' cannot be "
                                                r"overridden \(set the top-level 'seeds'"),
      ([{"name": "a", "ft": {"dataset": "x"}}], r"key 'dataset' cannot be overridden"),
      ([{"name": "a b"}, {"name": "a-b"}], r"clashes with variant 'a b'"),
      ([], r"p\.json: no variants"),
      (["a"], r"variants\[0\]: expected an object"),
  ]
  for variants, msg in bad:
    with pytest.raises(ConfigError, match=msg):
      F.check_variants(variants, "p.json")
  with pytest.raises(ConfigError, match=r"p\.json: ft: unknown key 'stepz'"):
    F.check_variants([{"name": "a"}], "p.json", {"ft": {"stepz": 1}})


def test_plan_from_a_preset_file(tmp_path):
  preset = tmp_path / "mine.json"
  variants = [{"name": "both", "ft": {"cameras": ["primary", "wrist"]}},
              {"name": "overhead", "ft": {"cameras": ["primary"]}},
              {"name": "det", "demos": {"deterministic": True}},
              {"name": "more", "demos": {"num_episodes": 9}, "eval": {"actions_per_chunk": 2}}]
  preset.write_text(json.dumps({"variants": variants, "num_episodes": 5, "out": str(tmp_path / "o"),
                                "seeds": "3,4", "num_envs": 8, "ft": {"log_every": 7}}))
  cfg = cli(F.FindingsConfig, ["--preset", str(preset), "--ft-steps", "11"])
  steps = F.plan(cfg)
  dirs = [s["demos_dir"] for s in steps]
  assert dirs[0] == dirs[1] and len({dirs[0], dirs[2], dirs[3]}) == 3  # shared when demos match
  assert dirs[0].name.startswith("n5_stoch_seed0_") and dirs[2].name.startswith("n5_det_seed0_")
  for s in steps:  # every variant: the same eval seeds and episode count
    a = s["eval_args"]
    assert _value(a, "--seeds") == "3,4" and _value(a, "--num-envs") == "8"
    assert _value(a, "--checkpoint") == str(s["ft_dir"] / "export")
    f = s["ft_args"]
    assert _value(f, "--num-steps") == "11" and _value(f, "--num-envs") == "0"
    assert _value(f, "--log-every") == "7"
    assert _value(f, "--dataset") == str(s["demos_dir"])
  assert steps[1]["ft_args"][-2:] == ["--cameras", "primary"]
  assert "--actions-per-chunk" in steps[3]["eval_args"]
  # errors name the preset file; bad values fail in the dry parse, before anything runs
  preset.write_text(json.dumps({"variants": [{"name": "a", "ft": {"camras": ["primary"]}}]}))
  with pytest.raises(ConfigError, match=rf"{preset}: variant 'a': ft: unknown key 'camras'"):
    F.plan(cli(F.FindingsConfig, ["--preset", str(preset)]))
  preset.write_text(json.dumps({"variants": [{"name": "a", "ft": {"batch_size": "many"}}]}))
  with pytest.raises(ConfigError, match=rf"{preset}: variant 'a': ft: .*does not parse"):
    F.plan(cli(F.FindingsConfig, ["--preset", str(preset)]))
  preset.write_text(json.dumps({"variants": [{"name": "a", "ft": {"window": 0}}]}))
  with pytest.raises(ConfigError, match=r"--window must be >= 1"):
    F.plan(cli(F.FindingsConfig, ["--preset", str(preset)]))
  preset.write_text(json.dumps({"variants": [{"name": "a", "ft": {"val_dataset": "x"}}]}))
  with pytest.raises(ConfigError, match=r"key 'val_dataset' cannot be overridden .*'val_episodes'"):
    F.plan(cli(F.FindingsConfig, ["--preset", str(preset)]))


def test_plan_only_runs_the_named_variants(tmp_path):
  preset = tmp_path / "mine.json"
  preset.write_text(json.dumps({
      "variants": [{"name": "Stochastic demos"}, {"name": "det demos",
                                                  "demos": {"deterministic": True}},
                   {"name": "overhead", "ft": {"cameras": ["primary"]}}],
      "num_episodes": 5, "out": str(tmp_path / "o")}))
  full = F.plan(cli(F.FindingsConfig, ["--preset", str(preset)]))
  # by dir name or by name, in the preset's order whatever the order asked
  some = F.plan(cli(F.FindingsConfig, ["--preset", str(preset), "--only", "overhead,det_demos"]))
  assert [s["variant"]["name"] for s in some] == ["det demos", "overhead"]
  for s, f in zip(some, full[1:]):  # the same dirs and arguments as in the full run: reusable
    assert (s["demos_dir"], s["ft_args"], s["eval_args"]) == (f["demos_dir"], f["ft_args"],
                                                              f["eval_args"])
  one = F.plan(cli(F.FindingsConfig, ["--preset", str(preset), "--only", "Stochastic demos"]))
  assert [s["variant"]["slug"] for s in one] == ["stochastic_demos"]
  with pytest.raises(ConfigError, match=rf"--only 'wrist': no such variant in {preset} "
                                        r"\(variants: 'Stochastic demos' \(stochastic_demos\)"):
    F.plan(cli(F.FindingsConfig, ["--preset", str(preset), "--only", "det_demos, wrist"]))


def test_plan_variants_that_change_only_the_eval_share_one_finetune(tmp_path):
  preset = tmp_path / "mine.json"
  preset.write_text(json.dumps({
      "variants": [{"name": "a"}, {"name": "b", "eval": {"actions_per_chunk": 2}},
                   {"name": "c", "ft": {"cameras": ["primary"]}},
                   {"name": "d", "demos": {"num_episodes": 9}, "eval": {"actions_per_chunk": 4}},
                   {"name": "e", "ft": {"cameras": ["primary"]}, "eval": {"num_samples": 2}}],
      "num_episodes": 5, "out": str(tmp_path / "o")}))
  steps = F.plan(cli(F.FindingsConfig, ["--preset", str(preset), "--val-episodes", "3"]))
  out = tmp_path / "o"
  assert [s["ft_dir"] for s in steps] == [out / n / "ft" for n in ("a", "a", "c", "d", "c")]
  assert [s["ft_shared_with"] for s in steps] == [None, "a", None, None, "c"]
  for s in steps:  # the shared run's own arguments; each variant evaluates that run's export
    owner = next(o for o in steps if o["ft_dir"] == s["ft_dir"])
    assert s["ft_args"] == owner["ft_args"]
    assert _value(s["eval_args"], "--checkpoint") == str(s["ft_dir"] / "export")
    assert _value(s["eval_args"], "--out") == str(out / s["variant"]["slug"] / "eval")
  # --only: the run is found in its owner's dir even when the owner is not selected
  some = F.plan(cli(F.FindingsConfig, ["--preset", str(preset), "--val-episodes", "3",
                                       "--only", "b,e"]))
  assert [(s["ft_dir"], s["ft_args"], s["ft_shared_with"]) for s in some] == [
      (t["ft_dir"], t["ft_args"], t["ft_shared_with"]) for t in (steps[1], steps[4])]
  # grouped variants are recipes' separate runs: never one run evaluated twice, within a group,
  # through an ungrouped owner, or across groups (their Welch test assumes independent runs)
  for variants, a, b in [
      ([{"name": "s0", "group": "g"}, {"name": "s0 again", "group": "g"}], "s0", "s0 again"),
      ([{"name": "base"}, {"name": "r1", "group": "g"}, {"name": "r2", "group": "g"}], "r1", "r2"),
      ([{"name": "a0", "group": "A"},
        {"name": "b0", "group": "B", "eval": {"actions_per_chunk": 2}}], "a0", "b0")]:
    preset.write_text(json.dumps({"variants": variants}))
    with pytest.raises(ConfigError, match=rf"{preset}: variants '{a}' \(group '\w'\) and '{b}' "
                                          r"\(group '\w'\) would share one finetune"):
      F.plan(cli(F.FindingsConfig, ["--preset", str(preset)]))
  preset.write_text(json.dumps({"variants": [{"name": "base"}, {"name": "r1", "group": "g"},
                                             {"name": "r2", "group": "g", "ft": {"seed": 1}}]}))
  assert [s["ft_shared_with"] for s in F.plan(cli(F.FindingsConfig, ["--preset", str(preset)]))
          ] == [None, "base", None]


def test_run_trains_a_shared_finetune_once(tmp_path, monkeypatch, capsys):
  """The orchestration with the stages stubbed: two variants that differ only in the eval make
  one dataset and one finetune, and two evals of that finetune's export."""
  from train import collect_demos, octo_ft
  from train import eval as eval_cli

  calls = {"demos": [], "ft": [], "eval": []}

  def fake_demos(args):
    d = Path(_value(args, "--out"))
    d.mkdir(parents=True)
    (d / "meta.json").write_text(json.dumps({"num_episodes": 4, "num_frames": 12,
                                             "provenance": {"deterministic": False}}))
    calls["demos"].append(d)

  def fake_ft(args):
    d = Path(_value(args, "--out"))
    (d / "export").mkdir(parents=True)
    loss = 0.7 if "overhead" in str(d) else 0.5
    (d / "metrics.jsonl").write_text(json.dumps({"step": 3, "loss": loss}) + "\n")
    calls["ft"].append(d)
    return {"status": "done"}

  def fake_eval(args):
    k = int(_value(args, "--actions-per-chunk", 1))
    d = Path(_value(args, "--out"))
    calls["eval"].append((Path(_value(args, "--checkpoint")), k))
    wins = [1, 1, 0, 0] if k == 1 else [1, 0, 0, 0]
    d.parent.mkdir(parents=True, exist_ok=True)
    _eval_csv(d, _value(args, "--name"), wins, range(4), seed=0)
    n = sum(wins)
    pooled = {"rate": n / 4, "ci_low": 0.0, "ci_high": 1.0, "successes": n, "episodes": 4,
              "mean_steps": 9.0}
    (d / "summary.json").write_text(json.dumps({"pooled": pooled, "per_seed": [pooled],
                                                "seeds": [0], "num_envs": 4}))

  monkeypatch.setattr(collect_demos, "main", fake_demos)
  monkeypatch.setattr(octo_ft, "main", fake_ft)
  monkeypatch.setattr(eval_cli, "main", fake_eval)
  preset = tmp_path / "mine.json"
  preset.write_text(json.dumps({
      "variants": [{"name": "k1"}, {"name": "k2", "eval": {"actions_per_chunk": 2}}],
      "num_episodes": 4, "num_envs": 4, "seeds": "0", "out": str(tmp_path / "o")}))
  argv = ["--preset", str(preset), "--no-progress"]
  doc = F.run(cli(F.FindingsConfig, argv), argv)
  ft_dir = tmp_path / "o" / "k1" / "ft"
  assert len(calls["demos"]) == 1 and calls["ft"] == [ft_dir]
  assert calls["eval"] == [(ft_dir / "export", 1), (ft_dir / "export", 2)]
  assert "'k2': finetune shared with 'k1': " in capsys.readouterr().out
  r1, r2 = doc["rows"]
  assert r1["ft"]["shared_with"] is None and r2["ft"]["shared_with"] == "k1"
  assert r1["ft"]["dir"] == r2["ft"]["dir"] == str(ft_dir) and "ft_s" not in r2["timings_s"]
  # one run's losses are not set against themselves; the p is the eval setting's on that run
  assert doc["loss_note"] == ""
  assert doc["paired_note"].endswith(
      "'k2' shares the finetune of 'k1', so its p tests the eval settings on that one checkpoint; "
      "another training run may answer otherwise.")
  assert compare.CHECKPOINTS_NOT_RECIPES not in doc["paired_note"]
  # a rerun runs nothing again
  F.run(cli(F.FindingsConfig, argv), argv)
  assert len(calls["demos"]) == 1 and len(calls["ft"]) == 1 and len(calls["eval"]) == 2

  # --only the sharer first: it trains in its owner's dir, which the full run then reuses; with
  # another run beside the shared one, the loss note sets the runs apart, each by its best eval
  for c in calls.values():
    c.clear()
  preset.write_text(json.dumps({
      "variants": [{"name": "k2", "eval": {"actions_per_chunk": 2}}, {"name": "k1"},
                   {"name": "overhead", "ft": {"cameras": ["primary"]}}],
      "num_episodes": 4, "num_envs": 4, "seeds": "0", "out": str(tmp_path / "o2")}))
  argv = ["--preset", str(preset), "--no-progress", "--only", "k1"]
  F.run(cli(F.FindingsConfig, argv), argv)
  ft_dir = tmp_path / "o2" / "k2" / "ft"
  assert calls["ft"] == [ft_dir] and calls["eval"] == [(ft_dir / "export", 1)]
  argv = argv[:-2]
  doc = F.run(cli(F.FindingsConfig, argv), argv)
  overhead_ft = tmp_path / "o2" / "overhead" / "ft"
  assert calls["ft"] == [ft_dir, overhead_ft]
  assert calls["eval"][1:] == [(ft_dir / "export", 2), (overhead_ft / "export", 1)]
  # the shared run (loss 0.5) scores 1/4 as k2 and 2/4 as k1, the overhead run (0.7) 2/4: it
  # is counted once, by its better eval, so the two runs tie, not "k2 lowest, overhead best"
  assert doc["loss_note"] == ("2 variants tie on success (50.0%) while their final train "
                              "losses differ (lowest: 'k1', 0.5000): the train loss does not "
                              "tell them apart any better than the eval does."), doc["loss_note"]


def test_plan_val_episodes_share_one_held_out_dataset(tmp_path):
  variants = [{"name": "a", "demos": {"num_episodes": 3}}, {"name": "b"}]
  base = ["--out", str(tmp_path / "o"), "--demo-seed", "5"]
  cfg = dataclasses.replace(cli(F.FindingsConfig, base + ["--val-episodes", "7"]),
                            variants=tuple(variants))
  steps = F.plan(cfg)
  val = steps[0]["val"]
  assert all(s["val"] == val for s in steps)
  assert val["demos"]["num_episodes"] == 7 and val["demos"]["seed"] == 5 + F.VAL_SEED_OFFSET
  assert val["dir"].parent == tmp_path / "o" / "demos" and val["dir"].name.startswith("val_n7_")
  assert val["dir"] not in {s["demos_dir"] for s in steps}
  for s in steps:
    f = s["ft_args"]
    assert _value(f, "--val-dataset") == str(val["dir"])
  cfg = dataclasses.replace(cli(F.FindingsConfig, base), variants=tuple(variants))
  assert all(s["val"] is None and "--val-dataset" not in s["ft_args"] for s in F.plan(cfg))


@pytest.mark.parametrize("name", PRESETS)
def test_shipped_presets_plan(name):
  cfg = cli(F.FindingsConfig, ["--preset", name])
  steps = F.plan(cfg)
  assert len(steps) >= 2 and cfg.title and cfg.expectation
  if name != "finding_cpu_smoke":  # GPU scale, as the issue asks
    assert (cfg.model, cfg.ft_steps, cfg.num_envs, cfg.seeds, cfg.gl_backend) == (
        "octo_small", 25000, 256, "0,1,2", "egl")
  if name == "finding_num_demos":
    assert [s["demos"]["num_episodes"] for s in steps] == [100, 300, 1000, 3000]
  if name == "finding_cameras":
    assert steps[0]["demos_dir"] == steps[1]["demos_dir"]
  if name == "finding_dart":  # one dataset per noise level, executed with that noise
    assert len({s["demos_dir"] for s in steps}) == 3
    assert [_value(s["demos_args"], "--action-noise", "0.0") for s in steps] == ["0.0", "0.3", "1.0"]
  if name == "finding_train_seed":  # three datasets, three training seeds each, grouped
    assert len({s["demos_dir"] for s in steps}) == 3
    groups = ("300 demos", "1000 demos", "300 DART demos")
    assert [(s["variant"]["group"], _value(s["ft_args"], "--seed")) for s in steps] == [
        (g, str(seed)) for g in groups for seed in (0, 1, 2)]
    assert [s["demos"]["num_episodes"] for s in steps] == [300] * 3 + [1000] * 3 + [300] * 3
    assert [_value(s["demos_args"], "--action-noise") for s in steps] == [None] * 6 + ["1.0"] * 3
  if name == "finding_recipe":  # one dataset; the seed's optimiser and Octo's, 3 seeds each
    assert len({s["demos_dir"] for s in steps}) == 1
    optims = [cli(FinetuneConfig, s["ft_args"]).optim for s in steps]
    want = {"seed's recipe": cli(FinetuneConfig, ["--preset", "ft_default"]).optim,
            "Octo's recipe": cli(FinetuneConfig, ["--preset", "ft_octo_recipe"]).optim}
    assert [(s["variant"]["group"], _value(s["ft_args"], "--seed")) for s in steps] == [
        (g, str(seed)) for g in want for seed in (0, 1, 2)]
    assert optims == [want[s["variant"]["group"]] for s in steps]
    assert optims[0] != optims[3] and optims[3].clip_grad_norm == 1.0
  if name == "finding_dart_recipe":  # finding_recipe's optimisers, finding_train_seed's DART demos
    assert len({s["demos_dir"] for s in steps}) == 1
    assert {_value(s["demos_args"], "--action-noise") for s in steps} == {"1.0"}
    recipe = F.plan(cli(F.FindingsConfig, ["--preset", "finding_recipe"]))
    dart = F.plan(cli(F.FindingsConfig, ["--preset", "finding_train_seed"]))[6:]
    assert [s["variant"]["group"] for s in dart] == ["300 DART demos"] * 3
    # the same runs as theirs but for where they are written: the seed's-recipe half can be read
    # from finding_train_seed's DART group, and each Octo run differs from finding_recipe's only
    # in its demos
    for mine, theirs in zip(steps, dart + recipe[3:]):
      assert _ft_args_pathless(mine) == _ft_args_pathless(theirs)
    # Octo's optimiser also at seeds 3 and 4 (its first three runs spread widely): seed 2's run
    # but for the seed
    assert [(s["variant"]["group"], _value(s["ft_args"], "--seed")) for s in steps[5:]] == [
        ("Octo's recipe", seed) for seed in ("2", "3", "4")]
    def but_seed(s):
      args = _ft_args_pathless(s)
      i = args.index("--seed")
      return args[:i] + args[i + 2:]
    assert all(but_seed(s) == but_seed(steps[5]) for s in steps[6:])
    assert [_value(s["demos_args"], "--action-noise") for s in recipe] == [None] * 6
    assert steps[0]["demos_args"][4:] == dart[0]["demos_args"][4:]
  if name == "finding_model_size":  # finding_train_seed's 300-demo runs, then octo-base's
    assert len({s["demos_dir"] for s in steps}) == 1
    plain = F.plan(cli(F.FindingsConfig, ["--preset", "finding_train_seed"]))[:3]
    assert [s["variant"]["group"] for s in plain] == ["300 demos"] * 3
    assert [_ft_args_pathless(s) for s in steps[:3]] == [_ft_args_pathless(s) for s in plain]
    assert steps[0]["demos_args"][4:] == plain[0]["demos_args"][4:]
    assert [_value(s["ft_args"], "--model") for s in steps] == ["octo_small"] * 3 + ["octo_base"] * 3
    for small, base in zip(steps[:3], steps[3:]):  # the same run but for the model
      swap = [("octo_base" if a == "octo_small" else a) for a in _ft_args_pathless(small)]
      assert swap == _ft_args_pathless(base)
    assert F.models_run(cfg, [{"variant": s["variant"]["name"]} for s in steps]) == \
        "octo_small / octo_base"
    assert F.models_run(cfg, [{"variant": steps[4]["variant"]["name"]}]) == "octo_base"
    top = dataclasses.replace(cfg, ft={**cfg.ft, "model": "octo_tiny"})  # a top-level ft.model
    assert F.models_run(top, [{"variant": s["variant"]["name"]} for s in steps]) == \
        "octo_tiny / octo_base"
  if name == "finding_proprio":  # one dataset; the second finetune reads the joint angles
    assert steps[0]["demos_dir"] == steps[1]["demos_dir"]
    assert [_value(s["ft_args"], "--proprio") for s in steps] == ["none", "qpos"]
  if name == "finding_augment":  # finding_train_seed's 300-demo run at seed 0, then less augmentation
    assert len({s["demos_dir"] for s in steps}) == 1
    plain = F.plan(cli(F.FindingsConfig, ["--preset", "finding_train_seed"]))[0]
    assert plain["variant"]["name"] == "300 demos, training seed 0"
    assert _ft_args_pathless(steps[0]) == _ft_args_pathless(plain)
    assert steps[0]["demos_args"][4:] == plain["demos_args"][4:]
    # paired with the headline's eval: the same episodes, cap and renderer; the same held-out demos
    assert all(_eval_args_pathless(s) == _eval_args_pathless(plain) for s in steps)
    assert all(s["val"]["demos"] == plain["val"]["demos"] is not None for s in steps)
    augs = [cli(FinetuneConfig, s["ft_args"]).augment for s in steps]
    seed_aug = cli(FinetuneConfig, ["--preset", "ft_default"]).augment
    assert augs == [seed_aug,
                    dataclasses.replace(seed_aug, crop_scale=(1.0, 1.0), crop_ratio=(1.0, 1.0)),
                    dataclasses.replace(seed_aug, enabled=False)]
    assert seed_aug.enabled and seed_aug.crop_scale == (0.8, 1.0)
    # the same runs but for the augmentation
    ft = [cli(FinetuneConfig, s["ft_args"]) for s in steps]
    assert all(dataclasses.replace(f, augment=seed_aug, out="") ==
               dataclasses.replace(ft[0], out="") for f in ft[1:])
  if name == "finding_chunk_exec":  # the headline's run, trained once, evaluated three ways
    plain = F.plan(cli(F.FindingsConfig, ["--preset", "finding_train_seed"]))[0]
    assert _ft_args_pathless(steps[0]) == _ft_args_pathless(plain)
    assert steps[0]["demos_args"][4:] == plain["demos_args"][4:]
    assert len({s["ft_dir"] for s in steps}) == 1
    assert [s["ft_shared_with"] for s in steps] == [None] + [steps[0]["variant"]["name"]] * 2
    assert [cli(EvalConfig, s["eval_args"]).actions_per_chunk for s in steps] == [1, 2, 4]
    assert cli(EvalConfig, plain["eval_args"]).actions_per_chunk == 1  # the default's value
    but_k = ("--actions-per-chunk",)
    assert all(_eval_args_pathless(s, but_k) == _eval_args_pathless(plain, but_k) for s in steps)
    assert all(s["val"]["demos"] == plain["val"]["demos"] is not None for s in steps)


# ------------------------------------------------------------------ report pieces


def _row(name, loss, successes, episodes=10, mean_steps=12.0):
  from mjx_octo.evaluation.stats import wilson_interval
  lo, hi = wilson_interval(successes, episodes)
  return {"variant": name, "demos": {"episodes": 300, "frames": 900, "mode": "stochastic"},
          "ft": {"final_loss": loss},
          "eval": {"pooled": {"rate": successes / episodes, "ci_low": lo, "ci_high": hi,
                              "successes": successes, "episodes": episodes,
                              "mean_steps": mean_steps if successes else None}}}


def test_final_loss_table_plot_and_note(tmp_path):
  (tmp_path / "metrics.jsonl").write_text(
      '{"step": 100, "loss": 0.5}\n{"step": 200, "loss": 0.25}\nnot json\n'
      '{"step": 300, "loss": NaN}\n')
  assert F.final_loss(tmp_path) == (0.25, 200)
  assert F.final_loss(tmp_path / "missing") == (None, None)
  rows = [_row("overhead only", 0.01, 0), _row("overhead + wrist", 0.05, 9)]
  table = F.findings_table(rows)
  lines = table.splitlines()
  assert len(lines) == 4 and "final train loss" in lines[0]
  assert "| overhead only " in lines[2] and "0.0100" in lines[2]
  assert "0.0% [0.0, 27.8] (0/10)" in lines[2]
  assert "90.0% [59.6, 98.2] (9/10)" in lines[3] and "| 12.0" in lines[3]
  assert "300 ep, 900 frames, stochastic" in lines[2]
  note = F.loss_note(rows)
  assert "Lowest final train loss: 'overhead only'" in note and "does not rank" in note
  assert "tie" in F.loss_note([_row("a", 0.1, 0), _row("b", 0.2, 0)])
  png = F.loss_vs_success_plot(rows, tmp_path / "p.png", "t")
  assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  assert F.VAL_COLUMN not in lines[0] and F.loss_notes(rows) == note
  # with held-out losses: a column after the train loss, a second note, a two-panel plot
  rows[0]["ft"]["final_val_loss"], rows[1]["ft"]["final_val_loss"] = 0.9, 0.3
  lines = F.findings_table(rows).splitlines()
  cells = [c.strip() for c in lines[3].split("|")[1:-1]]
  assert cells[2:4] == ["0.0500", "0.3000"] and F.table_columns(rows)[3] == F.VAL_COLUMN
  notes = F.loss_notes(rows)
  assert notes.startswith(note) and "Lowest held-out loss and highest success: " \
      "'overhead + wrist'" in notes
  import imageio.v3 as iio
  wide = iio.imread(F.loss_vs_success_plot(rows, tmp_path / "p2.png", "t"))
  assert wide.shape[1] > 1.8 * iio.imread(png).shape[1]


# ------------------------------------------------------------------ end to end


def micro_model(path: Path) -> Path:
  """The smoke preset's model (octo_cpu, else octo_tiny) cut to 1 layer of width 32: the same
  cameras and input sizes, a fraction of the compile time."""
  from mjx_octo.octo import load_config
  from test_finetune_data import shrink_octo

  cfg = shrink_octo(load_config(
      "octo_cpu" if (REPO / "configs" / "octo_cpu.json").exists() else "octo_tiny"))
  path.write_text(json.dumps(cfg))
  return path


@pytest.mark.slow
def test_cpu_smoke_end_to_end(tmp_path, xla_cache, capsys):
  """finding_cpu_smoke with the shipped teacher: demos once, two finetunes, two evals, the table."""
  pytest.importorskip("mjx_octo.envs.franka_reach")
  assert F.SHIPPED_TEACHER.exists()
  argv = ["--preset", "finding_cpu_smoke", "--out", str(tmp_path / "exp"), "--no-progress",
          "--model", str(micro_model(tmp_path / "micro.json"))]
  cfg = cli(F.FindingsConfig, argv)
  cfg = dataclasses.replace(cfg, ft={**cfg.ft, "compile_cache": str(xla_cache)})
  doc = F.run(cfg, argv)

  out = tmp_path / "exp"
  names = ["overhead + wrist", "overhead only"]
  saved = json.loads((out / "findings.json").read_text())
  assert [r["variant"] for r in saved["rows"]] == [r["variant"] for r in doc["rows"]] == names
  # one dataset, made by the first variant and reused by the second
  d0, d1 = (r["demos"] for r in saved["rows"])
  assert d0["dir"] == d1["dir"] and (not d0["reused"]) and d1["reused"]
  assert sorted(p.name for p in (out / "demos").iterdir() if not p.name.startswith(".")) == sorted(
      [Path(d0["dir"]).name, Path(saved["val_demos"]["dir"]).name])
  assert d0["episodes"] >= 1 and d0["frames"] >= d0["episodes"] and d0["mode"] == "stochastic"
  # the held-out demos (val_episodes 2): their own dataset, a loss for every variant
  assert saved["val_demos"]["episodes"] == 2 and Path(saved["val_demos"]["dir"]).name.startswith(
      "val_") and saved["columns"][3] == F.VAL_COLUMN
  for r in saved["rows"]:
    assert math.isfinite(r["ft"]["final_loss"]) and r["ft"]["final_loss_step"] == 3
    assert math.isfinite(r["ft"]["final_val_loss"])
    p = r["eval"]["pooled"]
    assert p["episodes"] == 2 and 0 <= p["successes"] <= 2
    assert 0.0 <= p["ci_low"] <= p["rate"] <= p["ci_high"] <= 1.0
    assert r["eval"]["seeds"] == [0]
    assert (Path(r["ft"]["dir"]) / "export").is_dir()
    ev = json.loads((Path(r["eval"]["dir"]) / "summary.json").read_text())
    assert ev["config"]["resume"] is True  # a call cut short mid-eval keeps its finished seeds
  # identical episodes for both variants: same targets and start states
  eps = [json.loads((Path(r["eval"]["dir"]) / "episodes.json").read_text())["episodes"]
         for r in saved["rows"]]
  assert [e["target"] for e in eps[0]] == [e["target"] for e in eps[1]]
  assert [e["init_qpos"] for e in eps[0]] == [e["init_qpos"] for e in eps[1]]
  # the table: header, rule, one row per variant; printed last
  table = saved["table"].splitlines()
  assert len(table) == 2 + len(names)
  assert all(table[2 + i].startswith(f"| {n} ") for i, n in enumerate(names))
  md = (out / "FINDINGS.md").read_text()
  assert saved["table"] in md and "loss_vs_success.png" in md
  # no groups of runs here: no recipe test, no plot of it
  assert saved["recipes"] is None and saved["recipes_plot"] is None and saved["recipes_note"] == ""
  assert not (out / "recipes.png").exists()
  assert (out / "loss_vs_success.png").read_bytes()[:4] == b"\x89PNG"
  assert capsys.readouterr().out.rstrip().endswith(table[-1].rstrip())

  # a rerun reuses every finished stage and gives the same table
  again = F.run(cfg, argv)
  assert again["table"] == saved["table"] and all(r["demos"]["reused"] for r in again["rows"])
  assert all(r["timings_s"] == {} for r in again["rows"])


def test_stage_reuse_marker(tmp_path):
  """A finished stage is reused only with the same arguments; other arguments are an error."""
  stage = tmp_path / "ft"
  assert not F._stage_done(stage, ["--a", "1"], "export")
  stage.mkdir()
  F._mark_done(stage, ["--a", "1"])
  assert not F._stage_done(stage, ["--a", "1"], "export")  # marker, but no export yet
  (stage / "export").mkdir()
  assert F._stage_done(stage, ["--a", "1"], "export")
  with pytest.raises(ConfigError, match=rf"{stage}: made by earlier arguments .*--fresh"):
    F._stage_done(stage, ["--a", "2"], "export")


def _eval_csv(d, policy, successes, episodes, seed):
  """An eval dir holding only episodes.csv; targets depend on the episode number alone."""
  from mjx_octo.evaluation import episodes as ep_io
  d.mkdir()
  ep_io.write_csv(d / "episodes.csv", [
      ep_io.EpisodeRecord(policy=policy, seed=seed, episode=e, success=bool(s), steps=9,
                          start_distance=0.2, final_distance=0.1, min_distance=0.1,
                          target=(0.3, 0.01 * e, 0.5), init_qpos=(0.0,) * 7)
      for e, s in zip(episodes, successes)])
  return str(d)


def test_paired_note_against_the_first_variant(tmp_path):
  """Later variants are paired with the first by (seed, episode), whatever the row order."""

  def eval_dir(name, successes, reverse):
    episodes = range(len(successes))
    d = _eval_csv(tmp_path / name, name, successes[::-1] if reverse else successes,
                  episodes[::-1] if reverse else episodes, seed=0)
    return {"variant": name, "eval": {"dir": d}}

  rows = [eval_dir("both", [1, 1, 1, 0, 0], False), eval_dir("overhead", [1, 0, 0, 0, 1], True)]
  note = F.paired_notes(rows)
  assert note == ("Paired by episode: 1 episodes succeed only with 'overhead' and 2 only with "
                  "'both' (1 both, 1 neither; exact McNemar p = 1). "
                  + compare.CHECKPOINTS_NOT_RECIPES), note
  assert rows[1]["paired_vs_first"]["only_a"] == 2 and "paired_vs_first" not in rows[0]
  assert F.paired_notes(rows[:1]) == ""
  # a pairing that fails is said in the note, never an exit that loses the finished run's report
  rows.append({"variant": "gone", "eval": {"dir": str(tmp_path / "gone")}})
  note = F.paired_notes(rows)
  assert "'gone' not paired with 'both' (train.compare: " in note and "no episodes.csv" in note
  # with no pair made, there is no p for the checkpoints-not-recipes line to speak of
  alone = F.paired_notes([rows[0], rows[2]])
  assert "not paired" in alone and compare.CHECKPOINTS_NOT_RECIPES not in alone


def test_spread_note_over_the_repeats_of_one_recipe(tmp_path):
  """Variants sharing a "group" are compared on the episodes all of them ran (Cochran's Q);
  ungrouped variants and a group of one are left out."""
  from mjx_octo.evaluation.stats import cochran_q

  def eval_dir(name, successes, group, episodes=None):
    episodes = range(len(successes)) if episodes is None else episodes
    d = _eval_csv(tmp_path / name, name, successes, episodes, seed=1)
    return {"variant": name, "group": group, "eval": {"dir": d}}

  runs = [[1, 1, 1, 1, 0, 1, 0, 0], [1, 0, 1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1, 1, 0]]
  rows = [eval_dir("plain", [1, 0, 1, 0, 1, 0, 1, 0], ""),
          eval_dir("s0", runs[0], "300 demos"),
          # run s1 lists its episodes backwards and holds one more (8): only the shared 8 count
          eval_dir("s1", (runs[1] + [1])[::-1], "300 demos", episodes=range(8, -1, -1)),
          eval_dir("s2", runs[2], "300 demos"),
          eval_dir("alone", [1] * 8, "1000 demos")]
  note = F.spread_notes(rows)
  q, p = cochran_q(np.array(runs, bool).T)
  assert note.startswith("Repeats of one recipe: '300 demos', 3 runs: 62.5%, 37.5%, 87.5% on "
                         "the 8 episodes all ran (mean 62.5%, sd 25.0 points"), note
  assert f"Cochran's Q = {q:.2f}" in note and "'1000 demos'" not in note
  spread = rows[1]["spread"]
  assert spread["runs"] == ["s0", "s1", "s2"] and spread["episodes"] == 8
  assert spread["p_value"] == pytest.approx(p) and "spread" not in rows[0]
  assert F.spread_notes(rows[:1]) == "" and F.spread_notes(rows[-1:]) == ""
  # two runs: the exact McNemar test on their discordant episodes (s0 only: 2, s1 only: 0)
  pair_note = F.spread_notes(rows[1:3])
  assert pair_note.endswith("exact McNemar p = 0.5)."), pair_note
  assert rows[1]["spread"]["test"] == "exact McNemar"
  # runs that share no episode, or an eval that cannot be read: said in the note, never an exit
  apart = [eval_dir("e0", [1, 0], "g"), eval_dir("e1", [1], "g", episodes=[0]),
           eval_dir("e2", [0], "g", episodes=[1])]  # each shares one with e0, none with all
  assert F.spread_notes(apart) == ("Repeats of one recipe: group 'g': not compared (its runs "
                                   "share no episode).")
  rows.append({"variant": "gone", "group": "300 demos", "eval": {"dir": str(tmp_path / "gone")}})
  assert "'300 demos': not compared (train.compare: " in F.spread_notes(rows)


def test_recipe_note_sets_each_group_against_the_first(tmp_path):
  """Two or more groups of two or more runs: the later group's mean against the first's on the
  episodes all their runs ran (Welch, as train.compare --recipes); else no note."""
  from mjx_octo.evaluation.stats import recipe_gap

  def eval_dir(name, successes, group):
    d = _eval_csv(tmp_path / name, name, successes, range(len(successes)), seed=1)
    return {"variant": name, "group": group, "eval": {"dir": d}}

  rows = [eval_dir("plain", [1, 0, 1, 0], ""), eval_dir("plain again", [0, 0, 1, 0], ""),
          eval_dir("p0", [1, 1, 0, 0], "plain demos"), eval_dir("p1", [1, 0, 0, 0], "plain demos"),
          eval_dir("d0", [1, 1, 1, 1], "DART"), eval_dir("d1", [1, 1, 1, 0], "DART"),
          eval_dir("lone", [1, 1, 1, 1], "one run")]
  note, recipes = F.recipe_notes(rows)
  gap = recipe_gap([0.5, 0.25], [1.0, 0.75])
  assert note.startswith("Recipes, on the 4 episodes all their runs ran:"), note
  assert [r["recipe"] for r in recipes] == ["plain demos", "DART"]  # no "one run", no ungrouped
  assert recipes[1]["vs_first"]["p_value"] == pytest.approx(gap.p_value)
  assert "'DART' against 'plain demos': +50.0 points" in note
  assert recipes[0]["runs"] == ["p0", "p1"]  # two ungrouped variants are no recipe either
  assert F.recipe_notes(rows[:4]) == ("", None)  # one group of runs: nothing to compare
  rows.append({"variant": "gone", "group": "DART", "eval": {"dir": str(tmp_path / "gone")}})
  note, recipes = F.recipe_notes(rows)
  assert note.startswith("Recipes not compared (train.compare: ") and recipes is None


def test_group_must_be_a_string():
  with pytest.raises(ConfigError, match=r"p\.json: variant 'a': \"group\" must be a string"):
    F.check_variants([{"name": "a", "group": 3}], "p.json")
