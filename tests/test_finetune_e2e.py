"""End to end: random teacher -> rollouts + renderer -> dataset -> micro Octo -> a few train steps
-> closed-loop eval on 2 MJX envs (results JSON, MP4, export) -> ``train.eval``'s octo loader.
Plus the eval policy's bookkeeping (history window, chunks, units) on a stand-in model."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from test_finetune_data import micro_run_args
from test_findings import micro_model

REPO = Path(__file__).resolve().parents[1]


class _Transformer:
  def __call__(self, obs, tasks, tpm, train=False):
    return {"obs": obs, "tpm": tpm}


class _Head:
  horizon, dim = 4, 7
  clip_x0_seen: list = []  # the diffusion update each traced call asked for

  def predict_action(self, out, rng=None, train=False, clip_x0=None):
    """Chunk entries encode what the model saw: h*100 + frame id (pixel) of window slot h%W."""
    self.clip_x0_seen.append(clip_x0)
    img = out["obs"]["image_primary"][:, :, 0, 0, 0].astype(jnp.float32)  # (N, W)
    tpm = out["tpm"].astype(jnp.float32)
    w = img.shape[1]
    h = jnp.arange(self.horizon)
    vals = h[None] * 100.0 + img[:, h % w] + 1000.0 * tpm[:, h % w]
    return jnp.broadcast_to(vals[:, :, None], (img.shape[0], self.horizon, self.dim))


class FakeModule:
  """Stand-in for OctoModule.apply(..., method=body): no params, deterministic chunks."""
  octo_transformer = _Transformer()
  heads = {"action": _Head()}

  def apply(self, variables, method):
    return method(self)


def test_policy_history_window_chunks_and_units():
  from mjx_octo.finetune.policy import OctoPolicy
  mean, std = np.full(7, 0.5, np.float32), np.full(7, 2.0, np.float32)
  shapes = {"image_primary": (4, 4, 3), "image_wrist": (2, 2, 3)}

  def frames(t):
    p = np.zeros((2, 4, 4, 3), np.uint8)
    p[:, 0, 0, 0] = [t + 1, t + 11]  # env 0 sees frame id t+1, env 1 t+11
    return {"state": np.zeros((2, 20), np.float32), "image_primary": p,
            "image_wrist": np.zeros((2, 2, 2, 3), np.uint8)}

  def raw(action):  # env units -> the normalised value the head produced
    return (np.asarray(action) * 0.1 - mean) / std

  for k in (1, 2):
    pol = OctoPolicy(FakeModule(), {}, {}, mean, std, window=2, action_horizon=4, action_dim=7,
                     image_shapes=shapes, actions_per_chunk=k)
    carry = pol.init_carry(2)
    seen = []
    for t in range(4):
      carry, a = pol.act(carry, frames(t), jax.random.PRNGKey(t))
      assert a.shape == (2, 7) and np.all(np.abs(a) <= 1)
      seen.append(raw(a)[:, 0])
    # units: radians = a * std + mean, env action = radians / 0.1, clipped to [-1, 1]
    assert np.all(np.abs(np.asarray(a)) == 1.0)  # these fake values are far out of range
  # unclipped check with a scale that keeps values in range
  pol = OctoPolicy(FakeModule(), {}, {}, np.zeros(7), np.full(7, 1e-5), window=2, action_horizon=4,
                   action_dim=7, image_shapes=shapes, actions_per_chunk=2)
  carry = pol.init_carry(2)
  vals = []
  for t in range(4):
    carry, a = pol.act(carry, frames(t), jax.random.PRNGKey(t))
    vals.append(np.asarray(a)[:, 0] * 0.1 / 1e-5)
  vals = np.round(np.stack(vals)).astype(int)  # (t, env)
  # t=0: new chunk; slot 0 = h0 on window slot 0 (padded: first frame repeated, tpm False)
  assert vals[0].tolist() == [1, 11]
  # t=1: same chunk, entry h=1 -> window slot 1 (current frame at t=0, valid) = 100 + 1 + 1000
  assert vals[1].tolist() == [1101, 1111]
  # t=2: replan; window = frames (t=1, t=2), both valid: h0 -> slot 0 = frame of t=1
  assert vals[2].tolist() == [1002, 1012]
  assert vals[3].tolist() == [1103, 1113]
  # frames of another size are resized to the model's (8x8 -> 4x4 area average); other
  # channel counts cannot be
  big = np.zeros((2, 8, 8, 3), np.uint8)
  big[:, :2, :2, 0] = 40
  carry2, a = pol.act(pol.init_carry(2), {**frames(0), "image_primary": big},
                      jax.random.PRNGKey(0))
  assert carry2["hist"]["image_primary"].shape == (2, 2, 4, 4, 3)
  assert np.all(np.asarray(carry2["hist"]["image_primary"])[:, :, 0, 0, 0] == 40)
  with pytest.raises(ValueError, match="channels"):
    pol.act(carry, {**frames(0), "image_primary": np.zeros((2, 4, 4, 4), np.uint8)},
            jax.random.PRNGKey(0))
  with pytest.raises(ValueError, match="actions_per_chunk"):
    OctoPolicy(FakeModule(), {}, {}, mean, std, window=2, action_horizon=4, action_dim=7,
               image_shapes=shapes, actions_per_chunk=5)
  # the diffusion update: clip-x0 (the default) clips x0 at the head's max_action; official
  # passes nothing, so the head runs octo's own update
  for sampler, want in (("clip-x0", 3.0), ("official", None)):
    _Head.clip_x0_seen.clear()
    p = OctoPolicy(FakeModule(), {}, {}, mean, std, window=2, action_horizon=4, action_dim=7,
                   image_shapes=shapes, sampler=sampler, max_action=3.0)
    p.act(p.init_carry(2), frames(0), jax.random.PRNGKey(0))
    assert _Head.clip_x0_seen == [want] and p.info["sampler"] == sampler
  with pytest.raises(ValueError, match="--sampler 'ddim'"):
    OctoPolicy(FakeModule(), {}, {}, mean, std, window=2, action_horizon=4, action_dim=7,
               image_shapes=shapes, sampler="ddim")


def test_policy_temporal_ensemble_averages_the_chunks_predicting_now():
  from mjx_octo.finetune.policy import OctoPolicy
  shapes = {"image_primary": (4, 4, 3), "image_wrist": (2, 2, 3)}
  std = np.full(7, 1e-5, np.float32)  # keeps the fake chunk values inside the env's [-1, 1]

  def frames(t):
    p = np.zeros((2, 4, 4, 3), np.uint8)
    p[:, 0, 0, 0] = [t + 1, t + 11]
    return {"state": np.zeros((2, 20), np.float32), "image_primary": p,
            "image_wrist": np.zeros((2, 2, 2, 3), np.uint8)}

  def units(a):  # env action -> the normalised head value
    return np.asarray(a) * 0.1 / 1e-5

  plain = OctoPolicy(FakeModule(), {}, {}, np.zeros(7), std, window=2, action_horizon=4,
                     action_dim=7, image_shapes=shapes)
  carry, chunks = plain.init_carry(2), []
  for t in range(6):
    carry, _ = plain.act(carry, frames(t), jax.random.PRNGKey(t))
    chunks.append(np.asarray(carry["chunk"]))  # (env, horizon, dim): the chunk made at step t
  for exp_weight in (0.0, 1.0):
    pol = OctoPolicy(FakeModule(), {}, {}, np.zeros(7), std, window=2, action_horizon=4,
                     action_dim=7, image_shapes=shapes, ensemble=exp_weight)
    carry = pol.init_carry(2)
    for t in range(6):
      carry, a = pol.act(carry, frames(t), jax.random.PRNGKey(t))
      made = list(range(max(0, t - 3), t + 1))  # oldest first: the chunks that cover step t
      w = np.exp(-exp_weight * np.arange(len(made)))  # octo's: the oldest weighs 1
      want = sum(wi * chunks[m][:, t - m, 0] for wi, m in zip(w, made)) / w.sum()
      np.testing.assert_allclose(units(a)[:, 0], want, rtol=1e-4)
    assert pol.info["ensemble_exp_weight"] == exp_weight
  # at t = 0 only the fresh chunk exists: the ensemble acts as the plain policy does
  c0, a0 = pol.act(pol.init_carry(2), frames(0), jax.random.PRNGKey(0))
  np.testing.assert_allclose(units(a0)[:, 0], chunks[0][:, 0, 0], rtol=1e-4)
  with pytest.raises(ValueError, match="--actions-per-chunk 1"):
    OctoPolicy(FakeModule(), {}, {}, np.zeros(7), std, window=2, action_horizon=4, action_dim=7,
               image_shapes=shapes, ensemble=0.0, actions_per_chunk=2)
  with pytest.raises(ValueError, match="--ensemble-exp-weight"):
    OctoPolicy(FakeModule(), {}, {}, np.zeros(7), std, window=2, action_horizon=4, action_dim=7,
               image_shapes=shapes, ensemble=-1.0)


class _NoisyHead:
  def predict_action(self, out, rng=None, train=False, clip_x0=None, sample_shape=()):
    n = out["obs"]["image_primary"].shape[0]  # tiny values: the env action stays unclipped
    return 1e-5 * jax.random.normal(rng, (*sample_shape, n, 4, 7))


class NoisyModule(FakeModule):
  heads = {"action": _NoisyHead()}


def test_policy_num_samples_averages_denoised_chunks():
  from mjx_octo.finetune.policy import OctoPolicy
  shapes = {"image_primary": (4, 4, 3)}
  obs = {"image_primary": np.zeros((3, 4, 4, 3), np.uint8)}
  key = jax.random.PRNGKey(7)
  head = _NoisyHead()
  chunks = head.predict_action({"obs": obs}, rng=key, sample_shape=(8,))  # (8, N, 4, 7)

  def first_action(num_samples):
    pol = OctoPolicy(NoisyModule(), {}, {}, np.zeros(7), np.ones(7), window=1, action_horizon=4,
                     action_dim=7, image_shapes=shapes, num_samples=num_samples)
    return np.asarray(pol.act(pol.init_carry(3), obs, key)[1]) * 0.1  # back to normalised

  np.testing.assert_allclose(first_action(8), np.mean(chunks, axis=0)[:, 0], rtol=1e-5, atol=1e-12)
  np.testing.assert_allclose(first_action(1), head.predict_action({"obs": obs}, rng=key)[:, 0],
                             rtol=1e-5, atol=1e-12)
  # the mean of 8 standard normals has a third of one sample's spread
  assert np.std(first_action(8)) < 0.6 * np.std(first_action(1))
  with pytest.raises(ValueError, match="--num-samples"):
    OctoPolicy(NoisyModule(), {}, {}, np.zeros(7), np.ones(7), window=1, action_horizon=4,
               action_dim=7, image_shapes=shapes, num_samples=0)


class _ProprioHead:
  def predict_action(self, out, rng=None, train=False, clip_x0=None):
    """Entry h of the chunk is the first proprio dim of window slot h % W (normalised)."""
    low = out["obs"]["proprio"][..., 0]  # (N, W)
    h = jnp.arange(4)
    return jnp.broadcast_to(low[:, h % low.shape[1]][:, :, None], (low.shape[0], 4, 7))


class ProprioModule(FakeModule):
  heads = {"action": _ProprioHead()}


def test_policy_proprio_window_from_the_env_state():
  """The eval policy reads the env obs' leading columns as proprio, normalised and windowed as
  the train batch is (the episode's first state fills the window)."""
  from mjx_octo.finetune.policy import OctoPolicy
  shapes = {"image_primary": (4, 4, 3)}
  p_mean, p_std = np.full(7, 1.0, np.float32), np.full(7, 2.0, np.float32)

  def obs(t):
    state = np.zeros((2, 20), np.float32)
    state[:, 0] = [10.0 * t + 1, 10.0 * t + 3]  # qpos[0] per env and step
    state[:, 7:] = 99.0  # qvel and the rest: not read with qpos
    return {"state": state, "image_primary": np.zeros((2, 4, 4, 3), np.uint8)}

  # an action std of 1e-3 keeps the env actions unclipped: env action = norm * 1e-3 / 0.1
  pol = OctoPolicy(ProprioModule(), {}, {}, np.zeros(7), np.full(7, 1e-3), window=2,
                   action_horizon=4, action_dim=7, image_shapes=shapes, actions_per_chunk=2,
                   proprio_dim=7, proprio_norm=(p_mean, p_std))
  assert pol.info["input"] == "overhead+proprio(7)"
  carry = pol.init_carry(2)
  assert carry["hist"]["proprio"].shape == (2, 2, 7)
  got = []
  for t in range(3):
    carry, a = pol.act(carry, obs(t), jax.random.PRNGKey(t))
    got.append(np.asarray(a)[:, 0] * 0.1 / 1e-3)
  norm = lambda x: (x - 1.0) / 2.0
  # t=0: window (s0, s0) -> h0 = slot 0 = s0; t=1: same chunk, h1 = slot 1 (= s0 still);
  # t=2: replan on (s1, s2) -> h0 = s1
  np.testing.assert_allclose(got[0], norm(np.array([1.0, 3.0])), rtol=1e-5)
  np.testing.assert_allclose(got[1], norm(np.array([1.0, 3.0])), rtol=1e-5)
  np.testing.assert_allclose(got[2], norm(np.array([11.0, 13.0])), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(carry["hist"]["proprio"])[:, :, 0],
                             norm(np.array([[11.0, 21.0], [13.0, 23.0]])), rtol=1e-5)
  with pytest.raises(KeyError, match="'state'"):
    pol.act(carry, {"image_primary": obs(0)["image_primary"]}, jax.random.PRNGKey(0))
  with pytest.raises(ValueError, match="proprio stats"):
    OctoPolicy(ProprioModule(), {}, {}, np.zeros(7), np.ones(7), window=2, action_horizon=4,
               action_dim=7, image_shapes=shapes, proprio_dim=7,
               proprio_norm=(np.zeros(14), np.ones(14)))


@pytest.mark.slow
def test_tiny_pipeline_end_to_end(tmp_path, xla_cache):
  pytest.importorskip("mjx_octo.envs.franka_reach")
  from test_dataset import random_teacher
  from train import octo_ft
  from train.collect_demos import main as collect_demos

  teacher = random_teacher(tmp_path / "teacher")
  # 2 episodes x 4 steps: test_dataset.py's rollout, read back from the session's XLA cache; and
  # 8 frames, as many as finding_cpu_smoke's demos of the shipped teacher (3 + 2 + 2 + 1 steps)
  collect_demos(["--teacher", str(teacher), "--num-episodes", "2", "--num-steps", "4",
                 "--out", str(tmp_path / "data"), "--keep-failures", "--num-workers", "1",
                 "--seed", "0", "--no-progress", "--no-fsync", "--offsamples", "0"])
  # finding_cpu_smoke's micro model, its ft_cpu warmup (20 steps) and its eval (2 envs capped at
  # 3 steps): the model init, the train step on those 8 frames, the eval policy and the env step
  # that test_findings.py compiled for its first variant come from the session's XLA cache
  micro_model(tmp_path / "micro.json")
  res = octo_ft.main(micro_run_args(tmp_path, **{
      "num-steps": 2, "batch-size": 2, "checkpoint-every": 2, "num-envs": 2, "eval-max-steps": 3,
      "eval-every": 1, "optim.warmup-steps": 20,
      "video-episodes": 1, "render-workers": 1, "compile-cache": xla_cache}))
  run = tmp_path / "run"
  assert res["status"] == "done" and res["steps"] == 2
  assert res["init"].startswith("no pretrained weights: training from scratch")
  assert res["final_eval"]["episodes"] == 2 and 0.0 <= res["final_eval"]["success_rate"] <= 1.0
  assert [e["step"] for e in res["evals"]] == [1, 2]  # every E steps, and at the end
  doc = json.loads((run / "eval" / "step_0000002.json").read_text())
  ep = doc["episodes"][0]
  assert set(ep) >= {"start_distance", "result", "steps", "final_distance"}
  assert ep["result"] in ("SUCCESS", "TIMEOUT") and 1 <= ep["steps"] <= 3
  # the eval renders frames as the dataset's were (here MSAA off), not the renderer defaults
  assert doc["render"] == {"shadows": False, "offsamples": 0}
  video = Path(res["video"])
  assert video.exists() and video.stat().st_size > 0 and video.suffix in (".mp4", ".gif")
  assert json.loads((run / "results.json").read_text())["status"] == "done"
  rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
  assert [r["step"] for r in rows] == [1, 2] and all(np.isfinite(r["loss"]) for r in rows)
  assert (run / "tb").is_dir() and any((run / "tb").iterdir())

  # the run as train.eval sees it: loader, checkpoint lister, and the export
  from mjx_octo.evaluation.policies import build_policy, list_checkpoints
  from mjx_octo.octo import OctoModel
  assert [c["step"] for c in list_checkpoints("octo", str(run))] == [2]
  pol = build_policy("octo", str(run / "checkpoints" / "2"))
  assert pol.render_kwargs == {"shadows": False, "offsamples": 0}
  assert build_policy("octo", str(run / "export")).render_kwargs == pol.render_kwargs
  exported = OctoModel.load_pretrained(run / "export")
  assert exported.dataset_statistics["action"]["mean"].shape == (7,)
  flat = lambda t: {jax.tree_util.keystr(p): np.asarray(x) for p, x in
                    jax.tree_util.tree_leaves_with_path(t)}
  a, b = flat(pol.params), flat(exported.params)
  assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
  carry = pol.init_carry(2)
  obs = {"state": np.zeros((2, 20), np.float32),
         "image_primary": np.zeros((2, 256, 256, 3), np.uint8),
         "image_wrist": np.zeros((2, 128, 128, 3), np.uint8)}
  carry, action = pol.act(carry, obs, jax.random.PRNGKey(0))
  assert action.shape == (2, 7) and np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1)


