"""Finetune data: windows and action chunks sampled in the step, padding, determinism, the
host-prefetch fallback giving the same batches, and the augmentation's contract."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_octo.finetune import data as D
from mjx_octo.finetune import parallel
from mjx_octo.finetune.augment import augment_images, color_jitter, random_resized_crop
from mjx_octo.finetune.config import AugmentConfig
from mjx_octo.finetune.state import step_keys

LENGTHS = (5, 3, 8, 1, 6)


def make_arrays(lengths=LENGTHS, hw=8, action_dim=7, seed=0) -> D.DemoArrays:
  """Frame f's pixel (0, 0) encodes f, and action[f, 0] = f: gathers can be read back."""
  rng = np.random.default_rng(seed)
  lengths = np.asarray(lengths)
  starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
  n = int(lengths.sum())
  prim = rng.integers(0, 255, (n, hw, hw, 3), dtype=np.uint8)
  wrist = rng.integers(0, 255, (n, hw // 2, hw // 2, 3), dtype=np.uint8)
  prim[:, 0, 0, 0] = wrist[:, 0, 0, 0] = np.arange(n)
  acts = rng.normal(size=(n, action_dim)).astype(np.float32)
  acts[:, 0] = np.arange(n)
  return D.DemoArrays(images={"image_primary": prim, "image_wrist": wrist}, actions=acts,
                      episode_starts=starts, episode_lengths=lengths,
                      action_stats={"mean": np.zeros(action_dim, np.float32),
                                    "std": np.ones(action_dim, np.float32)})


def with_proprio(arrays, seed=3) -> D.DemoArrays:
  """``arrays`` plus a (F, 7) proprio whose column 0 is the frame id and column 6 constant."""
  n = arrays.num_frames
  low = np.random.default_rng(seed).normal(size=(n, 7)).astype(np.float32)
  low[:, 0] = np.arange(n)
  low[:, 6] = 0.25  # a joint the demos never moved
  return dataclasses.replace(arrays, proprio=low,
                             proprio_stats={"mean": low.mean(0), "std": low.std(0)})


def place(arrays, on_device=True):
  rep = parallel.replicated(parallel.make_mesh(jax.devices()[:1]))
  norm = D.proprio_norm(arrays.proprio_stats) if arrays.proprio is not None else None
  return D.place_data(arrays, np.zeros(7, np.float32), np.ones(7, np.float32), rep, on_device,
                      proprio=norm)


def test_frame_index_and_errors():
  idx = D.frame_index(np.array([0, 5, 8]), np.array([5, 3, 8]), 16)
  assert idx["start"].tolist() == [0] * 5 + [5] * 3 + [8] * 8
  assert idx["end"].tolist() == [4] * 5 + [7] * 3 + [15] * 8
  with pytest.raises(ValueError, match="episode 1"):
    D.frame_index(np.array([0, 5]), np.array([5, 0]), 5)
  with pytest.raises(ValueError, match="runs past"):
    D.frame_index(np.array([0, 5]), np.array([5, 4]), 8)


def test_windows_chunks_and_padding():
  arrays = make_arrays()
  data = place(arrays)
  W, H, B = 3, 4, 512
  wi = D.sample_window_index(jax.random.PRNGKey(1), data.index, B, W, H)
  batch = jax.device_get(D.assemble_batch(data, wi))
  obs, act, apm = batch["observation"], batch["action"], batch["action_pad_mask"]
  start = np.repeat(arrays.episode_starts, arrays.episode_lengths)
  end = start + np.repeat(arrays.episode_lengths, arrays.episode_lengths) - 1
  assert obs["image_primary"].shape == (B, W, 8, 8, 3)
  assert obs["image_wrist"].shape == (B, W, 4, 4, 3)
  assert act.shape == apm.shape == (B, W, H, 7) and apm.dtype == bool
  frames = obs["image_primary"][:, :, 0, 0, 0].astype(int)  # (B, W) frame ids
  np.testing.assert_array_equal(frames, obs["image_wrist"][:, :, 0, 0, 0])
  seen_pad_start = seen_pad_end = False
  for b in range(B):
    t = frames[b, -1]
    for w in range(W):
      want = t - (W - 1 - w)
      valid = want >= start[t]
      assert obs["timestep_pad_mask"][b, w] == valid
      # before the episode start: the first frame repeated, masked
      assert frames[b, w] == (want if valid else start[t])
      seen_pad_start |= not valid
      for h in range(H):
        a = frames[b, w] + h
        ok = a <= end[t]
        assert apm[b, w, h].all() == ok and apm[b, w, h].any() == ok
        # past the episode end: the last action repeated, masked
        assert act[b, w, h, 0] == (a if ok else end[t])
        seen_pad_end |= not ok
  assert seen_pad_start and seen_pad_end
  assert set(np.unique(frames[:, -1])) == set(range(arrays.num_frames))  # uniform support
  np.testing.assert_array_equal(obs["pad_mask_dict"]["image_primary"], np.ones((B, W), bool))


def test_proprio_windows_follow_the_images_and_are_normalised():
  """--proprio: the window's state rows ride with its images (same padding), normalised by the
  dataset's mean/std; a column that never moved is centred, not divided by ~0."""
  arrays = with_proprio(make_arrays())
  low, stats = arrays.proprio, arrays.proprio_stats
  norm = D.proprio_norm(stats)
  assert norm[1][6] == 1.0 and np.all(norm[1][:6] == stats["std"][:6])
  rep = parallel.replicated(parallel.make_mesh(jax.devices()[:1]))
  with pytest.raises(ValueError, match="no normalisation"):
    D.place_data(arrays, np.zeros(7, np.float32), np.ones(7, np.float32), rep, True)
  data = D.place_data(arrays, np.zeros(7, np.float32), np.ones(7, np.float32), rep, True,
                      proprio=norm)
  wi = D.sample_window_index(jax.random.PRNGKey(2), data.index, 256, 3, 4)
  batch = jax.device_get(D.assemble_batch(data, wi))
  obs = batch["observation"]
  frames = obs["image_primary"][:, :, 0, 0, 0].astype(int)  # (B, W), padding included
  assert obs["proprio"].shape == (256, 3, 7)
  np.testing.assert_allclose(obs["proprio"], (low[frames] - norm[0]) / norm[1], rtol=1e-6)
  np.testing.assert_allclose(obs["proprio"][..., 6], 0.0, atol=1e-6)
  assert not obs["timestep_pad_mask"].all()  # some windows start before their episode
  np.testing.assert_array_equal(obs["pad_mask_dict"]["proprio"], np.ones((256, 3), bool))
  # without proprio the batch has no such key (an images-only model's inputs are unchanged)
  plain = jax.device_get(D.assemble_batch(place(make_arrays()), wi))["observation"]
  assert "proprio" not in plain and "proprio" not in plain["pad_mask_dict"]
  # the fixed val windows carry it too, normalised with the training run's statistics
  from mjx_octo.finetune.validation import make_val_set
  mesh = parallel.make_mesh(jax.devices()[:1])
  kw = dict(num_windows=8, batch_size=4, window=3, horizon=4, mesh=mesh, source="test")
  with pytest.raises(ValueError, match="no normalisation"):
    make_val_set(arrays, np.zeros(7), np.ones(7), **kw)
  val = jax.device_get(make_val_set(arrays, np.zeros(7), np.ones(7), proprio=norm, **kw).batch)
  vframes = val["observation"]["image_primary"][..., 0, 0, 0].astype(int)  # (C, B, W)
  np.testing.assert_allclose(val["observation"]["proprio"], (low[vframes] - norm[0]) / norm[1],
                             rtol=1e-6)


def test_from_dataset_proprio_columns_and_errors(tmp_path):
  from mjx_octo.dataset import load_dataset
  write_tiny_dataset(tmp_path / "d")
  ds = load_dataset(tmp_path / "d")
  for name, dims in (("qpos", 7), ("qpos_qvel", 14)):
    arr = D.from_dataset(ds, ["primary"], name)
    np.testing.assert_array_equal(arr.proprio, ds["state"][:, :dims])
    assert arr.proprio_dim == dims and arr.proprio_stats["mean"].shape == (dims,)
    np.testing.assert_allclose(arr.proprio_stats["std"], ds["state"][:, :dims].std(0), rtol=1e-4)
  assert D.from_dataset(ds, ["primary"]).proprio is None
  with pytest.raises(ValueError, match="--proprio 'joints'"):
    D.from_dataset(ds, ["primary"], "joints")


def test_sampling_is_a_function_of_seed_and_step():
  data = place(make_arrays())
  rng = jax.random.PRNGKey(7)

  @jax.jit
  def draw(rng, step):
    return D.sample_window_index(step_keys(rng, step)[0], data.index, 16, 2, 4).obs

  a, b = draw(rng, 3), draw(rng, jnp.int32(3))
  np.testing.assert_array_equal(a, b)
  assert not np.array_equal(draw(rng, 3), draw(rng, 4))
  assert not np.array_equal(draw(rng, 3), draw(jax.random.PRNGKey(8), 3))
  keys = [np.asarray(k) for k in step_keys(rng, 3)]
  assert len({k.tobytes() for k in keys}) == 3  # sample / augment / model keys differ


def test_host_prefetch_gives_the_same_batches():
  arrays = with_proprio(make_arrays())  # proprio stays on the device in both modes
  dev, host = place(arrays, True), place(arrays, False)
  assert host.images == {}
  mesh = parallel.make_mesh(jax.devices()[:1])
  rng = jax.random.PRNGKey(0)
  sample = jax.jit(lambda s: D.sample_window_index(step_keys(rng, s)[0], host.index, 8, 2, 4))
  pf = D.HostPrefetcher(arrays.images, sample, lambda x: parallel.put_batch(x, mesh, 1), depth=2)
  try:
    for first, n in [(0, 3), (3, 1), (4, 2)]:
      pf.schedule(first, n)
    for first, n in [(0, 3), (3, 1), (4, 2)]:
      imgs = pf.get()
      for j in range(n):
        wi = sample(first + j)
        a = jax.device_get(D.assemble_batch(dev, wi))
        b = jax.device_get(D.assemble_batch(host, wi, {k: v[j] for k, v in imgs.items()}))
        assert "proprio" in a["observation"] and "proprio" in b["observation"]
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
          np.testing.assert_array_equal(x, y)
  finally:
    pf.close()
  with pytest.raises(ValueError, match="host-prefetch"):
    D.assemble_batch(host, sample(0))


def test_iter_steps_respects_boundaries():
  chunks = list(D.iter_steps(3, 25, 4, [10, 0, 7]))
  assert chunks[0] == (3, 4) and sum(n for _, n in chunks) == 22
  ends = {s + n for s, n in chunks}
  assert {7, 10, 14, 20, 21} <= ends
  for s, n in chunks:  # never crosses a boundary multiple
    assert all(not (s < m < s + n) for m in (7, 10, 14, 20, 21))


def test_augment_shapes_keys_and_ranges():
  cfg = AugmentConfig()
  x = jax.random.randint(jax.random.PRNGKey(0), (4, 2, 16, 16, 3), 0, 256).astype(jnp.uint8)
  y = jax.random.randint(jax.random.PRNGKey(1), (4, 2, 8, 8, 3), 0, 256).astype(jnp.uint8)
  fn = jax.jit(lambda k, a, b: augment_images(k, {"image_primary": a, "image_wrist": b}, cfg))
  out = fn(jax.random.PRNGKey(2), x, y)
  assert out["image_primary"].dtype == jnp.uint8 and out["image_primary"].shape == x.shape
  assert out["image_wrist"].shape == y.shape
  again = fn(jax.random.PRNGKey(2), x, y)
  np.testing.assert_array_equal(out["image_primary"], again["image_primary"])
  other = fn(jax.random.PRNGKey(3), x, y)
  assert not np.array_equal(out["image_primary"], other["image_primary"])
  # per-example draws: identical inputs in two slots get different augmentations
  same = jnp.broadcast_to(x[:1], x.shape)
  o = fn(jax.random.PRNGKey(4), same, y)["image_primary"]
  assert not np.array_equal(o[0], o[1])
  off = dataclasses.replace(cfg, enabled=False)
  np.testing.assert_array_equal(augment_images(jax.random.PRNGKey(0), {"image_primary": x}, off)
                                ["image_primary"], x)


def test_crop_full_box_is_identity_and_jitter_neutral_is_identity():
  img = jax.random.uniform(jax.random.PRNGKey(0), (2, 12, 12, 3))
  full = random_resized_crop(jax.random.PRNGKey(1), img, (1.0, 1.0), (1.0, 1.0))
  np.testing.assert_allclose(full, img, atol=1e-5)
  crop = random_resized_crop(jax.random.PRNGKey(1), img, (0.5, 0.5), (1.0, 1.0))
  assert not np.allclose(crop, img)
  neutral = AugmentConfig(brightness=0.0, contrast=(1.0, 1.0), saturation=(1.0, 1.0), hue=0.0)
  np.testing.assert_allclose(color_jitter(jax.random.PRNGKey(2), img, neutral), img, atol=1e-5)


# ------------------------------------------------------------------ shared by the finetune tests
# (test_finetune_resume / _parallel / _e2e import these: one micro model and dataset recipe)


def shrink_octo(cfg: dict) -> dict:
  """An Octo preset cut to width 32 and 1 transformer layer (same cameras, inputs and T5): the
  same program structure for a fraction of the compile time. Changes ``cfg`` and returns it."""
  m = cfg["model"]
  m["token_embedding_size"] = 32
  m["transformer_kwargs"].update(num_layers=1, mlp_dim=64, num_attention_heads=2)
  for tok in m["observation_tokenizers"].values():
    tok["kwargs"]["encoder"]["kwargs"] = {"features": [32, 32, 32, 32], "num_features": 32}
  m["heads"]["action"]["kwargs"]["hidden_dim"] = 32
  return cfg


def micro_model_preset(path, t5_dir=None, sizes=(32, 16)):
  """A CPU-sized Octo preset: configs/octo_tiny.json shrunk (width 32, 1 layer, 1-layer T5).

  Its model inputs are ``sizes`` (primary, wrist) px, ``write_tiny_dataset``'s default sizes:
  larger datasets (the 256/128 demos) are resized in the step.
  """
  import json
  from pathlib import Path

  from mjx_octo.octo import load_config

  path = Path(path)
  t5 = Path(t5_dir or path.parent) / "micro_t5.json"
  t5.write_text(json.dumps({
      "model_type": "t5", "vocab_size": 32128, "d_model": 16, "d_kv": 8, "d_ff": 32,
      "num_layers": 1, "num_heads": 2, "relative_attention_num_buckets": 32,
      "relative_attention_max_distance": 128, "layer_norm_epsilon": 1e-6,
      "feed_forward_proj": "relu", "is_gated_act": False, "dense_act_fn": "relu"}))
  cfg = shrink_octo(load_config("octo_tiny"))
  cfg["model"]["task_tokenizers"]["language"]["kwargs"]["encoder"] = str(t5)
  cfg["dataset_kwargs"]["frame_transform_kwargs"]["resize_size"] = {
      "primary": [sizes[0], sizes[0]], "wrist": [sizes[1], sizes[1]]}
  path.write_text(json.dumps(cfg))
  return path


def write_tiny_dataset(path, lengths=(6, 4, 7), size=32, action_dim=7, seed=0):
  """A valid demo dataset (mjx_octo.dataset format) of random frames; overhead size x size."""
  from mjx_octo.dataset import write_dataset

  rng = np.random.default_rng(seed)
  lengths = np.asarray(lengths)
  n = int(lengths.sum())
  starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
  ep = np.repeat(np.arange(len(lengths), dtype=np.int32), lengths)
  frames = {
      "qpos": rng.normal(size=(n, 7)).astype(np.float32),
      "target": rng.normal(size=(n, 3)).astype(np.float32),
      "state": rng.normal(size=(n, 20)).astype(np.float32),
      "action": (0.05 * rng.normal(size=(n, action_dim))).astype(np.float32),
      "teacher_action": rng.uniform(-1, 1, (n, 7)).astype(np.float32),
      "distance": rng.uniform(0, 0.3, n).astype(np.float32),
      "success": np.zeros(n, bool), "episode_id": ep,
      "step": (np.arange(n) - np.repeat(starts, lengths)).astype(np.int32)}
  images = {"overhead": rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 255, (n, size // 2, size // 2, 3), dtype=np.uint8)}
  return write_dataset(path, frames, images, {"start": starts.tolist(), "length": lengths.tolist()},
                       {"source": "tests/test_finetune_data.py"}, fsync=False)


def micro_run_args(tmp_path, **over):
  """CLI args of a micro finetuning run (no eval unless asked)."""
  data = tmp_path / "data"
  if not data.exists():
    write_tiny_dataset(data)
  preset = tmp_path / "micro.json"
  if not preset.exists():
    micro_model_preset(preset)
  args = {"dataset": data, "model": preset, "out": tmp_path / "run", "batch-size": 4,
          "num-steps": 4, "log-every": 1, "checkpoint-every": 2, "eval-every": 0, "num-envs": 0,
          "bf16": "False", "optim.warmup-steps": 2}
  args.update(over)
  out = []
  for k, v in args.items():
    if v is None:
      continue
    if v is True:
      out.append(f"--{k}")
    elif isinstance(v, (list, tuple)):
      out += [f"--{k}", *map(str, v)]
    else:
      out += [f"--{k}", str(v)]
  return out
