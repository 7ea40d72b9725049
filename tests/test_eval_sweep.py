"""Eval outputs: the per-episode CSV/JSON schema, the policy registry and hook, and a tiny
``python -m train.eval`` sweep end to end (random policy, a tiny teacher, a training curve)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
import types
from pathlib import Path

import jax
import numpy as np
import pytest

from mjx_octo.evaluation import episodes as ep_io
from mjx_octo.evaluation import policies
from mjx_octo.evaluation.episodes import EpisodeRecord, EpisodeSchemaError


def _records(n=5):
  rng = np.random.default_rng(0)
  return [EpisodeRecord(policy="p", seed=s, episode=i, success=bool(i % 2), steps=int(rng.integers(1, 200)),
                        start_distance=float(rng.random()), final_distance=float(rng.random() / 3),
                        min_distance=float(rng.random() / 4), target=tuple(rng.random(3).tolist()),
                        init_qpos=tuple(rng.normal(size=7).tolist()),
                        checkpoint_step=None if s == 0 else 1000)
          for s in (0, 1) for i in range(n)]


def test_schema_round_trip(tmp_path):
  recs = _records()
  ep_io.write_csv(tmp_path / "e.csv", recs)
  ep_io.write_json(tmp_path / "e.json", recs, {"policy": "p"})
  assert ep_io.read_csv(tmp_path / "e.csv") == recs  # exact: floats written with repr
  back, meta = ep_io.read_json(tmp_path / "e.json")
  assert back == recs and meta == {"policy": "p"}
  header = (tmp_path / "e.csv").read_text().splitlines()[0].split(",")
  assert tuple(header) == ep_io.CSV_COLUMNS
  doc = json.loads((tmp_path / "e.json").read_text())
  assert doc["schema_version"] == ep_io.SCHEMA_VERSION
  assert set(doc["episodes"][0]) == {f.name for f in __import__("dataclasses").fields(EpisodeRecord)}
  cols = ep_io.records_to_arrays(recs)
  assert cols["target"].shape == (10, 3) and cols["success"].sum() == 4


def test_schema_errors_name_file_and_row(tmp_path):
  ep_io.write_csv(tmp_path / "e.csv", _records(2))
  text = (tmp_path / "e.csv").read_text().splitlines()
  (tmp_path / "nocol.csv").write_text("\n".join([text[0].replace("steps,", "")] + text[1:]))
  with pytest.raises(EpisodeSchemaError, match=r"nocol.csv: missing columns \['steps'\]"):
    ep_io.read_csv(tmp_path / "nocol.csv")
  row = text[2].split(",")
  row[3] = "maybe"
  (tmp_path / "bad.csv").write_text("\n".join(text[:2] + [",".join(row)]))
  with pytest.raises(EpisodeSchemaError, match=r"bad.csv row 3: 'success'"):
    ep_io.read_csv(tmp_path / "bad.csv")
  ep_io.write_json(tmp_path / "e.json", _records(1))
  doc = json.loads((tmp_path / "e.json").read_text())
  doc["schema_version"] = 99
  (tmp_path / "v.json").write_text(json.dumps(doc))
  with pytest.raises(EpisodeSchemaError, match="schema_version 99"):
    ep_io.read_json(tmp_path / "v.json")
  doc["schema_version"] = ep_io.SCHEMA_VERSION
  del doc["episodes"][0]["target"]
  (tmp_path / "k.json").write_text(json.dumps(doc))
  with pytest.raises(EpisodeSchemaError, match=r"episodes\[0\]: missing key 'target'"):
    ep_io.read_json(tmp_path / "k.json")


def test_registry_and_lazy_hook(monkeypatch, tmp_path):
  built = {}

  def loader(checkpoint, **options):
    built.update(checkpoint=checkpoint, **options)
    return policies.RandomPolicy(name="fake-octo")

  mod = types.ModuleType("fake_octo_policy")
  mod.load_fake = loader
  monkeypatch.setitem(sys.modules, "fake_octo_policy", mod)
  policies.register_lazy_loader("fake-octo", "fake_octo_policy:load_fake")
  try:
    p = policies.build_policy("fake-octo", "/ckpt", actions_per_chunk=2)
    assert p.name == "fake-octo" and built == {"checkpoint": "/ckpt", "actions_per_chunk": 2}
  finally:
    policies.LAZY_LOADERS.pop("fake-octo", None)
    policies._LOADERS.pop("fake-octo", None)
  with pytest.raises(KeyError, match="unknown"):
    policies.build_policy("nope")
  policies.register_lazy_loader("missing-mod", "no_such_module_xyz:f")
  try:
    with pytest.raises(ImportError, match="needs module no_such_module_xyz"):
      policies.build_policy("missing-mod")
  finally:
    policies.LAZY_LOADERS.pop("missing-mod")
  assert {"random", "teacher", "octo", "octo-zero-shot"} <= set(policies.available_policies())
  for step in (300, 100):
    (tmp_path / "checkpoints" / str(step)).mkdir(parents=True)
  (tmp_path / "checkpoints" / "tmp").mkdir()
  assert [c["step"] for c in policies.list_checkpoints("random", tmp_path)] == [100, 300]


# --- the end-to-end sweep (real env and renderer) ---------------------------------------------

def make_tiny_teacher(path, seed=0):
  """A randomly initialised SAC policy, saved through the teacher checkpoint API."""
  from mjx_octo.teacher.checkpoint import NetworkSpec
  from mjx_octo.teacher.policy import make_teacher, sac_networks, save_teacher
  spec = NetworkSpec(obs_size=20, action_size=7, hidden_layer_sizes=(16, 16),
                     normalize_observations=True)
  params = sac_networks(spec).policy_network.init(jax.random.PRNGKey(seed))
  teacher = make_teacher(params, {"mean": np.zeros(20, np.float32), "std": np.ones(20, np.float32)},
                         spec)
  save_teacher(path, teacher)
  return path


@pytest.fixture(scope="module")
def real_stack():
  pytest.importorskip("mjx_octo.envs.franka_reach", reason="FrankaReach not available yet")
  pytest.importorskip("mjx_octo.teacher.policy")
  pytest.importorskip("render.batch_renderer")


# N = 2, 6 steps: the same compiled programs as test_closed_loop.py's real-env tests.
COMMON = ["--seeds", "0,1", "--num-envs", "2", "--max-steps", "6", "--num-render-workers", "1",
          "--no-progress"]


def test_tiny_sweep_end_to_end(real_stack, tmp_path, capsys):
  from train.eval import main
  tdir = make_tiny_teacher(tmp_path / "teacher")
  s_t = main(["--policy", "teacher", "--checkpoint", str(tdir), "--stochastic",
              "--video-episodes", "2", "--shadows", "True", "--out", str(tmp_path / "teacher_eval"),
              *COMMON])
  s_r = main(["--policy", "random", "--video-episodes", "0", "--out", str(tmp_path / "rand_eval"),
              *COMMON])
  out = capsys.readouterr().out
  assert out.rstrip().splitlines()[-1].startswith("| random")  # the markdown table comes last
  for s, d in ((s_t, "teacher_eval"), (s_r, "rand_eval")):
    root = tmp_path / d
    for f in ("episodes.csv", "episodes.json", "summary.json", "results.md", "steps_hist.png",
              "distance_scatter.png"):
      assert (root / f).stat().st_size > 0, f
    assert s["pooled"]["episodes"] == 4 and len(s["per_seed"]) == 2
    assert 0.0 <= s["pooled"]["ci_low"] <= s["pooled"]["rate"] <= s["pooled"]["ci_high"] <= 1.0
    recs = ep_io.read_csv(root / "episodes.csv")
    assert [(r.seed, r.episode) for r in recs] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert json.loads((root / "summary.json").read_text())["name"] == s["name"]
  assert s_t["name"] == "teacher-stoch" and s_t["info"]["params"] > 0
  assert s_t["render"]["shadows"] is True and s_r["render"] is None  # --shadows reached the video
  video = tmp_path / "teacher_eval" / s_t["files"]["video"]
  # MP4 wherever ffmpeg is installed (pyproject pins imageio-ffmpeg); GIF only without it
  has_ffmpeg = importlib.util.find_spec("imageio_ffmpeg") is not None
  assert video.suffix == (".mp4" if has_ffmpeg else ".gif") and video.stat().st_size > 1000
  # Same seeds, same episodes, whatever the policy.
  t_recs = ep_io.read_csv(tmp_path / "teacher_eval" / "episodes.csv")
  r_recs = ep_io.read_csv(tmp_path / "rand_eval" / "episodes.csv")
  assert [r.target for r in t_recs] == [r.target for r in r_recs]
  assert [r.init_qpos for r in t_recs] == [r.init_qpos for r in r_recs]
  assert t_recs[0].target != t_recs[2].target  # seed 0 and seed 1 differ
  z = np.array([r.target for r in t_recs])[:, 2]
  assert ((z >= 0.40 - 1e-6) & (z <= 0.75 + 1e-6)).all()  # the contract's target zone
  # --tables-from combines earlier outputs into one headline table.
  main(["--tables-from", str(tmp_path / "teacher_eval"), str(tmp_path / "rand_eval")])
  table = capsys.readouterr().out
  assert "teacher-stoch" in table and "| random" in table


def test_training_curve(real_stack, tmp_path):
  from train.eval import main
  run = tmp_path / "run"
  for step in (100, 200):
    make_tiny_teacher(run / "checkpoints" / str(step), seed=step)
  (run / "metrics.jsonl").write_text("\n".join(json.dumps(
      {"step": s, "loss": 1.0 / s, **({"val_loss": 2.0 / s} if s > 100 else {})})
      for s in (50, 100, 150, 200)))
  s = main(["--policy", "teacher", "--checkpoint", str(run), "--training-curve",
            "--video-episodes", "0", "--out", str(tmp_path / "curve"), *COMMON])
  assert [c["step"] for c in s["curve"]] == [100, 200]
  assert [c["loss"] for c in s["curve"]] == [pytest.approx(0.01), pytest.approx(0.005)]
  assert [c["val_loss"] for c in s["curve"]] == [None, pytest.approx(0.01)]  # none by step 100
  md = (tmp_path / "curve" / "results.md").read_text()
  rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[1:-1]]
          for ln in md.splitlines() if ln.startswith("| 100") or ln.startswith("| 200")}
  assert "held-out loss |" in md and rows["100"][-2:] == ["0.01", "—"]
  assert rows["200"][-2:] == ["0.005", "0.01"]
  assert (tmp_path / "curve" / "success_curve.png").stat().st_size > 0
  recs = ep_io.read_csv(tmp_path / "curve" / "episodes.csv")
  assert sorted({r.checkpoint_step for r in recs}) == [100, 200] and len(recs) == 8


def test_resume_keeps_the_seeds_a_cut_run_finished(real_stack, tmp_path, monkeypatch, capsys):
  """A sweep stopped after seed 0 (a device call's deadline) reruns only seed 1 with --resume."""
  import mjx_octo.evaluation.closed_loop as cl
  from train.eval import main
  full = tmp_path / "full"
  main(["--policy", "random", "--video-episodes", "0", "--out", str(full), *COMMON])
  real, calls, stop = cl.run_closed_loop, [], {"at_seed_1": True}

  def run(policy, num_envs, seed, **kw):
    calls.append(seed)
    if seed == 1 and stop["at_seed_1"]:
      raise KeyboardInterrupt  # what SIGTERM's kill leaves: seed 0 on disk, no summary
    return real(policy, num_envs, seed, **kw)

  monkeypatch.setattr(cl, "run_closed_loop", run)
  cut = tmp_path / "cut"
  args = ["--policy", "random", "--video-episodes", "0", "--out", str(cut), *COMMON]

  def cut_then_resume(*extra_cut, resume=("--resume",)):
    stop["at_seed_1"] = True
    with pytest.raises(KeyboardInterrupt):
      main([*args, *extra_cut])
    stop["at_seed_1"], calls[:] = False, []
    capsys.readouterr()
    s = main([*args, *resume])
    return s, capsys.readouterr().out

  # a label and a video are no reason to rerun; the video draws a reused episode too
  s, log = cut_then_resume(resume=("--resume", "--name", "renamed", "--video-episodes", "4"))
  assert calls == [1] and s["reused_seeds"] == [{"seed": 0, "checkpoint_step": None}]
  assert "seed 0: reused" in log
  assert {v["seed"] for v in s["files"]["video_episodes"]} == {0, 1}
  a, b = ep_io.read_csv(full / "episodes.csv"), ep_io.read_csv(cut / "episodes.csv")
  assert {r.policy for r in b} == {"renamed"}
  assert [dataclasses.replace(r, policy="") for r in a] == [
      dataclasses.replace(r, policy="") for r in b]  # the same episodes, outcomes and distances
  assert not (cut / "partial").exists()  # a finished sweep leaves no partial files

  # another setting that reaches the policy: the saved seed runs again, and the log says why
  s, log = cut_then_resume("--sampler", "official")
  assert calls == [0, 1] and s["reused_seeds"] == []
  assert "settings sampler: 'official' -> 'clip-x0'" in log

  # a damaged file (a crash mid-write) runs again instead of failing the sweep
  stop["at_seed_1"] = True
  with pytest.raises(KeyboardInterrupt):
    main(args)
  (cut / "partial" / "seed_0.npz").write_bytes(b"PK\x03\x04 cut short")
  stop["at_seed_1"], calls[:] = False, []
  main([*args, "--resume"])
  assert calls == [0, 1] and "unreadable" in capsys.readouterr().out

  # a plain run starts clean, so a later --resume cannot take a seed from before it
  stop["at_seed_1"] = True
  with pytest.raises(KeyboardInterrupt):
    main(args)
  stale = (cut / "partial" / "seed_0.npz").read_bytes()
  with pytest.raises(KeyboardInterrupt):
    main([*args, "--seeds", "1,0"])  # the plain rerun dies at once, before any seed is saved
  assert not (cut / "partial").exists() and stale


def test_partial_fingerprint_follows_settings_and_checkpoint_files(tmp_path, monkeypatch):
  import os

  from mjx_octo.evaluation import partial
  ckpt = tmp_path / "ckpt"
  (ckpt / "params").mkdir(parents=True)
  (ckpt / "params" / "w.bin").write_bytes(b"1234")
  cfg = {"policy": "octo", "checkpoint": str(ckpt), "seeds": "0,1", "max_steps": 200,
         "name": "a", "progress": True, "out": "x"}
  fp = partial.fingerprint(cfg)
  assert partial.fingerprint({**cfg, "name": "b", "progress": False, "out": "y"}) == fp
  assert partial.fingerprint({**cfg, "max_steps": 100}) != fp
  assert partial.fingerprint({**cfg, "seeds": "1,2"}) != fp  # a loader is handed the first seed
  monkeypatch.setenv("MJX_OCTO_SPIECE_MODEL", "/some/spiece.model")
  assert partial.fingerprint(cfg) != fp
  monkeypatch.delenv("MJX_OCTO_SPIECE_MODEL")
  # an eval whose --out lies inside the checkpoint dir does not change the checkpoint's identity
  (ckpt / "eval" / "partial").mkdir(parents=True)
  (ckpt / "eval" / "partial" / "seed_0.npz").write_bytes(b"x")
  assert partial.fingerprint(cfg, ckpt / "eval") == fp
  st = (ckpt / "params" / "w.bin").stat()  # retrained into the same dir: same size, new mtime
  os.utime(ckpt / "params" / "w.bin", ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
  assert partial.fingerprint(cfg, ckpt / "eval") != fp
  # the code that ran: a source edit reruns the seed, fresh bytecode does not
  code = tmp_path / "pkg"
  (code / "__pycache__").mkdir(parents=True)
  (code / "env.py").write_text("GAIN = 1.0\n")
  fp_code = partial.fingerprint(cfg, code_roots=[code])
  assert fp_code != fp
  (code / "__pycache__" / "env.cpython-311.pyc").write_bytes(b"\x00")
  assert partial.fingerprint(cfg, code_roots=[code]) == fp_code
  (code / "env.py").write_text("GAIN = 2.0\n")
  changed = partial.fingerprint(cfg, code_roots=[code])
  assert changed != fp_code and "the code changed" in partial._differences(fp_code, changed)
  # train.eval hashes the three packages an episode runs through, wherever they are installed
  from train.eval import _code_roots
  roots = _code_roots()
  assert sorted(r.name for r in roots) == ["mjx_octo", "render", "train"]
  assert all((r / "__init__.py").is_file() for r in roots)
  # and a --policy-module outside them: a module file by its own content
  (tmp_path / "mods").mkdir()
  (tmp_path / "mods" / "my_policy_loader.py").write_text("SCALE = 1\n")
  monkeypatch.syspath_prepend(str(tmp_path / "mods"))
  extra = _code_roots(("my_policy_loader",))
  assert extra[:3] == roots and extra[3] == tmp_path / "mods" / "my_policy_loader.py"
  before = partial.code_digest(extra)
  (tmp_path / "mods" / "my_policy_loader.py").write_text("SCALE = 2\n")
  assert partial.code_digest(extra) != before
  # ... and train.eval hands them to the fingerprint it checks a resume against
  import train.eval as ev
  seen = []

  class Stop(Exception):
    pass

  def fingerprint(config, out=None, code_roots=()):
    seen.append(list(code_roots))
    raise Stop

  monkeypatch.setattr(partial, "fingerprint", fingerprint)
  with pytest.raises(Stop):
    ev.main(["--policy", "teacher", "--checkpoint", str(tmp_path), "--out", str(tmp_path / "e"),
             "--policy-module", "my_policy_loader"])
  assert seen == [extra]


def test_resume_of_a_training_curve_builds_only_what_it_runs(real_stack, tmp_path, monkeypatch,
                                                             capsys):
  """A curve cut in its last checkpoint reruns that checkpoint's missing seed alone, and does
  not build the policies of checkpoints whose seeds are all saved."""
  import mjx_octo.evaluation.closed_loop as cl
  import train.eval as ev
  run = tmp_path / "run"
  for step in (100, 200):
    make_tiny_teacher(run / "checkpoints" / str(step), seed=step)
  args = ["--policy", "teacher", "--checkpoint", str(run), "--training-curve",
          "--video-episodes", "0", *COMMON]
  full = ev.main([*args, "--out", str(tmp_path / "full")])
  real_run, real_build = cl.run_closed_loop, policies.build_policy
  calls, built, cut = [], [], {"on": True}

  def run_seed(policy, num_envs, seed, checkpoint_step=None, **kw):
    calls.append((checkpoint_step, seed))
    if cut["on"] and (checkpoint_step, seed) == (200, 1):
      raise KeyboardInterrupt
    return real_run(policy, num_envs, seed, checkpoint_step=checkpoint_step, **kw)

  def build(kind, checkpoint, **kw):
    built.append(Path(checkpoint).name)
    return real_build(kind, checkpoint, **kw)

  monkeypatch.setattr(cl, "run_closed_loop", run_seed)
  monkeypatch.setattr(policies, "build_policy", build)
  out = ["--out", str(tmp_path / "cut")]
  with pytest.raises(KeyboardInterrupt):
    ev.main([*args, *out])
  assert sorted((tmp_path / "cut" / "partial").iterdir()) == [
      tmp_path / "cut" / "partial" / f for f in
      ("seed_0_step_100.npz", "seed_0_step_200.npz", "seed_1_step_100.npz")]
  cut["on"], calls[:], built[:] = False, [], []
  capsys.readouterr()
  s = ev.main([*args, *out, "--resume"])
  assert calls == [(200, 1)] and built == ["200"]
  assert "checkpoint step 100: all 2 seed(s) reused" in capsys.readouterr().out
  assert [c["pooled"] for c in s["curve"]] == [c["pooled"] for c in full["curve"]]
  assert len(s["reused_seeds"]) == 3
  a = ep_io.read_csv(tmp_path / "full" / "episodes.csv")
  b = ep_io.read_csv(tmp_path / "cut" / "episodes.csv")
  assert a == b  # the same episodes, step by step


def test_reports_are_written_whole_or_not_at_all(tmp_path, monkeypatch):
  """write_text_atomic (results.md, FINDINGS.md, compare.md, episodes.csv, every JSON): a write
  that fails midway leaves the old file as it was and no temp file beside it."""
  from mjx_octo.config import write_json, write_text_atomic

  path = tmp_path / "run" / "results.md"
  write_text_atomic(path, "first\n")  # makes the folder
  write_text_atomic(path, "second\n")
  assert path.read_text() == "second\n"
  real = Path.write_text

  def half_then_fail(self, text, *a, **k):
    real(self, text[: len(text) // 2], *a, **k)
    raise OSError("disk full")

  monkeypatch.setattr(Path, "write_text", half_then_fail)
  with pytest.raises(OSError, match="disk full"):
    write_text_atomic(path, "third, longer\n")
  with pytest.raises(OSError, match="disk full"):
    write_json(tmp_path / "run" / "summary.json", {"a": 1})
  monkeypatch.undo()
  assert path.read_text() == "second\n"
  assert not (tmp_path / "run" / "summary.json").exists()
  assert [p.name for p in path.parent.iterdir()] == ["results.md"]
