"""Envs stage: the Panda model, the FrankaReach brax env and its training wrappers."""

from mjx_octo.envs.franka_reach import (
    ACTION_SCALE,
    INIT_NOISE,
    MAX_STEPS,
    MIN_START_DIST,
    OBS_FINGERTIP,
    OBS_QPOS,
    OBS_QVEL,
    OBS_SIZE,
    OBS_SLICES,
    OBS_TARGET,
    SUCCESS_DIST,
    TARGET_HIGH,
    TARGET_LOW,
    FrankaReach,
    reward_fn,
)
from mjx_octo.envs.panda_model import (
    HOME_QPOS,
    JOINT_LOWER,
    JOINT_UPPER,
    PANDA_XML,
    PandaModelError,
    load_mj_model,
    pose_scene,
)
from mjx_octo.envs.wrappers import FreshAutoReset, RepeatAction, wrap_for_brax_training

__all__ = [
    "ACTION_SCALE", "INIT_NOISE", "MAX_STEPS", "MIN_START_DIST", "OBS_FINGERTIP", "OBS_QPOS",
    "OBS_QVEL", "OBS_SIZE", "OBS_SLICES", "OBS_TARGET", "SUCCESS_DIST", "TARGET_HIGH",
    "TARGET_LOW", "FrankaReach", "reward_fn", "HOME_QPOS", "JOINT_LOWER", "JOINT_UPPER",
    "PANDA_XML", "PandaModelError", "load_mj_model", "pose_scene", "FreshAutoReset", "RepeatAction",
    "wrap_for_brax_training",
]
