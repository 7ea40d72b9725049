"""Batch renderer: shapes, visible target, wrist view growth, worker/split invariance, errors."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from render import BatchRenderer

HOME = np.array([0, 0, 0, -1.5708, 0, 1.5708, -0.7853])


def panda_model() -> mujoco.MjModel:
  from mjx_octo.envs.panda_model import load_mj_model
  return load_mj_model()


def green_pixels(img: np.ndarray) -> np.ndarray:
  """Count of target-green pixels per image (the target sphere is the only green thing)."""
  x = img.astype(np.int16)
  r, g, b = x[..., 0], x[..., 1], x[..., 2]
  return ((g > r + 40) & (g > b + 40)).sum(axis=(-1, -2))


def random_states(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
  rng = np.random.default_rng(seed)
  qpos = HOME + rng.uniform(-0.4, 0.4, (n, 7))
  target = np.c_[rng.uniform(0.35, 0.65, n), rng.uniform(-0.25, 0.25, n), rng.uniform(0.15, 0.5, n)]
  return qpos, target


def wrist_axis_targets(model: mujoco.MjModel, dists) -> np.ndarray:
  """Targets on the wrist camera's optical axis at ``dists`` metres (the hand closing in)."""
  data = mujoco.MjData(model)
  data.qpos[:7] = HOME
  mujoco.mj_forward(model, data)
  cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "wrist")
  forward = -data.cam_xmat[cam].reshape(3, 3)[:, 2]  # cameras look along their -z
  return np.array([data.cam_xpos[cam] + d * forward for d in dists])


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
  return panda_model()


@pytest.fixture(scope="module")
def pool(model):
  with BatchRenderer(num_workers=2, model_xml=model) as r:
    yield r


def test_shapes_and_visible_target(pool):
  qpos, target = random_states(6)
  over, wrist = pool.render(qpos, target)
  assert over.shape == (6, 256, 256, 3) and over.dtype == np.uint8
  assert wrist.shape == (6, 128, 128, 3) and wrist.dtype == np.uint8
  assert over.std() > 10 and wrist.std() > 5, "blank images"
  assert (green_pixels(over) > 20).all(), "target sphere not visible in the overhead view"
  moved, _ = pool.render(qpos, target + [0, 0.1, 0])
  assert not np.array_equal(moved, over)


def test_target_grows_in_wrist_view_as_hand_approaches(pool, model):
  dists = [0.6, 0.35, 0.2, 0.12]
  targets = wrist_axis_targets(model, dists)
  _, wrist = pool.render(np.tile(HOME, (len(dists), 1)), targets)
  counts = green_pixels(wrist)
  assert counts[0] > 0 and np.all(np.diff(counts) > 0), counts


def test_same_pixels_whatever_workers_and_split(pool, model):
  qpos, target = random_states(7, seed=1)
  ref_o, ref_w = pool.render(qpos, target)
  with BatchRenderer(num_workers=1, model_xml=model, max_chunk=2) as one:
    parts = [one.render(qpos[s:e], target[s:e]) for s, e in ((0, 1), (1, 4), (4, 7))]
  np.testing.assert_array_equal(np.concatenate([p[0] for p in parts]), ref_o)
  np.testing.assert_array_equal(np.concatenate([p[1] for p in parts]), ref_w)


