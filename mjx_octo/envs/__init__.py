"""Envs stage: the Panda model, the FrankaReach brax env and its training wrappers.

Names resolve on first use (PEP 562), so the Panda model and its renderer
(``mjx_octo.envs.panda_model``, ``render/``) load with mujoco and jax: brax and mujoco-mjx are
imported only by what needs the env.
"""

from __future__ import annotations

import importlib
from typing import Any

_SOURCES = {
    **dict.fromkeys((
        "ACTION_SCALE", "INIT_NOISE", "MAX_STEPS", "MIN_START_DIST", "OBS_FINGERTIP", "OBS_QPOS",
        "OBS_QVEL", "OBS_SIZE", "OBS_SLICES", "OBS_TARGET", "SUCCESS_DIST", "TARGET_HIGH",
        "TARGET_LOW", "FrankaReach", "reward_fn"), "franka_reach"),
    **dict.fromkeys((
        "HOME_QPOS", "JOINT_LOWER", "JOINT_UPPER", "PANDA_XML", "PandaModelError",
        "load_mj_model", "pose_scene"), "panda_model"),
    **dict.fromkeys(("FreshAutoReset", "RepeatAction", "wrap_for_brax_training"), "wrappers"),
}

__all__ = list(_SOURCES)


def __getattr__(name: str) -> Any:
  source = _SOURCES.get(name)
  if source is None:
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
  value = getattr(importlib.import_module(f"{__name__}.{source}"), name)
  globals()[name] = value
  return value


def __dir__() -> list[str]:
  return sorted(set(globals()) | set(__all__))
