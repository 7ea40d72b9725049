"""Batch renderer throughput: frames/s in total and per worker, for several worker counts.

  python bench/bench_render.py --workers 1,2,4,8,16 --frames-per-worker 200 --backend egl \
      --out runs/bench/render.json

One "frame" is one state rendered from both cameras (overhead 256^2 + wrist 128^2),
which is what the dataset stores per step. States are random arm poses and targets
in the reach zone. The last lines printed are a markdown table.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjx_octo.config import cli, write_json  # noqa: E402

HOME = (0.0, 0.0, 0.0, -1.5708, 0.0, 1.5708, -0.7853)


@dataclasses.dataclass
class BenchRenderConfig:
  """Batch renderer frames/s (python bench/bench_render.py)."""
  workers: str = "1,2"  # comma-separated worker counts to try
  frames_per_worker: int = 60  # frames rendered per worker in each timed call
  backend: str = "osmesa"  # osmesa | egl
  shadows: str = "off"  # off | on | both (both times each worker count twice)
  repeats: int = 2  # timed calls per setting; the best is reported
  model: str | None = None  # MJCF path; None = the project's Panda (load_mj_model)
  offsamples: str = "model"  # MSAA samples to try, comma-separated ("model" = the MJCF's, e.g. "model,0")
  readback: str = "sync"  # how frames leave GL, comma-separated: sync (mjr_readPixels) and/or pbo
  out: str | None = None  # JSON log path


def random_states(n: int, seed: int = 0):
  import numpy as np
  rng = np.random.default_rng(seed)
  qpos = np.asarray(HOME) + rng.uniform(-0.5, 0.5, (n, 7))
  target = np.c_[rng.uniform(0.3, 0.7, n), rng.uniform(-0.3, 0.3, n), rng.uniform(0.4, 0.75, n)]
  return qpos, target


def bench_one(workers: int, frames: int, backend: str, shadows: bool, repeats: int,
              model: str | None = None, offsamples: int | None = None,
              readback: str = "sync") -> dict:
  from render import BatchRenderer

  qpos, target = random_states(frames)
  t0 = time.perf_counter()
  with BatchRenderer(num_workers=workers, backend=backend, shadows=shadows, model_xml=model,
                     offsamples=offsamples, readback=readback) as r:
    start_s = time.perf_counter() - t0
    r.render(qpos[:workers], target[:workers])  # warm every context
    best = float("inf")
    for _ in range(repeats):
      t0 = time.perf_counter()
      frames_out = r.render(qpos, target)
      best = min(best, time.perf_counter() - t0)
    t0 = time.perf_counter()
    for i in range(20):  # closed-loop use: a small batch per call
      r.render(qpos[:workers], target[:workers])
    small_ms = (time.perf_counter() - t0) / 20 * 1e3
  fps = frames / best
  return {"workers": workers, "backend": backend, "shadows": shadows, "offsamples": offsamples,
          "readback": readback, "frames": frames,
          "seconds": best, "fps_total": fps, "fps_per_worker": fps / workers,
          "start_s": start_s, "small_batch_ms": small_ms, "capacity": r.capacity,
          "pixels_sha256": pixels_digest(frames_out)}


def pixels_digest(frames) -> str:
  """One digest of every camera's frames: rows with equal states and look must agree."""
  h = hashlib.sha256()
  for a in frames:
    h.update(a.tobytes())
  return h.hexdigest()[:16]


def readback_agreement(rows: list[dict]) -> dict[str, bool]:
  """Per (workers, shadows, MSAA): whether every read-back gave the same pixels."""
  groups: dict[str, set] = {}
  for r in rows:
    key = f"workers={r['workers']} shadows={r['shadows']} offsamples={r['offsamples']}"
    groups.setdefault(key, set()).add(r["pixels_sha256"])
  return {k: len(v) == 1 for k, v in groups.items()}


def main() -> list[dict]:
  cfg = cli(BenchRenderConfig)
  counts = [int(x) for x in cfg.workers.split(",") if x]
  modes = {"off": [False], "on": [True], "both": [False, True]}[cfg.shadows]
  samples = [None if x == "model" else int(x) for x in cfg.offsamples.split(",") if x]
  readbacks = [x for x in cfg.readback.split(",") if x]
  from render.worker import READBACKS
  bad = [x for x in readbacks if x not in READBACKS]
  if bad or not readbacks:
    raise SystemExit(f"bench_render: --readback {cfg.readback!r}: want a comma-separated subset "
                     f"of {READBACKS}")
  rows = []
  for shadows in modes:
    for ms in samples:
      for w in counts:
        for rb in readbacks:  # side by side at each worker count
          row = bench_one(w, w * cfg.frames_per_worker, cfg.backend, shadows, cfg.repeats,
                          cfg.model, ms, rb)
          rows.append(row)
          print(json.dumps(row), flush=True)
  host = {"host": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version()}
  agree = readback_agreement(rows) if len(readbacks) > 1 else {}
  if cfg.out:
    write_json(cfg.out, {"config": dataclasses.asdict(cfg), "host": host, "rows": rows,
                         "readbacks_same_pixels": agree})
  print(f"\nrenderer on {host['host']} ({host['cpus']} CPUs), one frame = overhead 256^2 + wrist 128^2")
  print("| backend | readback | shadows | MSAA | workers | frames/s total | frames/s per worker | "
        "start (s) | batch of `workers` (ms) |")
  print("|---|---|---|---|---|---|---|---|---|")
  for r in rows:
    ms = "model" if r["offsamples"] is None else r["offsamples"]
    print(f"| {r['backend']} | {r['readback']} | {'on' if r['shadows'] else 'off'} | {ms} | "
          f"{r['workers']} | "
          f"{r['fps_total']:.1f} | {r['fps_per_worker']:.1f} | {r['start_s']:.2f} | "
          f"{r['small_batch_ms']:.1f} |")
  if agree:
    same = all(agree.values())
    print(f"\nread-backs {', '.join(readbacks)} gave the same pixels: "
          f"{'yes' if same else 'NO: ' + ', '.join(k for k, v in agree.items() if not v)}")
  return rows


if __name__ == "__main__":
  main()
