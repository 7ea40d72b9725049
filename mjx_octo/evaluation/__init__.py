"""Closed-loop evaluation: the runner, policies and their registry, statistics, outputs.

Names resolve lazily so ``import mjx_octo.evaluation`` stays cheap (no matplotlib, no env).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "run_closed_loop": "closed_loop", "run_seeds": "closed_loop", "EpisodeResults": "closed_loop",
    "ClosedLoopRunner": "closed_loop",
    "Policy": "policies", "RandomPolicy": "policies", "TeacherPolicy": "policies",
    "build_policy": "policies", "register_policy_loader": "policies",
    "register_checkpoint_lister": "policies",
    "wilson_interval": "stats", "success_stats": "stats", "pooled_stats": "stats",
    "SuccessStats": "stats",
    "EpisodeRecord": "episodes",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
  mod = _EXPORTS.get(name)
  if mod is None:
    raise AttributeError(f"module 'mjx_octo.evaluation' has no attribute {name!r}")
  return getattr(importlib.import_module(f"mjx_octo.evaluation.{mod}"), name)
