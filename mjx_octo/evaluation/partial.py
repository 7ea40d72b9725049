"""Per-seed eval results on disk, so a sweep cut short (a device call's deadline, SIGTERM) resumes.

Each finished seed is written at once to ``OUT/partial/seed_<s>[_step_<n>].npz`` (temp file,
then rename). ``train.eval --resume`` reuses a seed's file only when its fingerprint, a digest
of every setting that changes an episode plus the checkpoint files' sizes and mtimes, equals the
current run's; anything else reruns that seed. A finished sweep removes the folder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from mjx_octo.evaluation.closed_loop import EpisodeResults

PARTIAL_DIR = "partial"
FORMAT_VERSION = 1
# settings that do not change which episodes run or how the policy acts in them ("seeds" is not
# one: a policy loader is handed the first seed)
NEUTRAL_FIELDS = ("out", "name", "progress", "resume", "video_episodes", "video_fps",
                  "num_render_workers", "tables_from", "preset")
_ARRAYS = ("success", "steps", "start_distance", "final_distance", "min_distance", "target",
           "init_qpos", "qpos_traj", "dist_traj")
_CHECKPOINT_FILES_MAX = 10_000


def _checkpoint_identity(path: str | None) -> list[Any]:
  """(relpath, size, mtime_ns) of every file under ``path``: a retrained checkpoint differs."""
  if not path:
    return []
  root = Path(path)
  if root.is_file():
    st = root.stat()
    return [[root.name, st.st_size, st.st_mtime_ns]]
  if not root.is_dir():
    return []
  files = []
  for p in sorted(root.rglob("*")):
    if p.is_file():
      st = p.stat()
      files.append([str(p.relative_to(root)), st.st_size, st.st_mtime_ns])
      if len(files) >= _CHECKPOINT_FILES_MAX:
        break
  return files


def fingerprint(config: Mapping[str, Any]) -> str:
  """A digest of the eval settings that matter to an episode, and of the checkpoint's files."""
  kept = {k: v for k, v in sorted(config.items()) if k not in NEUTRAL_FIELDS}
  doc = {"version": FORMAT_VERSION, "config": kept,
         "checkpoint_files": _checkpoint_identity(config.get("checkpoint"))}
  return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def seed_path(out: Path, seed: int, checkpoint_step: int | None) -> Path:
  step = "" if checkpoint_step is None else f"_step_{checkpoint_step}"
  return Path(out) / PARTIAL_DIR / f"seed_{seed}{step}.npz"


def save(out: Path, result: EpisodeResults, fp: str) -> Path:
  """Write one seed's results atomically (what the policy saw, ``frames``, is not kept)."""
  path = seed_path(out, result.seed, result.checkpoint_step)
  path.parent.mkdir(parents=True, exist_ok=True)
  meta = {"fingerprint": fp, "version": FORMAT_VERSION, "policy": result.policy,
          "seed": int(result.seed), "wall_s": float(result.wall_s),
          "num_steps_run": int(result.num_steps_run), "checkpoint_step": result.checkpoint_step}
  arrays = {k: getattr(result, k) for k in _ARRAYS if getattr(result, k) is not None}
  tmp = path.with_name(path.name + ".tmp")
  with open(tmp, "wb") as f:
    np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
  os.replace(tmp, path)
  return path


def load(out: Path, seed: int, checkpoint_step: int | None, fp: str
         ) -> tuple[EpisodeResults | None, str]:
  """The saved results of one seed if made under ``fp``, else None; and why, for the log."""
  path = seed_path(out, seed, checkpoint_step)
  if not path.exists():
    return None, "none saved"
  try:
    with np.load(path, allow_pickle=False) as z:
      meta = json.loads(str(z["meta"]))
      arrays = {k: z[k] for k in _ARRAYS if k in z.files}
  except (OSError, ValueError, KeyError) as e:
    return None, f"{path} unreadable ({type(e).__name__}: {e})"
  if meta.get("fingerprint") != fp:
    return None, f"{path} was made with other settings or another checkpoint"
  fields = {f.name for f in dataclasses.fields(EpisodeResults)}
  result = EpisodeResults(policy=meta["policy"], seed=meta["seed"], wall_s=meta["wall_s"],
                          num_steps_run=meta["num_steps_run"],
                          checkpoint_step=meta["checkpoint_step"],
                          **{k: v for k, v in arrays.items() if k in fields})
  return result, f"reused {path}"


def clear(out: Path) -> None:
  shutil.rmtree(Path(out) / PARTIAL_DIR, ignore_errors=True)
