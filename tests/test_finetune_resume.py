"""Finetune checkpoints: an interrupted-then-resumed run equals an uninterrupted one (stopped
in process, and killed with SIGTERM in a subprocess), NaN stops keep the last good checkpoint,
and mismatched datasets / checkpoints fail with a clear message before any training."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import shared_xla_cache
from test_finetune_data import micro_model_preset, micro_run_args, write_tiny_dataset
from mjx_octo.finetune import checkpointing as C

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def work(tmp_path_factory):
  root = tmp_path_factory.mktemp("ft_resume")
  write_tiny_dataset(root / "data")
  micro_model_preset(root / "micro.json")
  return root


def args(work, out, **over):
  return micro_run_args(work, out=work / out, **{"compile-cache": shared_xla_cache(work.parent), **over})


def params_at(run_dir: Path, step: int):
  ck = C.Checkpointer(run_dir / "checkpoints", keep=100, async_save=False)
  try:
    return jax.tree.map(np.asarray, ck.restore_raw(step))
  finally:
    ck.close()


def assert_same(a, b):
  la, lb = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(b)
  assert [p for p, _ in la] == [p for p, _ in lb]
  for (p, x), (_, y) in zip(la, lb):
    np.testing.assert_array_equal(x, y, err_msg=jax.tree_util.keystr(p))


@pytest.fixture(scope="module")
def straight(work):
  """The reference: 6 uninterrupted steps."""
  from train import octo_ft
  res = octo_ft.main(args(work, "straight", **{"num-steps": 6}))
  assert res["status"] == "done" and res["steps"] == 6
  return work / "straight"


def test_stop_and_resume_equals_uninterrupted(work, straight):
  from train import octo_ft
  first = octo_ft.main(args(work, "resumed", **{"num-steps": 6, "stop-at-step": 3}))
  assert first["status"] == "stopped" and first["steps"] == 3
  assert C.Checkpointer(work / "resumed" / "checkpoints").latest_step() == 3
  second = octo_ft.main(args(work, "resumed", **{"num-steps": 6}))
  assert second["status"] == "done" and second["start_step"] == 3
  assert_same(params_at(work / "resumed", 6), params_at(straight, 6))
  # losses logged after the resume are those of the uninterrupted run
  rows = lambda d: {r["step"]: r["loss"] for r in map(json.loads, (d / "metrics.jsonl").open())}
  a, b = rows(straight), rows(work / "resumed")
  assert sorted(b) == sorted(a) and all(a[s] == b[s] for s in a)
  # the export is an octo-layout model with the action statistics
  assert (straight / "export" / "config.json").exists()
  stats = json.loads((straight / "export" / "dataset_statistics.json").read_text())
  assert len(stats["action"]["mean"]) == 7 and len(stats["action"]["std"]) == 7


def test_time_limit_ends_training_like_num_steps(work, straight):
  """--time-limit-s (a lease's length) stops early, then checkpoints and exports as at the end;
  the state reached is the uninterrupted run's at that step."""
  from train import octo_ft
  res = octo_ft.main(args(work, "timed", **{"num-steps": 6, "time-limit-s": 1e-6, "log-every": 2,
                                            "steps-per-call": 2}))
  assert res["status"] == "time_limit" and res["steps"] == 2  # the first call always runs
  assert C.Checkpointer(work / "timed" / "checkpoints").latest_step() == 2
  assert (work / "timed" / "export" / "config.json").exists()
  a = np.concatenate([np.ravel(x) for x in jax.tree.leaves(params_at(work / "timed", 2))])
  b = np.concatenate([np.ravel(x) for x in jax.tree.leaves(params_at(straight, 2))])
  assert np.linalg.norm(a - b) <= 1e-5 * np.linalg.norm(b)  # fused steps: float rounding only


def test_host_prefetch_and_fused_steps_match(work, straight, caplog, capsys):
  """The fallback for datasets that do not fit on the device, with 2 steps per jitted call.
  Run with --no-progress: one plain log line per metrics row, and no progress bar."""
  from train import octo_ft
  lg = logging.getLogger("octo_ft")  # it does not propagate to the root, where caplog listens
  lg.addHandler(caplog.handler)
  try:
    res = octo_ft.main(args(work, "host", **{"num-steps": 6, "data-on-device": "no",
                                             "steps-per-call": 2, "prefetch": 2,
                                             "no-progress": True}))
  finally:
    lg.removeHandler(caplog.handler)
  assert res["data"] == "host-prefetch" and res["status"] == "done"
  rows = lambda d: [json.loads(l) for l in (d / "metrics.jsonl").open()]
  np.testing.assert_allclose([r["loss"] for r in rows(work / "host")],
                             [r["loss"] for r in rows(straight)], rtol=1e-5)
  lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("step ")]
  assert [line.split()[1] for line in lines] == [f"{r['step']}/6" for r in rows(work / "host")]
  assert all(f"loss {r['loss']:.4f}" in line for line, r in zip(lines, rows(work / "host")))
  assert "finetune:" not in capsys.readouterr().err  # tqdm's bar is off
  a = np.concatenate([np.ravel(x) for x in jax.tree.leaves(params_at(work / "host", 6))])
  b = np.concatenate([np.ravel(x) for x in jax.tree.leaves(params_at(straight, 6))])
  assert np.linalg.norm(a - b) <= 1e-5 * np.linalg.norm(b)


