"""Demo collection throughput: rollout env steps/s, and end-to-end time for the dataset.

  python bench/bench_demos.py --teacher runs/sac/teacher --num-envs 300,1000,10000 \
      --e2e-episodes 300 --gl-backend egl --out runs/bench/demos.json

Rollout rows time the jitted scan alone (the compile is timed separately, from
the first call). The end-to-end row runs ``python -m train.collect_demos`` as a
fresh process, so it includes interpreter start, imports, compile, rendering and
the atomic write. Without ``--teacher`` a randomly initialised teacher is used
(``--keep-failures`` then keeps its episodes). The last lines are a markdown table.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# JAX's GPU client grabs 75% of device memory when it starts, and keeps it. The rollout rows
# run in this process and the end-to-end row in a child, which then found too little left
# (CUDA_ERROR_OUT_OF_MEMORY on an H200, 2026-12-20). So this process takes memory only as
# it needs it, and the child gets the user's own setting back. Read when the backend starts.
PREALLOCATE_ENV = "XLA_PYTHON_CLIENT_PREALLOCATE"
_USER_PREALLOCATE = os.environ.get(PREALLOCATE_ENV)
os.environ[PREALLOCATE_ENV] = "false"

from mjx_octo.config import cli, write_json  # noqa: E402


@dataclasses.dataclass
class BenchDemosConfig:
  """Rollout env steps/s and end-to-end demo collection time (python bench/bench_demos.py)."""
  teacher: str | None = None  # teacher dir; None = random-init teacher (throughput only)
  num_envs: str = "32"  # comma-separated env counts for the rollout rows
  chunk_size: int = 4096
  num_steps: int | None = None  # None = the env's MAX_STEPS
  e2e_episodes: int = 0  # episodes for the end-to-end row (300 = the default dataset); 0 = skip
  num_workers: int | None = None  # render workers for the end-to-end row
  gl_backend: str = "osmesa"
  fsync: bool = True
  keep_dataset: str | None = None  # keep the end-to-end dataset here instead of deleting it
  out: str | None = None  # JSON log path


def random_teacher_dir(path: Path) -> Path:
  """Save a randomly initialised SAC teacher (right shapes, meaningless actions)."""
  import jax
  import numpy as np

  from mjx_octo.teacher import NetworkSpec, make_teacher, save_teacher
  from mjx_octo.teacher.policy import sac_networks

  spec = NetworkSpec(obs_size=20, action_size=7, hidden_layer_sizes=(256, 256),
                     normalize_observations=True)
  params = sac_networks(spec).policy_network.init(jax.random.PRNGKey(0))
  norm = {"mean": np.zeros(20, np.float32), "std": np.ones(20, np.float32)}
  save_teacher(path, make_teacher(params, norm, spec))
  return path


def result_doc(cfg: BenchDemosConfig, rows: list[dict], e2e: dict | None,
               partial: bool = False) -> dict:
  host = {"host": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version()}
  doc = {"config": dataclasses.asdict(cfg), "host": host, "rollout": rows, "end_to_end": e2e}
  return {**doc, "partial": True} if partial else doc


def save_partial(cfg: BenchDemosConfig, rows: list[dict]) -> None:
  """A lease cut short keeps the rows measured so far."""
  if cfg.out:
    write_json(cfg.out, result_doc(cfg, rows, None, partial=True))


def rollout_rows(teacher_dir: Path, counts: list[int], cfg: BenchDemosConfig) -> list[dict]:
  import jax

  from mjx_octo.envs import MAX_STEPS, FrankaReach
  from mjx_octo.rollout import collect_rollouts
  from mjx_octo.teacher import load_teacher

  env, teacher = FrankaReach(), load_teacher(teacher_dir)
  steps = cfg.num_steps or MAX_STEPS
  rows = []
  for n in counts:
    first = collect_rollouts(env, teacher, n, 0, num_steps=steps, chunk_size=cfg.chunk_size)
    timed = collect_rollouts(env, teacher, n, 1, num_steps=steps, chunk_size=cfg.chunk_size)
    chunk = min(n, cfg.chunk_size)
    row = {"num_envs": n, "chunk_size": chunk, "num_steps": steps, "env_steps": n * steps,
           "first_call_s": first.seconds, "seconds": timed.seconds,
           "env_steps_per_s": n * steps / timed.seconds, "success_rate": timed.success_rate,
           "device": str(jax.devices()[0])}
    rows.append(row)
    print(json.dumps(row), flush=True)
    save_partial(cfg, rows)
  return rows


def child_env() -> dict[str, str]:
  """The environment for ``train.collect_demos``: ours, with the user's preallocation."""
  env = dict(os.environ)
  if _USER_PREALLOCATE is None:
    env.pop(PREALLOCATE_ENV, None)
  else:
    env[PREALLOCATE_ENV] = _USER_PREALLOCATE
  return env


