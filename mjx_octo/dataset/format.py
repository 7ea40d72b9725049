"""The on-disk demo dataset format: names, version and array schema (docs/DATASET.md).

A dataset is a directory holding ``meta.json`` and one ``.npy`` file per array.
Every array has one row per recorded frame (all episodes concatenated), so each
can be memory-mapped with ``np.load(path, mmap_mode="r")`` and sliced by the
episode index in ``meta.json``. Bump ``FORMAT_VERSION`` whenever a reader of the
old version would misread a new dataset.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FORMAT_NAME = "mjx_octo.demos"
FORMAT_VERSION = 1
META_FILE = "meta.json"
CHECKSUM_BLOCK_BYTES = 64 * 2**20  # crc32 per 64 MiB block of each file, header included

ACTION_DEFINITION = (
    "joint-position delta in radians actually commanded at this frame: "
    "clip(qpos + ACTION_SCALE * clip(a, -1, 1), joint_lo, joint_hi) - qpos, "
    "with qpos the frame's joint positions and a the teacher's action (with "
    "provenance.action_noise > 0 the env executed a noisier command; the label stays a)")


class DatasetError(ValueError):
  """A dataset directory that is missing, incomplete, corrupt or inconsistent."""


@dataclass(frozen=True)
class ArraySpec:
  """One per-frame array: file ``<name>.npy`` of shape ``(num_frames, *shape)``."""
  name: str
  dtype: str
  shape: tuple[int, ...]
  doc: str
  finite: bool = False  # NaN / inf here is an error

  @property
  def file(self) -> str:
    return f"{self.name}.npy"


NQ, TARGET_DIM, OBS_DIM = 7, 3, 20

FRAME_ARRAYS: tuple[ArraySpec, ...] = (
    ArraySpec("qpos", "float32", (NQ,), "joint positions shown in the frame (before the action)",
              finite=True),
    ArraySpec("target", "float32", (TARGET_DIM,), "target (mocap) position shown in the frame",
              finite=True),
    ArraySpec("state", "float32", (OBS_DIM,), "env observation at the frame: qpos, qvel, "
              "fingertip, target", finite=True),
    ArraySpec("action", "float32", (NQ,), "action label, radians: " + ACTION_DEFINITION,
              finite=True),
    ArraySpec("teacher_action", "float32", (NQ,), "the teacher's raw action in env units "
              "(nominally [-1, 1])", finite=True),
    ArraySpec("distance", "float32", (), "fingertip-target distance at the frame (m)",
              finite=True),
    ArraySpec("success", "bool", (), "the env reported success after this frame's action "
              "(FrankaReach then ends the episode: true on the last frame of a success)"),
    ArraySpec("episode_id", "int32", (), "index of the frame's episode in this dataset"),
    ArraySpec("step", "int32", (), "control step of the frame within its episode"),
)

# Camera name -> (array name, default square size).
CAMERAS: dict[str, tuple[str, int]] = {"overhead": ("image_overhead", 256),
                                       "wrist": ("image_wrist", 128)}


def render_settings(meta: dict) -> dict:
  """The look (shadows, MSAA) a dataset's frames were rendered with, as BatchRenderer kwargs.

  A policy trained on these frames should be evaluated on frames rendered the same way;
  datasets without the record are taken to use the defaults (no shadows, the model's MSAA).
  """
  r = dict(meta.get("provenance", {}).get("renderer") or {})
  off = r.get("offsamples")
  return {"shadows": bool(r.get("shadows", False)), "offsamples": None if off is None else int(off)}


def camera_spec(camera: str, size: int) -> ArraySpec:
  array, _ = CAMERAS[camera]
  return ArraySpec(array, "uint8", (size, size, 3), f"{camera} camera RGB, {size}x{size}")


def frame_specs(camera_sizes: dict[str, int]) -> dict[str, ArraySpec]:
  """Every array a dataset with these camera sizes holds, by name."""
  specs = {s.name: s for s in FRAME_ARRAYS}
  for cam, size in camera_sizes.items():
    if cam not in CAMERAS:
      raise DatasetError(f"unknown camera {cam!r} (known: {', '.join(CAMERAS)})")
    spec = camera_spec(cam, size)
    specs[spec.name] = spec
  return specs


def check_episode_index(starts: np.ndarray, lengths: np.ndarray, num_frames: int,
                        where: str) -> None:
  """Episodes must tile ``[0, num_frames)`` in order, each at least one frame long."""
  starts, lengths = np.asarray(starts), np.asarray(lengths)
  if starts.shape != lengths.shape or starts.ndim != 1:
    raise DatasetError(f"{where}: episode starts {starts.shape} and lengths {lengths.shape} differ")
  if lengths.size and lengths.min() < 1:
    raise DatasetError(f"{where}: episode {int(np.argmin(lengths))} has length {lengths.min()}")
  expect = np.concatenate([[0], np.cumsum(lengths)[:-1]]) if lengths.size else lengths
  if not np.array_equal(starts, expect):
    bad = int(np.flatnonzero(starts != expect)[0])
    raise DatasetError(f"{where}: episode {bad} starts at {starts[bad]}, expected {expect[bad]} "
                       "(episodes must be contiguous and in order)")
  if int(lengths.sum()) != num_frames:
    raise DatasetError(f"{where}: episode lengths sum to {int(lengths.sum())}, but the arrays "
                       f"hold {num_frames} frames")
