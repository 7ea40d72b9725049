"""bench/trace_summary.py on a small perfetto trace shaped like a GPU one."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import pytest
from bench_scripts import load_bench


def _meta(kind, pid, name, tid=None):
  return {"ph": "M", "pid": pid, "tid": tid, "name": kind, "args": {"name": name}}


def _x(pid, tid, ts, dur, name):
  return {"ph": "X", "pid": pid, "tid": tid, "ts": ts, "dur": dur, "name": name}


def write_trace(path: Path) -> Path:
  events = [_meta("process_name", 1, "/host:CPU"), _meta("thread_name", 1, "python", 10),
            _meta("process_name", 2, "/device:GPU:0"),
            _meta("thread_name", 2, "Stream #13(Compute)", 20),
            _meta("thread_name", 2, "Stream #14(MemcpyD2D)", 21),
            _x(1, 10, 0, 1000, "PjitFunction(step)"),  # host work: not device time
            _x(2, 20, 100, 200, "fusion.12"), _x(2, 20, 300, 100, "fusion_13"),
            _x(2, 20, 600, 300, "cutlass_gemm_bf16"),
            _x(2, 21, 650, 100, "memcpy")]  # overlaps the gemm: counted once in busy
  path.parent.mkdir(parents=True, exist_ok=True)
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": events}, f)
  return path


def test_busy_fraction_and_kernels_of_the_device_streams(tmp_path):
  ts = load_bench("trace_summary")
  write_trace(tmp_path / "plugins" / "profile" / "run" / "perfetto_trace.json.gz")
  s = ts.summarize(tmp_path)
  assert s["lanes"] == "gpu streams" and s["num_lanes"] == 2 and s["events"] == 4
  assert s["span_ms"] == pytest.approx(0.8)  # 100 .. 900 us
  assert s["busy_ms"] == pytest.approx(0.6)  # 300 + 300, the memcpy hidden under the gemm
  assert s["busy_fraction"] == pytest.approx(0.75)
  names = [k["name"] for k in s["kernels"]]
  assert names[0] in ("fusion", "cutlass_gemm_bf16") and set(names) == {
      "fusion", "cutlass_gemm_bf16", "memcpy"}
  fusion = next(k for k in s["kernels"] if k["name"] == "fusion")
  assert fusion["count"] == 2 and fusion["total_ms"] == pytest.approx(0.3)
  assert fusion["share"] == pytest.approx(300 / 700)
  assert "busy 0.60 of 0.80 ms (75%)" in ts.table(s)


def test_missing_or_empty_traces_name_the_path(tmp_path):
  ts = load_bench("trace_summary")
  with pytest.raises(FileNotFoundError, match=str(tmp_path)):
    ts.summarize(tmp_path)
  path = tmp_path / "t" / "perfetto_trace.json.gz"
  path.parent.mkdir()
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": [_meta("process_name", 1, "/host:CPU")]}, f)
  with pytest.raises(ValueError, match="no device events"):
    ts.summarize(path)


def test_group_name_drops_only_numeric_suffixes():
  ts = load_bench("trace_summary")
  assert ts.group_name("fusion.12") == ts.group_name("fusion_3") == "fusion"
  assert ts.group_name("loop_add_fusion.1.2") == "loop_add_fusion"
  assert ts.group_name("sm90_xmma_gemm_bf16bf16") == "sm90_xmma_gemm_bf16bf16"


def test_unnamed_streams_fall_back_to_kernel_lines_not_derived_ones(tmp_path):
  ts = load_bench("trace_summary")
  events = [_meta("process_name", 2, "/device:GPU:0"), _meta("thread_name", 2, "Compute", 20),
            _meta("thread_name", 2, "XLA Modules", 21), _meta("thread_name", 2, "XLA Ops", 22),
            _x(2, 21, 0, 1000, "jit_step"),  # the module spans the whole step
            _x(2, 22, 0, 400, "fusion.1"),
            _x(2, 20, 0, 400, "fusion.1"), _x(2, 20, 600, 200, "gemm")]
  path = tmp_path / "perfetto_trace.json.gz"
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": events}, f)
  s = ts.summarize(path)
  assert s["lanes"] == "gpu lines" and s["lane_names"] == ["Compute"]
  assert s["busy_fraction"] == pytest.approx(0.75)  # not 1.0, as the module line would give
  assert {k["name"] for k in s["kernels"]} == {"fusion", "gemm"}

  only_derived = [e for e in events if e.get("tid") != 20]
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": only_derived}, f)
  with pytest.raises(ValueError, match="no kernel lanes.*XLA Modules"):
    ts.summarize(path)
