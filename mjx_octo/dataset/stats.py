"""Per-dimension statistics of dataset arrays, stored in ``meta.json`` for normalisation.

Octo normalises actions with mean/std or maps the [p01, p99] range to [-1, 1];
both need the statistics of the training actions, computed once at write time.
"""

from __future__ import annotations

import numpy as np

STAT_KEYS = ("mean", "std", "min", "max", "p01", "p99")


def array_stats(x: np.ndarray) -> dict[str, list[float]]:
  """Per-column mean/std/min/max/p01/p99 of ``x`` (N, D) as JSON-ready lists."""
  x = np.asarray(x, np.float64)
  if x.ndim == 1:
    x = x[:, None]
  if x.shape[0] == 0:
    raise ValueError("array_stats: no rows (an empty dataset has no statistics)")
  p01, p99 = np.percentile(x, [1.0, 99.0], axis=0)
  stats = {"mean": x.mean(0), "std": x.std(0), "min": x.min(0), "max": x.max(0),
           "p01": p01, "p99": p99}
  return {k: [float(v) for v in stats[k]] for k in STAT_KEYS}


def stats_arrays(stats: dict[str, list[float]]) -> dict[str, np.ndarray]:
  """The stored lists back as float32 arrays (what a normaliser wants)."""
  missing = [k for k in STAT_KEYS if k not in stats]
  if missing:
    raise KeyError(f"statistics lack {', '.join(missing)}")
  return {k: np.asarray(stats[k], np.float32) for k in STAT_KEYS}
