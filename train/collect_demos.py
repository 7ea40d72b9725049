"""Teacher demonstrations as an image dataset: ``python -m train.collect_demos --teacher DIR``.

Rolls the SAC teacher out in ``--num-episodes`` MJX envs (one jitted scan,
stochastic actions unless ``--deterministic``), keeps the successful episodes
(``--keep-failures`` keeps all), renders every recorded frame from the overhead
and wrist cameras with the batch renderer, and writes the dataset atomically to
``--out`` (format: docs/DATASET.md). ``--contact-sheet PNG`` also writes sample
frames. The render pool starts first, so its spawn overlaps the JAX compile.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Literal, Sequence

from mjx_octo.config import cli, to_dict


@dataclasses.dataclass
class CollectDemosConfig:
  """Roll out a SAC teacher, render both cameras, write a demo dataset (python -m train.collect_demos)."""
  teacher: str = ""  # teacher dir written by train.sac_brax (or a run dir holding teacher/)
  out: str = "runs/demos"  # dataset dir; written atomically, never half-complete
  num_episodes: int = 300  # episodes rolled out (one per env); kept ones are written
  deterministic: bool = False  # mean action instead of samples (stochastic demos generalise)
  action_noise: float = 0.0  # DART: the env executes a + N(0, σ²) (clipped); labels stay a
  keep_failures: bool = False  # also write episodes that never reached the target
  seed: int = 0  # keys the targets and the action noise (targets no eval seed shares)
  num_steps: int | None = None  # control steps per episode; None = the env's MAX_STEPS
  chunk_size: int = 4096  # envs per jitted scan (memory bound on the accelerator)
  num_workers: int | None = None  # render workers; None = one per core (capped)
  render_readback: Literal["auto", "sync", "pbo"] = "auto"  # frames out of GL; auto: pbo on egl, sync on osmesa
  gl_backend: Literal["osmesa", "egl"] = "osmesa"  # osmesa: CPU llvmpipe; egl: GPU hosts
  shadows: bool = False  # shadows + reflections: ~16-18x slower on llvmpipe (docs/DATASET.md)
  offsamples: int | None = None  # MSAA samples; None = the model's (4); 0: ~2.5x faster on CPU
  overwrite: bool = False  # replace an existing --out
  fsync: bool = True  # flush arrays to disk before the rename (durable across power loss)
  contact_sheet: str | None = None  # also write a PNG of sample frames here
  progress: bool = True  # tqdm bars
  preset: str | None = None  # set by --preset (provenance only)


def _git_commit() -> str | None:
  try:
    return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                          cwd=Path(__file__).resolve().parent).stdout.strip() or None
  except (OSError, subprocess.SubprocessError):
    return None


def _bar(total: int, desc: str, unit: str, enabled: bool):
  from tqdm import tqdm
  return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, file=sys.stderr,
              dynamic_ncols=True, smoothing=0.1)


def check_disk(out: Path, nbytes: int) -> None:
  """Fail before rolling out if the images cannot fit beside ``--out``."""
  parent = out.absolute().parent
  while not parent.exists():
    parent = parent.parent
  free = shutil.disk_usage(parent).free
  if nbytes * 1.02 > free:
    raise SystemExit(f"--out {out}: the dataset needs {nbytes / 1e9:.1f} GB but {parent} has "
                     f"{free / 1e9:.1f} GB free; lower --num-episodes or pick another --out")


def collect(cfg: CollectDemosConfig) -> dict[str, Any]:
  """Run the whole job; returns the summary that is also stored in ``meta.json``."""
  import jax
  import mujoco
  import numpy as np

  from mjx_octo.dataset import format as fmt
  from mjx_octo.dataset.writer import DatasetWriter, camera_meta, check_target, episode_meta
  from mjx_octo.envs import ACTION_SCALE, MAX_STEPS, SUCCESS_DIST, FrankaReach
  from mjx_octo.rollout import DEMO_RESET_STREAM, check_action_noise, collect_rollouts
  from mjx_octo.teacher import load_teacher
  from render import BatchRenderer

  if not cfg.teacher:
    raise SystemExit("--teacher DIR is required (a teacher saved by train.sac_brax)")
  try:  # before the render pool starts
    check_action_noise(cfg.action_noise)
  except ValueError as e:
    raise SystemExit(str(e)) from None
  out = Path(cfg.out)
  try:
    check_target(out.absolute(), cfg.overwrite)
  except FileExistsError as e:
    raise SystemExit(str(e)) from None
  sizes = {cam: size for cam, (_, size) in fmt.CAMERAS.items()}
  timings: dict[str, float] = {}
  t_all = time.perf_counter()
  teacher = load_teacher(cfg.teacher)
  env = FrankaReach()
  t0 = time.perf_counter()
  renderer = BatchRenderer(num_workers=cfg.num_workers, backend=cfg.gl_backend,
                           model_xml=env.mj_model if hasattr(env, "mj_model") else None,
                           overhead_size=sizes["overhead"], wrist_size=sizes["wrist"],
                           shadows=cfg.shadows, offsamples=cfg.offsamples,
                           readback=cfg.render_readback)
  timings["renderer_start_s"] = time.perf_counter() - t0
  try:
    num_steps = cfg.num_steps or MAX_STEPS
    bar = _bar(cfg.num_episodes, "rollout", "ep", cfg.progress)
    rollouts = collect_rollouts(env, teacher, cfg.num_episodes, cfg.seed,
                                deterministic=cfg.deterministic, num_steps=num_steps,
                                chunk_size=cfg.chunk_size, action_noise=cfg.action_noise,
                                progress=bar.update)
    bar.close()
    timings["rollout_s"] = rollouts.seconds
    summ = rollouts.summary()
    mode = "deterministic" if cfg.deterministic else "stochastic"
    if cfg.action_noise > 0:
      mode += f", executed with noise std {cfg.action_noise:g}"
    print(f"[collect_demos] teacher success {summ['num_success']}/{summ['num_episodes']} = "
          f"{100 * summ['success_rate']:.1f}% ({mode}, {num_steps} steps, "
          f"{summ['env_steps'] / rollouts.seconds:,.0f} env steps/s incl. compile)", flush=True)
    frames, episodes = rollouts.flatten(keep_failures=cfg.keep_failures)
    n = int(frames["qpos"].shape[0])
    if n == 0:
      raise SystemExit("[collect_demos] no successful episode to write; check the teacher or "
                       "pass --keep-failures")
    for name in ("action", "qpos", "state", "target", "teacher_action"):
      bad = ~np.isfinite(frames[name])
      if bad.any():
        raise SystemExit(f"[collect_demos] the rollout produced NaN/inf in {name} (frame "
                         f"{int(np.flatnonzero(bad.reshape(n, -1).any(1))[0])}); not writing")
    frame_bytes = sum(s * s * 3 for s in sizes.values())
    check_disk(out, n * frame_bytes)

    with DatasetWriter(out, overwrite=cfg.overwrite, fsync=cfg.fsync) as w:
      for name, arr in frames.items():
        w.put(name, arr)
      paths = [w.create_npy(fmt.CAMERAS[c][0], (n, s, s, 3), np.uint8) for c, s in sizes.items()]
      bar = _bar(n, f"render ({renderer.num_workers} x {cfg.gl_backend})", "frame", cfg.progress)
      t0 = time.perf_counter()
      renderer.render_to_npy(frames["qpos"], frames["target"], paths, progress=bar.update)
      bar.close()
      timings["render_s"] = time.perf_counter() - t0
      renderer.close()
      summary = {
          "rollout": summ, "num_frames": n, "num_episodes_kept": int(episodes["start"].size),
          "timings": dict(timings), "render_fps": n / max(timings["render_s"], 1e-9)}
      meta = {
          "episodes": episode_meta(episodes),
          "cameras": camera_meta(sizes),
          "action": {"units": "rad", "definition": fmt.ACTION_DEFINITION,
                     "action_scale": float(ACTION_SCALE)},
          "env": {"name": type(env).__name__, "max_steps": int(num_steps),
                  "success_dist": float(SUCCESS_DIST)},
          "provenance": {
              "teacher": str(Path(cfg.teacher).absolute()), "seed": cfg.seed,
              "reset_stream": DEMO_RESET_STREAM,  # disjoint from every eval seed's episodes
              "deterministic": cfg.deterministic, "keep_failures": cfg.keep_failures,
              "action_noise": cfg.action_noise,
              "config": to_dict(cfg), "git_commit": _git_commit(),
              "versions": {"python": platform.python_version(), "jax": jax.__version__,
                           "mujoco": mujoco.__version__},
              "renderer": {"backend": cfg.gl_backend, "workers": renderer.num_workers,
                           "shadows": cfg.shadows, "offsamples": cfg.offsamples,
                           "readback": renderer.readback},
              "host": platform.node(), "devices": [str(d) for d in jax.devices()]},
          "collection": summary,
      }
      t0 = time.perf_counter()
      w.commit(meta)
      timings["write_s"] = time.perf_counter() - t0
  finally:
    renderer.close()
  timings["total_s"] = time.perf_counter() - t_all
  summary["timings"] = timings
  print(f"[collect_demos] wrote {out}: {summary['num_episodes_kept']} episodes, {n} frames "
        f"(rollout {timings['rollout_s']:.1f}s, render {timings['render_s']:.1f}s = "
        f"{summary['render_fps']:.0f} frames/s, write {timings['write_s']:.1f}s, "
        f"total {timings['total_s']:.1f}s)", flush=True)
  if cfg.contact_sheet:
    from mjx_octo.dataset import load_dataset
    from mjx_octo.dataset.contact_sheet import make_contact_sheet
    png = make_contact_sheet(load_dataset(out, verify="fast"), cfg.contact_sheet, seed=cfg.seed)
    print(f"[collect_demos] contact sheet: {png}", flush=True)
  print("[collect_demos] summary " + json.dumps(summary, sort_keys=True), flush=True)
  return summary


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
  cfg = cli(CollectDemosConfig, argv)
  return collect(cfg)


if __name__ == "__main__":
  main()
