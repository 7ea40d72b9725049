"""The held-out loss: held-out episodes never reach the train sampler, the fixed val windows
are the frames they claim, val_loss depends on the params alone (fixed windows, noise, no
dropout), and bad --val-* input fails before training, naming the flag."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from conftest import shared_xla_cache
from test_finetune_data import make_arrays, micro_model_preset, micro_run_args, place, \
    write_tiny_dataset
from mjx_octo.finetune import data as D
from mjx_octo.finetune import parallel
from mjx_octo.finetune import validation as V

LENGTHS = (5, 3, 8, 1, 6)  # test_finetune_data's: frames 0-4 | 5-7 | 8-15 | 16 | 17-22


def test_held_out_episodes_never_reach_the_train_sampler():
  arrays = make_arrays(LENGTHS)
  train, val = V.hold_out(arrays, 2, "ds")
  assert train.episode_lengths.tolist() == [5, 3, 8] and val.episode_lengths.tolist() == [1, 6]
  assert train.images["image_primary"] is arrays.images["image_primary"]  # a view, no copy
  data = place(train)
  wi = jax.device_get(D.sample_window_index(jax.random.PRNGKey(3), data.index, 4096, 3, 4))
  touched = np.concatenate([np.ravel(wi.obs), np.ravel(wi.act)])
  assert touched.max() <= 15  # frames 16.. are the held-out episodes
  assert set(np.ravel(wi.obs).tolist()) == set(range(16))  # and every train frame is drawn
  for bad in (0, 5, 7):
    with pytest.raises(V.ValSplitError, match=rf"ds: --val-episodes {bad} must be in \[1, 4\]"):
      V.hold_out(arrays, bad, "ds")


def val_support(arrays):
  return D.frame_index(arrays.episode_starts, arrays.episode_lengths, arrays.num_frames)["frames"]


def test_val_frames_spread_over_the_val_episodes_and_fill_whole_batches():
  _, val = V.hold_out(make_arrays(LENGTHS), 2, "ds")  # val frames 16..22 (7 of them)
  t = V.val_frames(val_support(val), 100, 4)
  assert len(t) == 8 and set(t.tolist()) == set(range(16, 23))  # 7 frames, one repeated
  t = V.val_frames(val_support(val), 3, 2)
  assert len(t) == 4 and t[0] == 16 and t[-1] == 22 and np.all(np.diff(t) > 0)


def test_val_set_holds_the_windows_of_its_frames():
  arrays = make_arrays(LENGTHS)
  _, val = V.hold_out(arrays, 2, "ds")
  mesh = parallel.make_mesh(jax.devices()[:1])
  vs = V.make_val_set(val, np.zeros(7, np.float32), np.ones(7, np.float32), num_windows=8,
                      batch_size=4, window=2, horizon=3, mesh=mesh, source="ds")
  b = jax.device_get(vs.batch)
  assert (vs.num_windows, vs.num_episodes, vs.num_frames) == (8, 2, 7)
  prim = b["observation"]["image_primary"]
  assert prim.shape == (2, 4, 2, 8, 8, 3)  # (chunks, batch, window, H, W, C)
  cur = prim[:, :, -1, 0, 0, 0].reshape(-1)  # pixel (0, 0) encodes the frame id
  np.testing.assert_array_equal(cur, V.val_frames(val_support(val), 8, 4))
  # window history: frame 16 is a 1-frame episode, so its previous slot is padding
  tpm = b["observation"]["timestep_pad_mask"].reshape(8, 2)
  prev = prim[:, :, 0, 0, 0, 0].reshape(-1)
  assert not tpm[0, 0] and prev[0] == 16
  assert np.all(tpm[1:, 0] == (cur[1:] > 17)) and np.all(prev[1:] == np.maximum(cur[1:] - 1, 17))
  # action chunks: action[f, 0] = f, clipped at the episode end (frame 22) and masked there
  act = b["action"].reshape(8, 2, 3, 7)[:, -1, :, 0]
  np.testing.assert_array_equal(act, np.minimum(cur[:, None] + np.arange(3), np.where(
      cur[:, None] == 16, 16, 22)))


@pytest.fixture(scope="module")
def work(tmp_path_factory):
  root = tmp_path_factory.mktemp("ft_val")
  # "train" and the 8 val frames (of (5, 3), held out or "other") are the shapes
  # test_finetune_parallel/_resume.py train and validate on: the "learn" run's step and both
  # runs' val loss come from the session's XLA cache.
  write_tiny_dataset(root / "data", lengths=(6, 4, 7, 5, 3))
  write_tiny_dataset(root / "train", lengths=(6, 4, 7))
  write_tiny_dataset(root / "other", lengths=(5, 3), seed=1)
  write_tiny_dataset(root / "small", lengths=(5, 5), size=16, seed=2)
  micro_model_preset(root / "micro.json")
  return root


def args(work, out, **over):
  return micro_run_args(work, out=work / out, **{"compile-cache": shared_xla_cache(work.parent), **over})


def rows(run_dir):
  return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_val_loss_depends_on_the_params_alone(work, monkeypatch):
  """With lr 0 the params never move: the train loss still varies (new batches, noise,
  augmentation, dropout) while every val_loss row is the same number. A slow val pass does
  not count as training time."""
  import time

  from train import octo_ft
  real = octo_ft.make_val_loss

  def slow_val_loss(*a, **k):
    fn = real(*a, **k)

    def slow(*x):
      out = fn(*x)
      time.sleep(2.0)
      return out
    return slow

  monkeypatch.setattr(octo_ft, "make_val_loss", slow_val_loss)
  res = octo_ft.main(args(work, "frozen", **{"val-episodes": 2, "optim.lr": 0, "num-steps": 3}))
  monkeypatch.undo()
  got = rows(work / "frozen")
  assert got[2]["steps_per_s"] > 1.5  # one compiled step, not one step + a 2 s val pass
  val = [r["val_loss"] for r in got]
  assert len(val) == 3 and np.isfinite(val).all()
  assert max(val) - min(val) <= 1e-6 * abs(val[0])
  assert len({round(r["loss"], 6) for r in got}) > 1
  assert res["final_val_loss"] == val[-1]
  assert res["val"] == {"source": f"{work / 'data'} (its last 2 episodes, held out of training)",
                        "episodes": 2, "frames": 8, "windows": 8}
  # training moves it; a separate --val-dataset works the same way
  res = octo_ft.main(args(work, "learn", **{"dataset": work / "train", "val-dataset": work / "other",
                                            "num-steps": 3}))
  val = [r["val_loss"] for r in rows(work / "learn")]
  assert len(set(val)) == 3 and res["val"]["episodes"] == 2 and res["val"]["frames"] == 8
  assert res["val"]["source"] == str(work / "other")


def test_bad_val_input_fails_before_training(work):
  from train import octo_ft
  with pytest.raises(SystemExit, match=r"--val-episodes 5 must be in \[1, 4\]"):
    octo_ft.main(args(work, "bad1", **{"val-episodes": 5}))
  with pytest.raises(SystemExit, match="--val-episodes 2 and --val-dataset .*give one"):
    octo_ft.main(args(work, "bad2", **{"val-episodes": 2, "val-dataset": work / "other"}))
  with pytest.raises(SystemExit, match=r"--val-dataset .*small: frames .* differ from --dataset"):
    octo_ft.main(args(work, "bad3", **{"val-dataset": work / "small"}))
  with pytest.raises(SystemExit, match="--val-dataset: .*nowhere"):
    octo_ft.main(args(work, "bad4", **{"val-dataset": work / "nowhere"}))
  with pytest.raises(SystemExit, match="is --dataset itself.*--val-episodes"):
    octo_ft.main(args(work, "bad5", **{"val-dataset": work / "data"}))
  for d in ("bad1", "bad2", "bad3", "bad4", "bad5"):
    assert not (work / d / "metrics.jsonl").exists()