def e2e_row(teacher_dir: Path, cfg: BenchDemosConfig, random_teacher: bool, work: Path) -> dict:
  out = Path(cfg.keep_dataset) if cfg.keep_dataset else work / "demos"
  cmd = [sys.executable, "-m", "train.collect_demos", "--teacher", str(teacher_dir),
         "--num-episodes", str(cfg.e2e_episodes), "--out", str(out), "--gl-backend", cfg.gl_backend,
         "--overwrite", "--no-progress"]
  cmd += ["--num-workers", str(cfg.num_workers)] if cfg.num_workers else []
  cmd += ["--num-steps", str(cfg.num_steps)] if cfg.num_steps else []
  cmd += ["--keep-failures"] if random_teacher else []
  cmd += [] if cfg.fsync else ["--no-fsync"]
  t0 = time.perf_counter()
  proc = subprocess.run(cmd, cwd=ROOT, env=child_env(), capture_output=True, text=True)
  wall = time.perf_counter() - t0
  if proc.returncode != 0:
    raise SystemExit(f"bench_demos: collect_demos failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
  meta = json.loads((out / "meta.json").read_text())
  lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("[collect_demos] summary ")]
  col = json.loads(lines[-1].split(" ", 2)[2]) if lines else meta["collection"]
  size = sum(f.stat().st_size for f in out.iterdir())
  row = {"episodes": cfg.e2e_episodes, "kept": col["num_episodes_kept"], "frames": col["num_frames"],
         "images": 2 * col["num_frames"], "wall_s": wall, "bytes": size,
         "render_workers": meta["provenance"]["renderer"]["workers"], "backend": cfg.gl_backend,
         "fsync": cfg.fsync, **{k: v for k, v in col["timings"].items()},
         "render_fps": col["render_fps"], "teacher_success": col["rollout"]["success_rate"]}
  print(json.dumps(row), flush=True)
  if not cfg.keep_dataset:
    shutil.rmtree(out, ignore_errors=True)
  return row


def main() -> dict:
  cfg = cli(BenchDemosConfig)
  counts = [int(x) for x in cfg.num_envs.split(",") if x]
  work = Path(tempfile.mkdtemp(prefix="bench_demos_"))
  try:
    random_teacher = cfg.teacher is None
    teacher_dir = random_teacher_dir(work / "teacher") if random_teacher else Path(cfg.teacher)
    rows = rollout_rows(teacher_dir, counts, cfg) if counts else []
    e2e = e2e_row(teacher_dir, cfg, random_teacher, work) if cfg.e2e_episodes else None
  finally:
    shutil.rmtree(work, ignore_errors=True)
  result = result_doc(cfg, rows, e2e)
  host = result["host"]
  if cfg.out:
    write_json(cfg.out, result)
  print(f"\ndemo collection on {host['host']} ({host['cpus']} CPUs)"
        + (" -- random teacher" if random_teacher else ""))
  if rows:
    print("| envs | chunk | steps | compile+first call (s) | scan (s) | env steps/s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
      print(f"| {r['num_envs']} | {r['chunk_size']} | {r['num_steps']} | {r['first_call_s']:.1f} | "
            f"{r['seconds']:.2f} | {r['env_steps_per_s']:,.0f} |")
  if e2e:
    print("\n| episodes | kept | images | end-to-end (s) | rollout (s) | render (s) | render frames/s "
          "| write (s) | GB |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(f"| {e2e['episodes']} | {e2e['kept']} | {e2e['images']} | {e2e['wall_s']:.1f} | "
          f"{e2e['rollout_s']:.1f} | {e2e['render_s']:.1f} | {e2e['render_fps']:.0f} | "
          f"{e2e.get('write_s', float('nan')):.1f} | {e2e['bytes'] / 1e9:.2f} |")
  return result


if __name__ == "__main__":
  main()
