"""Per-episode records and their on-disk schema (``episodes.csv`` / ``episodes.json``).

One row per closed-loop episode. The schema is versioned and documented in docs/EVAL.md; the
reader checks columns and types so a stale or hand-edited file fails with its name and row.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from mjx_octo.config import write_text_atomic

SCHEMA_VERSION = 1
NUM_JOINTS = 7


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
  """What one episode did. Distances in metres; ``steps`` = control steps until done."""
  policy: str
  seed: int
  episode: int  # index within the seed's batch; (seed, episode) fixes target and start state
  success: bool
  steps: int
  start_distance: float
  final_distance: float
  min_distance: float
  target: tuple[float, float, float]
  init_qpos: tuple[float, ...]  # 7 joint angles (rad) at reset
  checkpoint_step: int | None = None  # training step of the evaluated checkpoint, if known


# Flat CSV columns, in order. Vectors are spread over numbered columns.
CSV_COLUMNS: tuple[str, ...] = (
    "policy", "seed", "episode", "success", "steps", "start_distance", "final_distance",
    "min_distance", "target_x", "target_y", "target_z",
    *(f"init_qpos_{i}" for i in range(NUM_JOINTS)), "checkpoint_step")


class EpisodeSchemaError(ValueError):
  """An episodes file that does not match the schema."""


def _flat(rec: EpisodeRecord) -> dict[str, Any]:
  row = {
      "policy": rec.policy, "seed": rec.seed, "episode": rec.episode,
      "success": int(bool(rec.success)), "steps": rec.steps,
      "start_distance": rec.start_distance, "final_distance": rec.final_distance,
      "min_distance": rec.min_distance,
      "target_x": rec.target[0], "target_y": rec.target[1], "target_z": rec.target[2],
      "checkpoint_step": "" if rec.checkpoint_step is None else rec.checkpoint_step,
  }
  for i, q in enumerate(rec.init_qpos):
    row[f"init_qpos_{i}"] = q
  return row


def _fmt_float(x: float) -> str:
  return repr(float(x))  # shortest string that round-trips exactly


def write_csv(path: str | os.PathLike, records: Sequence[EpisodeRecord]) -> None:
  """Write ``records`` as CSV atomically (temp file + rename)."""
  buf = io.StringIO()
  w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
  w.writeheader()
  for rec in records:
    row = _flat(rec)
    w.writerow({k: (_fmt_float(v) if isinstance(v, float) else v) for k, v in row.items()})
  write_text_atomic(path, buf.getvalue())


def write_json(path: str | os.PathLike, records: Sequence[EpisodeRecord],
               meta: dict[str, Any] | None = None) -> None:
  """Write ``{"schema_version", "meta", "episodes": [...]}`` atomically."""
  doc = {"schema_version": SCHEMA_VERSION, "meta": meta or {},
         "episodes": [_to_json(r) for r in records]}
  write_text_atomic(path, json.dumps(doc, indent=1, default=_json_default) + "\n")


def _to_json(rec: EpisodeRecord) -> dict[str, Any]:
  d = dataclasses.asdict(rec)
  d["target"] = list(rec.target)
  d["init_qpos"] = list(rec.init_qpos)
  return d


def _json_default(x: Any) -> Any:
  if isinstance(x, np.generic):
    return x.item()
  if isinstance(x, np.ndarray):
    return x.tolist()
  return str(x)


def _parse_bool(v: Any, where: str) -> bool:
  if isinstance(v, bool):
    return v
  s = str(v).strip().lower()
  if s in ("1", "true"):
    return True
  if s in ("0", "false"):
    return False
  raise EpisodeSchemaError(f"{where}: 'success' must be 0/1 or true/false, got {v!r}")


def _record(d: dict[str, Any], where: str) -> EpisodeRecord:
  try:
    target = tuple(float(x) for x in d["target"])
    qpos = tuple(float(x) for x in d["init_qpos"])
    if len(target) != 3 or len(qpos) != NUM_JOINTS:
      raise EpisodeSchemaError(
          f"{where}: target needs 3 values and init_qpos {NUM_JOINTS}, got {len(target)}/{len(qpos)}")
    step = d.get("checkpoint_step")
    rec = EpisodeRecord(
        policy=str(d["policy"]), seed=int(d["seed"]), episode=int(d["episode"]),
        success=_parse_bool(d["success"], where), steps=int(d["steps"]),
        start_distance=float(d["start_distance"]), final_distance=float(d["final_distance"]),
        min_distance=float(d["min_distance"]), target=target, init_qpos=qpos,
        checkpoint_step=None if step in (None, "") else int(step))
  except KeyError as e:
    raise EpisodeSchemaError(f"{where}: missing key {e.args[0]!r}") from None
  except (TypeError, ValueError) as e:
    if isinstance(e, EpisodeSchemaError):
      raise
    raise EpisodeSchemaError(f"{where}: bad value ({e})") from None
  for name in ("start_distance", "final_distance", "min_distance"):
    if not math.isfinite(getattr(rec, name)):
      raise EpisodeSchemaError(f"{where}: {name} is not finite")
  return rec


def read_csv(path: str | os.PathLike) -> list[EpisodeRecord]:
  """Read and validate an ``episodes.csv``."""
  path = Path(path)
  with path.open(newline="") as f:
    reader = csv.DictReader(f)
    header = tuple(reader.fieldnames or ())
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
      raise EpisodeSchemaError(f"{path}: missing columns {missing} (schema v{SCHEMA_VERSION})")
    out = []
    for i, row in enumerate(reader):
      row = dict(row)
      row["target"] = [row["target_x"], row["target_y"], row["target_z"]]
      row["init_qpos"] = [row[f"init_qpos_{j}"] for j in range(NUM_JOINTS)]
      out.append(_record(row, f"{path} row {i + 2}"))
  return out


def read_json(path: str | os.PathLike) -> tuple[list[EpisodeRecord], dict[str, Any]]:
  """Read and validate an ``episodes.json``; returns (records, meta)."""
  path = Path(path)
  try:
    doc = json.loads(path.read_text())
  except json.JSONDecodeError as e:
    raise EpisodeSchemaError(f"{path}: not valid JSON ({e})") from None
  if not isinstance(doc, dict) or "episodes" not in doc:
    raise EpisodeSchemaError(f"{path}: expected an object with an 'episodes' list")
  version = doc.get("schema_version")
  if version != SCHEMA_VERSION:
    raise EpisodeSchemaError(f"{path}: schema_version {version!r}, this reader knows {SCHEMA_VERSION}")
  recs = [_record(d, f"{path} episodes[{i}]") for i, d in enumerate(doc["episodes"])]
  return recs, dict(doc.get("meta") or {})


def records_to_arrays(records: Iterable[EpisodeRecord]) -> dict[str, np.ndarray]:
  """Column arrays (success, steps, distances, seed, ...) for stats and plots."""
  recs = list(records)
  return {
      "seed": np.array([r.seed for r in recs], np.int64),
      "episode": np.array([r.episode for r in recs], np.int64),
      "success": np.array([r.success for r in recs], bool),
      "steps": np.array([r.steps for r in recs], np.int64),
      "start_distance": np.array([r.start_distance for r in recs], np.float64),
      "final_distance": np.array([r.final_distance for r in recs], np.float64),
      "min_distance": np.array([r.min_distance for r in recs], np.float64),
      "target": np.array([r.target for r in recs], np.float64).reshape(-1, 3),
      "init_qpos": np.array([r.init_qpos for r in recs], np.float64).reshape(-1, NUM_JOINTS),
  }