def test_sigterm_saves_and_resumes(work, straight):
  out = work / "sigterm"
  env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}
  run_args = args(work, "sigterm", **{"num-steps": 10_000, "checkpoint-every": 1000})
  cmd = [sys.executable, "-m", "train.octo_ft", *run_args]
  proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True)
  try:
    deadline = time.time() + 180
    metrics = out / "metrics.jsonl"
    while time.time() < deadline and proc.poll() is None:
      if metrics.exists() and len(metrics.read_text().splitlines()) >= 2:
        break
      time.sleep(0.2)
    assert proc.poll() is None, proc.stdout.read()
    proc.send_signal(signal.SIGTERM)
    log, _ = proc.communicate(timeout=120)
  finally:
    if proc.poll() is None:
      proc.kill()
  assert proc.returncode == 0, log
  res = json.loads((out / "results.json").read_text())
  assert res["status"] == "interrupted", log
  s = res["steps"]
  assert 2 <= s < 10_000 and C.Checkpointer(out / "checkpoints").latest_step() == s
  assert "SIGTERM" in log
  if s < 6:  # resume the killed run to the reference's 6 steps: same params
    from train import octo_ft
    octo_ft.main(args(work, "sigterm", **{"num-steps": 6, "checkpoint-every": 1000}))
    assert_same(params_at(out, 6), params_at(straight, 6))


def test_nonfinite_loss_stops_and_keeps_last_good_checkpoint(work, monkeypatch):
  from mjx_octo.finetune import data as data_lib
  from train import octo_ft
  first = octo_ft.main(args(work, "nan", **{"num-steps": 40, "stop-at-step": 2}))
  assert first["status"] == "stopped"
  real = data_lib.normalize_actions

  def poisoned(actions, mean, std):  # a NaN label in the last frames: hit a few steps later
    out = real(actions, mean, std)
    out[-3:] = np.nan
    return out

  monkeypatch.setattr(data_lib, "normalize_actions", poisoned)
  res = octo_ft.main(args(work, "nan", **{"num-steps": 40, "checkpoint-every": 1}))
  assert res["status"] == "diverged", res
  bad = int(res["error"].split("at step ")[1].split()[0])
  assert "non-finite loss" in res["error"] and 2 < bad <= 40
  ck = C.Checkpointer(work / "nan" / "checkpoints")
  assert res["last_checkpoint"] == ck.latest_step() == bad - 1  # every good step was saved
  assert f"checkpoints/{bad - 1}" in res["error"]
  assert not (work / "nan" / "export").exists()


