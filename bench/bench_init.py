"""Model build time, JAX's threefry GPU kernel against its default lowering, side by side.

  python bench/bench_init.py --presets octo_tiny,octo_small

On an H200 (2026-12-22) octo-tiny's build took 98.3 s, 93.0 s of it the XLA compile of the
jitted init. ``OctoModel.from_config`` now lowers that init with JAX's threefry kernel on GPU
(``MJX_OCTO_INIT_RNG_KERNEL``, mjx_octo/octo/octo_model.py). Each preset is built once per
setting, each in a fresh process (no in-memory or persistent compile cache between them), and
the rows say whether both gave the very same params (a SHA-256 over every leaf's bytes) and the
same raw draws (bits, normal, truncated normal, uniform, odd shapes, split and fold_in keys).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from mjx_octo.config import cli  # noqa: E402


@dataclasses.dataclass
class BenchInitConfig:
  """Build each preset with the threefry kernel on and off, in fresh processes."""
  presets: str = "octo_tiny,octo_small"  # comma-separated model presets (configs/)
  settings: str = "1,0"  # MJX_OCTO_INIT_RNG_KERNEL values, in run order
  image_size: int = 256  # primary camera px of the synthetic data (wrist: half)
  out: str | None = None  # JSON of every row
  child: str | None = None  # internal: build this preset here and print one JSON line


def leaves_sha(tree) -> str:
  import jax
  import numpy as np

  h = hashlib.sha256()
  for path, leaf in sorted(jax.tree_util.tree_flatten_with_path(tree)[0],
                           key=lambda kv: jax.tree_util.keystr(kv[0])):
    h.update(jax.tree_util.keystr(path).encode())
    h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
  return h.hexdigest()


def draws_sha() -> str:
  """Raw draws under the same setting as the init (lowered inside threefry_gpu_kernel)."""
  import jax

  from mjx_octo.compilation import threefry_gpu_kernel
  from mjx_octo.octo.octo_model import init_rng_kernel

  def draws(key):
    a, b = jax.random.split(key)
    c = jax.random.fold_in(key, 7)
    return {"bits": jax.random.bits(a, (1001, 3)), "normal": jax.random.normal(b, (257, 129)),
            "tnormal": jax.random.truncated_normal(c, -2.0, 2.0, (33, 17)),
            "uniform": jax.random.uniform(key, (4097,))}

  with threefry_gpu_kernel(init_rng_kernel()):
    lowered = jax.jit(draws).lower(jax.random.PRNGKey(42))
  return leaves_sha(lowered.compile()(jax.random.PRNGKey(42)))


def run_child(preset: str, image_size: int) -> dict:
  import logging

  import jax
  import jax.numpy as jnp

  from bench_finetune import synthetic_arrays
  from mjx_octo.finetune import checkpointing as ckpt_lib
  from mjx_octo.finetune.config import FinetuneConfig
  from mjx_octo.octo.octo_model import init_rng_kernel
  from train import octo_ft

  records = []

  class Keep(logging.Handler):
    def emit(self, record):
      records.append(record)

  octo_log = logging.getLogger("mjx_octo.octo.octo_model")
  octo_log.setLevel(logging.INFO)
  octo_log.addHandler(Keep())
  arrays = synthetic_arrays(200, image_size)
  stats = ckpt_lib.dataset_statistics(arrays.action_stats, arrays.num_frames,
                                      len(arrays.episode_starts))
  cfg = FinetuneConfig(model=preset, num_envs=0)
  t0 = time.perf_counter()
  model, _ = octo_ft.build_model(cfg, arrays, jnp.float32, stats)
  build_s = time.perf_counter() - t0
  phases = [r.args[2:5] for r in records if r.getMessage().startswith("OctoModel:")]
  return {"preset": preset, "kernel": init_rng_kernel(), "backend": jax.default_backend(),
          "device": jax.devices()[0].device_kind, "jax": jax.__version__, "build_s": build_s,
          "lower_s": phases[-1][0] if phases else None,
          "compile_s": phases[-1][1] if phases else None,
          "run_s": phases[-1][2] if phases else None,
          "params_sha": leaves_sha(model.params), "draws_sha": draws_sha()}


def main(argv: list[str] | None = None) -> list[dict]:
  args = cli(BenchInitConfig, argv, description=__doc__)
  if args.child:
    print("ROW " + json.dumps(run_child(args.child, args.image_size)), flush=True)
    return []
  rows = []
  for preset in [p for p in args.presets.split(",") if p]:
    for setting in [s for s in args.settings.split(",") if s]:
      print(f"[bench_init] {preset} with MJX_OCTO_INIT_RNG_KERNEL={setting} ...", flush=True)
      env = {**os.environ, "MJX_OCTO_INIT_RNG_KERNEL": setting}
      t0 = time.perf_counter()
      proc = subprocess.run([sys.executable, __file__, "--child", preset, "--image-size",
                             str(args.image_size)], env=env, capture_output=True, text=True)
      got = [ln[4:] for ln in proc.stdout.splitlines() if ln.startswith("ROW ")]
      if proc.returncode or not got:
        row = {"preset": preset, "setting": setting, "error": proc.stderr.strip()[-400:]}
      else:
        row = {**json.loads(got[-1]), "setting": setting,
               "process_s": time.perf_counter() - t0}
      print(f"[bench_init] {json.dumps(row)}", flush=True)
      rows.append(row)
  if args.out:
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"rows": rows}, indent=1))
  print("\n| preset | setting | threefry | build s | init compile s | same params | same draws |")
  print("|---|---|---|---|---|---|---|")
  for r in rows:
    if "error" in r:
      print(f"| {r['preset']} | {r['setting']} | error: {r['error'][-80:]} | | | | |")
      continue
    first = next(x for x in rows if x["preset"] == r["preset"] and "error" not in x)
    print(f"| {r['preset']} | {r['setting']} | {'GPU kernel' if r['kernel'] else 'default'} "
          f"({r['backend']}) | {r['build_s']:.1f} | {r['compile_s']:.1f} | "
          f"{'yes' if r['params_sha'] == first['params_sha'] else 'NO'} | "
          f"{'yes' if r['draws_sha'] == first['draws_sha'] else 'NO'} |")
  return rows


if __name__ == "__main__":
  main()
