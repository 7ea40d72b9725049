"""Where a profiled step's device time goes, from a ``jax.profiler`` perfetto trace.

MFU alone cannot tell a launch-bound step (the GPU idles between small kernels) from a
compute-bound one. This reads ``perfetto_trace.json.gz`` (``jax.profiler.trace(...,
create_perfetto_trace=True)``) and reports the busy fraction of the device's kernel
streams and the kernels that take the most time, grouped by name. On a CPU-only host the
XLA worker threads stand in for the streams.

  python bench/trace_summary.py PROFILE_DIR
"""

from __future__ import annotations

import gzip
import json
import re
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any


def find_trace(profile_dir: str | Path) -> Path:
  traces = sorted(Path(profile_dir).rglob("perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
  if not traces:
    raise FileNotFoundError(f"{profile_dir}: no perfetto_trace.json.gz (was the trace made with "
                            "create_perfetto_trace=True?)")
  return traces[-1]


def read_events(trace: str | Path) -> tuple[Path, list[dict]]:
  """A trace's events, from the trace file or the newest one under a profile dir."""
  trace = Path(trace)
  path = find_trace(trace) if trace.is_dir() else trace
  with gzip.open(path, "rt") as f:
    doc = json.load(f)
  return path, doc["traceEvents"] if isinstance(doc, dict) else doc


def _names(events: list[dict]) -> tuple[dict, dict]:
  procs, threads = {}, {}
  for e in events:
    if e.get("ph") != "M":
      continue
    name = (e.get("args") or {}).get("name")
    if e.get("name") == "process_name":
      procs[e.get("pid")] = name or ""
    elif e.get("name") == "thread_name":
      threads[(e.get("pid"), e.get("tid"))] = name or ""
  return procs, threads


# Lines the profiler derives from the kernels (a module or op spans many of them): counting
# them as lanes would double the time and make every step look fully busy.
DERIVED_LINES = ("XLA Modules", "XLA Ops", "XLA TraceMe", "Framework", "Source code", "Steps",
                 "TensorFlow", "Launch Stats", "Memory")


def _kernel_lanes(procs: dict, threads: dict) -> tuple[str, set]:
  """The (pid, tid) lanes whose events are device work, and what they are."""
  gpu = {pid for pid, n in procs.items() if n.startswith("/device:GPU")}
  if gpu:
    lanes = {k for k, n in threads.items() if k[0] in gpu and n.startswith("Stream")}
    if lanes:
      return "gpu streams", lanes
    lanes = {k for k, n in threads.items() if k[0] in gpu and not n.startswith(DERIVED_LINES)}
    if not lanes:
      names = sorted(n for k, n in threads.items() if k[0] in gpu)
      raise ValueError(f"GPU trace with no kernel lanes (its lines: {', '.join(names)})")
    return "gpu lines", lanes
  return "cpu xla threads", {k for k, n in threads.items() if n.startswith("tf_XLA")}


def _busy_us(intervals: list[tuple[float, float]]) -> float:
  busy, end = 0.0, float("-inf")
  for s, e in sorted(intervals):
    if e <= end:
      continue
    busy += e - max(s, end)
    end = e
  return busy


def group_name(name: str) -> str:
  """Kernels that differ only by XLA's numeric suffix (fusion.12, fusion_13) group together."""
  return re.sub(r"([._]\d+)+$", "", name)


def summarize(trace: str | Path, top: int = 12) -> dict[str, Any]:
  path, events = read_events(trace)
  procs, threads = _names(events)
  what, lanes = _kernel_lanes(procs, threads)
  work = [e for e in events if e.get("ph") == "X" and (e.get("pid"), e.get("tid")) in lanes]
  if not work:
    raise ValueError(f"{path}: no device events in the trace (lanes: {what})")
  spans = [(float(e["ts"]), float(e["ts"]) + float(e.get("dur", 0.0))) for e in work]
  span_us = max(e for _, e in spans) - min(s for s, _ in spans)
  busy_us = _busy_us(spans)
  by_name: dict[str, list[float]] = defaultdict(lambda: [0.0, 0])
  for e in work:
    g = by_name[group_name(str(e.get("name", "?")))]
    g[0] += float(e.get("dur", 0.0))
    g[1] += 1
  total_us = sum(v[0] for v in by_name.values())
  kernels = [{"name": k, "total_ms": v[0] / 1e3, "count": int(v[1]),
              "share": v[0] / total_us if total_us else 0.0}
             for k, v in sorted(by_name.items(), key=lambda kv: -kv[1][0])[:top]]
  return {"trace": str(path), "lanes": what, "num_lanes": len(lanes),
          "lane_names": sorted(threads.get(k, "?") for k in lanes), "events": len(work),
          "span_ms": span_us / 1e3, "busy_ms": busy_us / 1e3,
          "busy_fraction": busy_us / span_us if span_us else 0.0, "kernels": kernels}


def table(summary: dict[str, Any]) -> str:
  rows = [f"{summary['lanes']}: busy {summary['busy_ms']:.2f} of {summary['span_ms']:.2f} ms "
          f"({summary['busy_fraction']:.0%}), {summary['events']} events",
          "| kernel (grouped) | total ms | count | share |", "|---|---|---|---|"]
  rows += [f"| {k['name'][:80]} | {k['total_ms']:.3f} | {k['count']} | {k['share']:.1%} |"
           for k in summary["kernels"]]
  return "\n".join(rows)


if __name__ == "__main__":
  if len(sys.argv) != 2:
    raise SystemExit("usage: python bench/trace_summary.py PROFILE_DIR_OR_TRACE")
  print(table(summarize(sys.argv[1])))