def test_mismatched_inputs_fail_before_training(work, straight, tmp_path):
  import json as _json
  from train import octo_ft
  # a model preset whose head is not 7-dim: the dataset/model check names both
  preset6 = _json.loads((work / "micro.json").read_text())
  preset6["model"]["heads"]["action"]["kwargs"]["action_dim"] = 6
  (tmp_path / "micro6.json").write_text(_json.dumps(preset6))
  with pytest.raises(SystemExit, match="action_dim 6 but the dataset's actions are 7-dim"):
    octo_ft.main(args(work, tmp_path / "o1", model=tmp_path / "micro6.json"))
  assert not (tmp_path / "o1" / "metrics.jsonl").exists()
  # resuming a checkpoint with a model of other input sizes, or another action chunk (a dataset
  # of other sizes is not structural: its frames are resized to the model's)
  micro_model_preset(tmp_path / "micro16.json", sizes=(16, 8))
  with pytest.raises(SystemExit, match=r"checkpoints/6: checkpoint has image_shapes"):
    octo_ft.main(args(work, "straight", model=tmp_path / "micro16.json", **{"num-steps": 8}))
  with pytest.raises(SystemExit, match="checkpoint has action_horizon=4 but this run has 2"):
    octo_ft.main(args(work, "straight", **{"num-steps": 8, "action-horizon": 2}))
  with pytest.raises(C.CheckpointMismatch, match="action_dim=7"):
    C.check_meta({"action_dim": 7}, {"action_dim": 6}, "ckpt")
  # a pretrained checkpoint whose camera no resize can fit (1 channel): named, before training
  from mjx_octo.octo import checkpoint as octo_ckpt
  gray = tmp_path / "gray_export"
  batch = octo_ckpt.read_example_batch(straight / "export")
  batch["observation"]["image_wrist"] = batch["observation"]["image_wrist"][..., :1]
  octo_ckpt.write_metadata(gray, octo_ckpt.read_config(straight / "export"), batch,
                           octo_ckpt.read_dataset_statistics(straight / "export"))
  with pytest.raises(SystemExit, match=r"example_batch.msgpack: image_wrist frames have 3 "
                                       r"channels .* but the model reads 1"):
    octo_ft.main(args(work, tmp_path / "o2", pretrained=gray))
  # a dataset without the camera the model reads
  with pytest.raises(SystemExit, match="--cameras wants .wrist2."):
    octo_ft.main(args(work, tmp_path / "o3", cameras=["primary", "wrist2"]))
  # a full --out with --no-resume
  with pytest.raises(SystemExit, match="already holds checkpoints"):
    octo_ft.main(args(work, "straight", **{"no-resume": True}))
  assert sorted(p.name for p in (straight / "checkpoints").iterdir() if p.name.isdigit()) == \
      ["2", "4", "6"]  # nothing was trained or overwritten


def test_proprio_run_exports_its_stats_and_its_policy_reads_the_state(work, straight, tmp_path):
  """--proprio qpos end to end: the model gains a low-dim tokenizer, the export carries the
  proprio statistics, train.eval's loader reads the env state with them, and a checkpoint made
  without proprio refuses to resume with it."""
  from mjx_octo.evaluation.policies import build_policy
  from mjx_octo.octo import checkpoint as octo_ckpt
  from train import octo_ft
  res = octo_ft.main(args(work, tmp_path / "p", proprio="qpos", **{"num-steps": 2}))
  assert res["status"] == "done"
  export = tmp_path / "p" / "export"
  config = octo_ckpt.read_config(export)
  tok = config["model"]["observation_tokenizers"]["proprio"]
  assert tok["name"] == "LowdimObsTokenizer" and tok["kwargs"]["obs_keys"] == ["proprio"]
  assert config["finetune"]["proprio"] == "qpos"
  stats = octo_ckpt.read_dataset_statistics(export)
  from mjx_octo.dataset import load_dataset
  state = load_dataset(work / "data")["state"][:, :7]
  np.testing.assert_allclose(stats["proprio"]["mean"], state.mean(0), rtol=1e-4, atol=1e-6)
  pol = build_policy("octo", str(export))
  assert pol.proprio_dim == 7 and pol.info["input"].endswith("proprio(7)")
  base = {"image_primary": np.zeros((2, 32, 32, 3), np.uint8),
          "image_wrist": np.zeros((2, 16, 16, 3), np.uint8)}
  rng = np.random.default_rng(0)
  s1, s2 = (rng.normal(size=(2, 20)).astype(np.float32) for _ in range(2))
  key = jax.random.PRNGKey(0)
  act = lambda s: np.asarray(pol.act(pol.init_carry(2), {**base, "state": s}, key)[1])
  np.testing.assert_array_equal(act(s1), act(s1.copy()))
  assert not np.allclose(act(s1), act(s2))  # the action depends on the joint angles
  s3 = s1.copy()
  s3[:, 7:] += 5.0  # qvel, fingertip, target: not part of --proprio qpos
  np.testing.assert_array_equal(act(s1), act(s3))
  with pytest.raises(SystemExit, match="checkpoint has proprio='none' but this run has 'qpos'"):
    octo_ft.main(args(work, "straight", proprio="qpos", **{"num-steps": 8}))
  # a checkpoint from before the key existed was images only, and is compared as such
  with pytest.raises(C.CheckpointMismatch, match="proprio='none'"):
    C.check_meta({"action_dim": 7}, {"action_dim": 7, "proprio": "qpos"}, "ckpt")
  assert C.check_meta({"action_dim": 7}, {"action_dim": 7, "proprio": "none"}, "ckpt") == []
  # --pretrained from this export with another proprio width: named before anything is built
  with pytest.raises(SystemExit, match=r"proprio input is 7-dim but --proprio qpos_qvel gives 14"):
    octo_ft.main(args(work, tmp_path / "p14", pretrained=export, proprio="qpos_qvel"))