def test_render_into_memmap_and_bad_inputs(pool, tmp_path):
  qpos, target = random_states(3, seed=2)
  o = np.lib.format.open_memmap(tmp_path / "o.npy", mode="w+", dtype=np.uint8, shape=(3, 256, 256, 3))
  w = np.lib.format.open_memmap(tmp_path / "w.npy", mode="w+", dtype=np.uint8, shape=(3, 128, 128, 3))
  seen = []
  pool.render(qpos, target, out=(o, w), progress=seen.append)
  assert sum(seen) == 3
  ref_o, ref_w = pool.render(qpos, target)
  np.testing.assert_array_equal(o, ref_o)
  np.testing.assert_array_equal(w, ref_w)
  paths = [tmp_path / "fo.npy", tmp_path / "fw.npy"]
  for p, s in zip(paths, (256, 128)):
    np.lib.format.open_memmap(p, mode="w+", dtype=np.uint8, shape=(3, s, s, 3))
  pool.render_to_npy(qpos, target, paths)  # the workers write the files themselves
  np.testing.assert_array_equal(np.load(paths[0]), ref_o)
  np.testing.assert_array_equal(np.load(paths[1]), ref_w)
  with pytest.raises(ValueError, match="fo.npy must hold"):
    pool.render_to_npy(qpos[:2], target[:2], paths)
  assert pool.render(qpos[:0], target[:0])[0].shape == (0, 256, 256, 3)
  with pytest.raises(ValueError, match="target must be"):
    pool.render(qpos, target[:2])
  with pytest.raises(ValueError, match=r"qpos must be \(B, k<="):
    pool.render(np.zeros((3, 9)), target)
  with pytest.raises(ValueError, match="out array"):
    pool.render(qpos, target, out=(w, o))
  with pytest.raises(ValueError, match="--gl-backend"):
    BatchRenderer(backend="vulkan", model_xml="<mujoco/>")


def test_dead_worker_is_a_clear_error(model):
  qpos, target = random_states(2)
  with BatchRenderer(num_workers=1, model_xml=model) as r:
    r._procs[0].kill()
    r._procs[0].join()
    with pytest.raises(RuntimeError, match=r"render worker 0 \(pid \d+\) died"):
      r.render(qpos, target)
    with pytest.raises(RuntimeError, match="renderer is closed"):
      r.render(qpos, target)


def test_egl_workers_render_the_osmesa_pixels(pool, model):
  """GPU hosts render through EGL; here Mesa's EGL runs the same llvmpipe as OSMesa, so the EGL
  path (context, offscreen buffer, readback) must give the very same pixels. (The worker itself
  fails if mujoco picked another backend.)"""
  import subprocess
  libs = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True).stdout
  if "libEGL_mesa" not in libs:
    pytest.skip("no Mesa EGL vendor (scripts/setup.sh installs libegl-mesa0)")
  qpos, target = random_states(3, seed=3)
  ref_o, ref_w = pool.render(qpos, target)  # the module's OSMesa pool
  for readback in ("sync", "pbo", "auto"):
    with BatchRenderer(num_workers=1, backend="egl", model_xml=model, readback=readback) as r:
      assert r.worker_info[0]["readback"] == ("pbo" if readback == "auto" else readback)
      egl_o, egl_w = r.render(qpos, target)
    assert (green_pixels(egl_o) > 20).all()
    np.testing.assert_array_equal(egl_o, ref_o, err_msg=readback)
    np.testing.assert_array_equal(egl_w, ref_w, err_msg=readback)


def test_auto_readback_is_pbo_on_egl_only():
  """EGL's per-image GPU wait halved a 16-worker pool's frames/s (docs/BENCHMARKS.md), so the
  default queues into pixel buffers there; OSMesa keeps the plain read."""
  from render.batch_renderer import resolve_readback
  assert resolve_readback("auto", "egl") == "pbo"
  assert resolve_readback("auto", "osmesa") == "sync"
  assert resolve_readback("sync", "egl") == "sync"
  assert resolve_readback("pbo", "osmesa") == "pbo"
  with pytest.raises(ValueError, match="--render-readback"):
    resolve_readback("fast", "egl")


