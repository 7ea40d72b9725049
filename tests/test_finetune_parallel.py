"""Data parallelism: a 2-device CPU mesh (XLA_FLAGS=--xla_force_host_platform_device_count=2, in a
subprocess) gives the same losses (train and held-out) and params as 1 device; an indivisible batch is
a clear error."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from test_finetune_data import micro_model_preset, micro_run_args, write_tiny_dataset
from test_finetune_resume import params_at

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys
import jax
assert jax.device_count() == 2, jax.devices()
from train import octo_ft
args = json.loads(sys.argv[1])
try:
  octo_ft.main(args + ["--batch-size", "3", "--out", sys.argv[2] + "_odd"])
except SystemExit as e:
  print("ODD-BATCH-ERROR:", e)
res = octo_ft.main(args)
print("RESULT:", json.dumps({"devices": res["devices"], "status": res["status"]}))
"""


def two_device_env() -> dict[str, str]:
  """A child process's environment with 2 CPU devices and this repo importable."""
  return {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO),
          "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") +
                        " --xla_force_host_platform_device_count=2").strip()}


def test_two_devices_match_one(tmp_path, xla_cache):
  write_tiny_dataset(tmp_path / "data")
  # The held-out demos as a dataset of their own: the 1-device run then trains on the very shapes
  # test_finetune_resume.py's reference run and test_finetune_validation.py train on, and on
  # their val windows, so they read its compiled step and val loss from the session's XLA cache.
  write_tiny_dataset(tmp_path / "val", lengths=(5, 3), seed=1)
  micro_model_preset(tmp_path / "micro.json")
  common = {"num-steps": 3, "batch-size": 4, "checkpoint-every": 3, "val-dataset": tmp_path / "val",
            "compile-cache": xla_cache}
  from train import octo_ft
  one = octo_ft.main(micro_run_args(tmp_path, out=tmp_path / "one", **common))
  assert one["devices"] == 1 and one["status"] == "done"

  two_args = micro_run_args(tmp_path, out=tmp_path / "two", **common)
  env = two_device_env()
  proc = subprocess.run([sys.executable, "-c", CHILD, json.dumps(two_args), str(tmp_path / "two")],
                        cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
  log = proc.stdout + proc.stderr
  assert proc.returncode == 0, log
  assert "ODD-BATCH-ERROR: train.octo_ft: --batch-size 3 is not divisible by the 2 devices" \
      in log, log
  assert '"devices": 2' in log and '"status": "done"' in log, log

  rows = lambda d: [json.loads(l) for l in (d / "metrics.jsonl").read_text().splitlines()]
  l1 = [r["loss"] for r in rows(tmp_path / "one")]
  l2 = [r["loss"] for r in rows(tmp_path / "two")]
  assert len(l1) == len(l2) == 3
  np.testing.assert_allclose(l2, l1, rtol=1e-4, atol=1e-5)
  v1 = [r["val_loss"] for r in rows(tmp_path / "one")]  # the held-out loss, sharded over 2
  v2 = [r["val_loss"] for r in rows(tmp_path / "two")]
  np.testing.assert_allclose(v2, v1, rtol=1e-4, atol=1e-5)
  g1 = [r["grad_norm"] for r in rows(tmp_path / "one")]
  g2 = [r["grad_norm"] for r in rows(tmp_path / "two")]
  np.testing.assert_allclose(g2, g1, rtol=1e-4, atol=1e-5)
  s1, s2 = params_at(tmp_path / "one", 3), params_at(tmp_path / "two", 3)
  # Reductions run in another order over 2 shards, so compare by norms over the whole tree.
  # Per leaf, params may differ by at most the Adam step bound (sum of lr): leaves whose true
  # gradient is zero (attention key biases) get lr-sized updates from rounding noise.
  lr_sum = sum(r["lr"] for r in rows(tmp_path / "one"))
  for part, tol in (("params", 1e-4), ("opt_state", 1e-4)):
    a = jax.tree.leaves(jax.tree.map(lambda x: np.asarray(x, np.float64).ravel(), s1[part]))
    b = jax.tree.leaves(jax.tree.map(lambda x: np.asarray(x, np.float64).ravel(), s2[part]))
    a, b = np.concatenate(a), np.concatenate(b)
    rel = np.linalg.norm(a - b) / np.linalg.norm(a)
    print(f"{part}: relative difference {rel:.2e}, max abs {np.abs(a - b).max():.2e}")
    assert rel < tol, (part, rel)
  for (path, a), (_, b) in zip(jax.tree_util.tree_leaves_with_path(s1["params"]),
                               jax.tree_util.tree_leaves_with_path(s2["params"])):
    assert np.abs(np.asarray(a) - np.asarray(b)).max() <= 1e-6 + 2 * lr_sum, \
        jax.tree_util.keystr(path)


def test_batch_size_must_split_over_devices():
  from mjx_octo.finetune import parallel
  mesh = parallel.make_mesh(jax.devices()[:1])
  assert parallel.check_batch_size(5, mesh) == 5

  class FakeMesh:
    shape = {parallel.DATA_AXIS: 4}

  with pytest.raises(ValueError, match=r"--batch-size 10 is not divisible by the 4 devices.*8 or"):
    parallel.check_batch_size(10, FakeMesh())
  assert parallel.launched_multihost({"MJX_OCTO_DISTRIBUTED": "1"})
  assert not parallel.launched_multihost({})
  assert not parallel.launched_multihost({"JAX_COORDINATOR_ADDRESS": "x",
                                          "MJX_OCTO_DISTRIBUTED": "0"})


def test_local_copy_is_uncommitted_and_refuses_shards():
  """The in-training eval's params: whole, equal and uncommitted (so the eval's programs are the
  ones train.eval compiles); a sharded array is an error, not its first shard."""
  from mjx_octo.finetune import parallel

  x = jax.device_put(np.arange(6.0, dtype=np.float32).reshape(2, 3), jax.devices()[0])
  assert x.committed
  y = parallel.local_copy({"w": x})["w"]
  assert not y.committed
  np.testing.assert_array_equal(np.asarray(y), np.asarray(x))
  code = (
      "import jax, numpy as np\n"
      "from jax.sharding import Mesh, NamedSharding, PartitionSpec as P\n"
      "from mjx_octo.finetune import parallel\n"
      "mesh = Mesh(np.array(jax.devices()), ('d',))\n"
      "rep = jax.device_put(np.ones((4, 2), np.float32), NamedSharding(mesh, P()))\n"
      "assert parallel.local_copy(rep).shape == (4, 2)\n"
      "shard = jax.device_put(np.ones((4, 2), np.float32), NamedSharding(mesh, P('d')))\n"
      "try:\n"
      "  parallel.local_copy({'w': shard})\n"
      "except ValueError as e:\n"
      "  print('REFUSED:', e)\n")
  env = two_device_env()
  proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                        text=True, timeout=120)
  assert proc.returncode == 0, proc.stderr[-2000:]
  assert "REFUSED: local_copy: an array of shape (4, 2) is sharded" in proc.stdout, proc.stdout
