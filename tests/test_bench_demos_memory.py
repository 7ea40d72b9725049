"""bench/bench_demos.py must leave GPU memory for its ``train.collect_demos`` child.

On an H200 the child died with CUDA_ERROR_OUT_OF_MEMORY because the parent's JAX client had
preallocated 75% of the card. The parent now allocates on demand; the child keeps the user's
setting. Checked in fresh interpreters, since the module sets the variable when imported,
through the environment that ``e2e_row`` really passes to its child.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
VAR = "XLA_PYTHON_CLIENT_PREALLOCATE"

_PROBE = f"""
import importlib.util, json, os, subprocess, sys, tempfile, types
from pathlib import Path
spec = importlib.util.spec_from_file_location("bench_demos", {str(REPO / "bench" / "bench_demos.py")!r})
mod = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = mod
spec.loader.exec_module(mod)
real_run, passed = subprocess.run, {{}}
def fake_run(cmd, **kw):  # record what e2e_row hands collect_demos, then fail it at once
  passed.update(cmd=cmd, env=kw.get("env"))
  return types.SimpleNamespace(returncode=1, stdout="", stderr="")
subprocess.run = fake_run
with tempfile.TemporaryDirectory() as work:
  try:
    mod.e2e_row(Path("teacher"), mod.BenchDemosConfig(e2e_episodes=1), False, Path(work))
  except SystemExit:
    pass
subprocess.run = real_run
child = real_run([sys.executable, "-c", "import os; print(os.environ.get({VAR!r}, 'unset'))"],
                 env=passed["env"], capture_output=True, text=True, check=True)
print(json.dumps({{"parent": os.environ.get({VAR!r}), "child": child.stdout.strip(),
                  "module": passed["cmd"][2]}}))
"""


@pytest.mark.parametrize("user_value, child_sees", [(None, "unset"), ("true", "true"),
                                                    ("false", "false")])
def test_parent_allocates_on_demand_child_keeps_user_setting(user_value: str | None,
                                                              child_sees: str) -> None:
  env = {k: v for k, v in os.environ.items() if k != VAR}
  if user_value is not None:
    env[VAR] = user_value
  proc = subprocess.run([sys.executable, "-c", _PROBE], env=env, cwd=REPO, capture_output=True,
                        text=True, timeout=120)
  assert proc.returncode == 0, proc.stderr
  seen = json.loads(proc.stdout.strip().splitlines()[-1])
  assert seen == {"parent": "false", "child": child_sees, "module": "train.collect_demos"}