@pytest.mark.parametrize("offsamples", [None, 0])
def test_pbo_readback_gives_the_sync_pixels(pool, model, offsamples):
  """Frames queued into pixel buffer objects and mapped per batch equal mjr_readPixels' frames,
  with the multisample resolve (the model's MSAA) and without it; over two calls, so the
  buffers are reused, and in a batch split across chunks."""
  qpos, target = random_states(9, seed=4)
  kw = {"model_xml": model, "offsamples": offsamples, "max_chunk": 4}
  with BatchRenderer(num_workers=1, readback="sync", **kw) as sync:
    assert sync.worker_info[0]["readback"] == "sync"
    ref = sync.render(qpos, target)
  with BatchRenderer(num_workers=2, readback="pbo", **kw) as pbo:
    assert [w["readback"] for w in pbo.worker_info] == ["pbo", "pbo"]
    got = pbo.render(qpos, target)
    again = pbo.render(qpos[::-1], target[::-1])
  for r, g, a in zip(ref, got, again):
    np.testing.assert_array_equal(g, r)
    np.testing.assert_array_equal(a, r[::-1])
  assert len({f.tobytes() for f in ref[0]}) == 9
  with pytest.raises(ValueError, match="readback 'async' is not one of"):
    BatchRenderer(num_workers=1, model_xml=model, readback="async")


NO_SIM_CHILD = r"""
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
  def find_spec(self, name, path, target=None):
    if name.split(".")[0] in ("brax", "warp", "mujoco_warp") or name.startswith("mujoco.mjx"):
      raise ImportError(f"blocked {name}")
sys.meta_path.insert(0, Block())
import mjx_octo.envs as envs
from render import BatchRenderer
with BatchRenderer(num_workers=1) as r:
  over, wrist = r.render([envs.HOME_QPOS], [[0.5, 0.0, 0.5]])
print("RENDERED", over.shape, wrist.shape, int(over.max()))
try:
  envs.FrankaReach
except ImportError as e:
  print("ENV-NEEDS:", e)
"""


def test_renderer_loads_without_brax_or_mjx():
  """A render-only host (the OSMesa device call carries mujoco, the image has jax) renders the
  Panda; only the env itself needs brax and mujoco-mjx."""
  import os
  import subprocess
  import sys
  from pathlib import Path

  import mjx_octo.envs as envs
  franka_reach = pytest.importorskip("mjx_octo.envs.franka_reach")

  assert envs.FrankaReach is franka_reach.FrankaReach and "FrankaReach" in dir(envs)
  with pytest.raises(AttributeError, match="no attribute 'NoSuchName'"):
    envs.NoSuchName
  repo = Path(__file__).resolve().parents[1]
  proc = subprocess.run([sys.executable, "-c", NO_SIM_CHILD], cwd=repo, capture_output=True,
                        text=True, timeout=300,
                        env={**os.environ, "PYTHONPATH": str(repo), "JAX_PLATFORMS": "cpu"})
  log = proc.stdout + proc.stderr
  assert proc.returncode == 0, log
  assert "RENDERED (1, 256, 256, 3) (1, 128, 128, 3)" in log, log
  assert "ENV-NEEDS: blocked" in log, log


def test_bench_render_flags_readbacks_that_disagree():
  """bench_render compares the read-backs' pixels on the device, where no test runs NVIDIA's EGL."""
  from bench_scripts import load_bench
  mod = load_bench("bench_render")
  row = {"shadows": False, "offsamples": None}
  rows = [{**row, "workers": 1, "pixels_sha256": "aa"}, {**row, "workers": 1, "pixels_sha256": "aa"},
          {**row, "workers": 4, "pixels_sha256": "bb"}, {**row, "workers": 4, "pixels_sha256": "cc"}]
  assert mod.readback_agreement(rows) == {"workers=1 shadows=False offsamples=None": True,
                                          "workers=4 shadows=False offsamples=None": False}
  frames = [np.zeros((3, 2, 2, 3), np.uint8), np.ones((3, 1, 1, 3), np.uint8)]
  other = [frames[0], frames[1] * 2]
  assert mod.pixels_digest(frames) != mod.pixels_digest(other)
  assert mod.pixels_digest(frames) == mod.pixels_digest([f.copy() for f in frames])
