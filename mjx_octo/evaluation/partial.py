"""Per-seed eval results on disk, so a sweep cut short (a device call's deadline, SIGTERM) resumes.

Each finished seed is written at once to ``OUT/partial/seed_<s>[_step_<n>].npz`` (temp file,
fsync, then rename). ``train.eval --resume`` reuses a seed's file only when its fingerprint
matches the current run's: every setting that reaches an episode or the policy, the ``MJX_OCTO_*``
environment, the checkpoint files' sizes and mtimes, and the contents of the code that ran
(the caller's ``code_roots``). Anything else reruns that seed. A plain run (no ``--resume``)
starts by removing the folder, and a finished sweep removes it too.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from mjx_octo.evaluation.closed_loop import EpisodeResults

PARTIAL_DIR = "partial"
FORMAT_VERSION = 2
# settings that do not change which episodes run or how the policy acts in them ("seeds" is not
# one: a policy loader is handed the first seed)
NEUTRAL_FIELDS = ("out", "name", "progress", "resume", "video_episodes", "video_fps",
                  "num_render_workers", "tables_from", "preset")
ENV_PREFIX = "MJX_OCTO_"  # the package's own switches (tokenizer, model files, ...)
# EpisodeResults' array fields, all but frames (what the policy saw), which a resume does not need
_ARRAYS = ("success", "steps", "start_distance", "final_distance", "min_distance", "target",
           "init_qpos", "qpos_traj", "dist_traj")


def _checkpoint_digest(path: str | None, skip: Path | None) -> str:
  """A digest of (relpath, size, mtime_ns) of the checkpoint's files: a retrain changes it.

  ``skip`` (the eval's own ``--out``, if it lies inside the checkpoint dir) is left out, so the
  eval's own writes do not change the checkpoint's identity.
  """
  if not path:
    return ""
  root = Path(path)
  h = hashlib.sha256()
  paths = [root] if root.is_file() else sorted(root.rglob("*")) if root.is_dir() else []
  skip = skip.resolve() if skip is not None else None
  for p in paths:
    if not p.is_file() or (skip is not None and p.resolve().is_relative_to(skip)):
      continue
    st = p.stat()
    h.update(json.dumps([str(p.relative_to(root)) if p != root else p.name, st.st_size,
                         st.st_mtime_ns]).encode())
  return h.hexdigest()[:16]


def code_digest(roots: Sequence[Path]) -> str:
  """A digest of every source and data file under ``roots`` (by content; bytecode left out).

  A fix to the env, the renderer or the policy between a cut run and its resume would otherwise
  mix episodes of two programs in one table.
  """
  h = hashlib.sha256()
  for root in roots:
    root = Path(root)
    files = [root] if root.is_file() else sorted(root.rglob("*"))  # a module file, or a package
    for p in files:
      if not p.is_file() or "__pycache__" in p.parts or p.suffix == ".pyc":
        continue
      h.update(f"{root.name}/{p.relative_to(root) if p != root else ''}\0".encode())
      h.update(hashlib.sha256(p.read_bytes()).digest())
  return h.hexdigest()[:16]


def fingerprint(config: Mapping[str, Any], out: Path | None = None,
                code_roots: Sequence[Path] = ()) -> dict[str, Any]:
  """What must match for a saved seed to stand for a fresh one (JSON-able, compared by key)."""
  settings = {k: v for k, v in sorted(config.items()) if k not in NEUTRAL_FIELDS}
  env = {k: v for k, v in sorted(os.environ.items()) if k.startswith(ENV_PREFIX)}
  return json.loads(json.dumps({
      "version": FORMAT_VERSION, "settings": settings, "env": env,
      "checkpoint_files": _checkpoint_digest(config.get("checkpoint"), out),
      "code": code_digest(code_roots)}, default=str))


def _differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> str:
  diffs = []
  for key in ("settings", "env"):
    a, b = saved.get(key) or {}, current.get(key) or {}
    diffs += [f"{key} {k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b))
              if a.get(k) != b.get(k)]
  if saved.get("checkpoint_files") != current.get("checkpoint_files"):
    diffs.append("the checkpoint's files changed")
  if saved.get("code") != current.get("code"):
    diffs.append("the code changed")
  if saved.get("version") != current.get("version"):
    diffs.append(f"format {saved.get('version')} -> {current.get('version')}")
  return "; ".join(diffs) or "another fingerprint"


def seed_path(out: Path, seed: int, checkpoint_step: int | None) -> Path:
  """One file per (seed, checkpoint step): a training curve keeps each checkpoint's seeds."""
  step = "" if checkpoint_step is None else f"_step_{checkpoint_step}"
  return Path(out) / PARTIAL_DIR / f"seed_{seed}{step}.npz"


def save(out: Path, result: EpisodeResults, fp: Mapping[str, Any]) -> Path:
  """Write one seed's results atomically; what the policy saw (``frames``) is not kept."""
  from mjx_octo.config import write_atomic

  meta = {"fingerprint": fp, "policy": result.policy, "seed": int(result.seed),
          "wall_s": float(result.wall_s), "num_steps_run": int(result.num_steps_run),
          "checkpoint_step": result.checkpoint_step}
  arrays = {k: getattr(result, k) for k in _ARRAYS if getattr(result, k) is not None}

  def write(tmp: Path) -> None:
    with open(tmp, "wb") as f:
      np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
      f.flush()
      os.fsync(f.fileno())

  return write_atomic(seed_path(out, result.seed, result.checkpoint_step), write)


def save_or_warn(out: Path, result: EpisodeResults, fp: Mapping[str, Any]) -> None:
  """A sweep that could finish must not die because its resume file could not be written."""
  try:
    save(out, result, fp)
  except OSError as e:
    print(f"[eval] warning: could not save seed {result.seed} under {Path(out) / PARTIAL_DIR} "
          f"({type(e).__name__}: {e}); a --resume run would rerun it", flush=True)


def load(out: Path, seed: int, checkpoint_step: int | None, fp: Mapping[str, Any]
         ) -> tuple[EpisodeResults | None, str]:
  """The saved results of one seed if made under ``fp``, else None; and why, for the log."""
  path = seed_path(out, seed, checkpoint_step)
  if not path.exists():
    return None, "none saved"
  try:
    with np.load(path, allow_pickle=False) as z:
      meta = json.loads(str(z["meta"]))
      arrays = {k: z[k] for k in _ARRAYS if k in z.files}
  except Exception as e:  # noqa: BLE001 - a damaged file (a crash mid-write) means: run again
    return None, f"{path} unreadable ({type(e).__name__}: {e}), so it runs again"
  if meta.get("fingerprint") != fp:
    return None, (f"{path} does not match this run ({_differences(meta.get('fingerprint') or {}, fp)}),"
                  " so it runs again")
  result = EpisodeResults(policy=meta["policy"], seed=meta["seed"], wall_s=meta["wall_s"],
                          num_steps_run=meta["num_steps_run"],
                          checkpoint_step=meta["checkpoint_step"], **arrays)
  return result, f"reused {path}"


def clear(out: Path) -> None:
  """Drop every saved seed (a plain run's fresh start, or a finished sweep's tidy-up)."""
  shutil.rmtree(Path(out) / PARTIAL_DIR, ignore_errors=True)