def test_pretrained_official_checkpoint_head_swapped(tmp_path, xla_cache, octo_reference):
  """--pretrained with the official tiny checkpoint: backbone copied, head fresh, T5 frozen."""
  import flax.traverse_util as tu

  from mjx_octo.finetune.checkpointing import read_frozen
  from mjx_octo.octo import checkpoint as octo_ckpt
  from test_finetune_data import write_tiny_dataset
  from train import octo_ft

  write_tiny_dataset(tmp_path / "data", size=128)  # resized to the checkpoint's 64 / 32 px
  ckpt = octo_reference / "tiny_ckpt"
  # action chunks of 2: test_octo_model.py's head swap, which reads this init from the XLA cache
  res = octo_ft.main(micro_run_args(tmp_path, **{
      "pretrained": ckpt, "num-steps": 2, "action-horizon": 2,
      "compile-cache": xla_cache}))
  assert res["status"] == "done"
  assert res["init"].startswith(f"--pretrained {ckpt}: backbone loaded, action head swapped")
  assert "copied 91, reinitialised 27" in res["init"]
  raw, _ = octo_ckpt.read_params(ckpt)
  want = {k: v for k, v in tu.flatten_dict(raw, sep="/").items() if "hf_model" in k}
  got = tu.flatten_dict(read_frozen(tmp_path / "run" / "model"), sep="/")
  assert want.keys() == got.keys() and all(np.array_equal(want[k], got[k]) for k in want)
