"""Training windows sampled inside the jitted step, from data that lives on the device.

Every batch is a pure function of (seed, step): the step derives its sampling key
from the run's base key and the step number, draws current frames uniformly over
all frames of all episodes, and builds, for each:

* an observation window of ``window`` frames ending at the current one; frames
  before the episode start repeat its first frame, with ``timestep_pad_mask`` False;
* for every window timestep, the chunk of the next ``horizon`` actions; actions past
  the episode end repeat its last action, with ``action_pad_mask`` False.

When the images fit in accelerator memory they are put there once and gathered in
the step. Otherwise ``HostPrefetcher`` gathers the very same frames on the host (the
indices come from the same jitted sampler), ahead of time, in a thread: the batches,
and so the results, do not change.
"""

from __future__ import annotations

import dataclasses
import os
import queue
import threading
from typing import Any, Iterator, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_octo.finetune.parallel import put_replicated

NORM_EPS = 1e-8  # octo's: (a - mean) / (std + eps)

# --proprio: the leading columns of the dataset's ``state`` (the env observation: qpos(7),
# qvel(7), fingertip, target) that the model reads as its low-dim "proprio" input. Only robot
# state: the target's position stays something the model must see in the images.
PROPRIO_DIMS = {"none": 0, "qpos": 7, "qpos_qvel": 14}


@dataclasses.dataclass(frozen=True)
class DemoArrays:
  """The host-side view of a dataset that training reads (arrays may be memmaps)."""

  images: Mapping[str, np.ndarray]  # "image_primary" -> (F, H, W, 3) uint8, ...
  actions: np.ndarray  # (F, A) float32, radians (joint deltas)
  episode_starts: np.ndarray  # (E,) first frame of each episode
  episode_lengths: np.ndarray  # (E,) frames per episode
  action_stats: Mapping[str, np.ndarray]  # mean, std, min, max, p01, p99: (A,) each
  proprio: np.ndarray | None = None  # (F, P) float32 robot state (--proprio), None = images only
  proprio_stats: Mapping[str, np.ndarray] | None = None  # the same keys, (P,) each

  @property
  def proprio_dim(self) -> int:
    return 0 if self.proprio is None else int(self.proprio.shape[1])

  @property
  def num_frames(self) -> int:
    return int(self.actions.shape[0])

  @property
  def action_dim(self) -> int:
    return int(self.actions.shape[1])

  def image_shapes(self) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape[1:]) for k, v in self.images.items()}

  def image_bytes(self) -> int:
    return int(sum(v.size * v.dtype.itemsize for v in self.images.values()))


# Model camera ("image_<name>") -> dataset camera (mjx_octo.dataset.format.CAMERAS).
DATASET_CAMERA = {"primary": "overhead", "wrist": "wrist"}


def from_dataset(ds: Any, cameras: Sequence[str], proprio: str = "none") -> DemoArrays:
  """A loaded ``mjx_octo.dataset.Dataset`` as ``DemoArrays`` for the model's cameras (and,
  with ``proprio``, the leading ``PROPRIO_DIMS[proprio]`` columns of its ``state``)."""
  if proprio not in PROPRIO_DIMS:
    raise ValueError(f"--proprio {proprio!r}: expected one of {', '.join(PROPRIO_DIMS)}")
  images = {}
  for cam in cameras:
    name = DATASET_CAMERA.get(cam, cam)
    if name not in ds.cameras:
      raise ValueError(f"{ds.path}: --cameras wants {cam!r} (dataset camera {name!r}), but the "
                       f"dataset has cameras {sorted(ds.cameras)}")
    images[f"image_{cam}"] = ds.images(name)
  low, low_stats = None, None
  dims = PROPRIO_DIMS[proprio]
  if dims:
    state = ds["state"]
    if state.ndim != 2 or state.shape[1] < dims:
      raise ValueError(f"{ds.path}: --proprio {proprio} reads the first {dims} columns of "
                       f"state.npy, which is {tuple(state.shape)}")
    low = np.ascontiguousarray(state[:, :dims], np.float32)
    low_stats = {k: v[:dims] for k, v in ds.stats("state").items()}
  return DemoArrays(images=images, actions=ds["action"], episode_starts=ds.episode_starts,
                    episode_lengths=ds.episode_lengths, action_stats=ds.stats("action"),
                    proprio=low, proprio_stats=low_stats)


class FrameIndex(NamedTuple):
  """Episode bounds of every frame: small, always on the device."""

  frames: jax.Array  # (N,) int32 frames that belong to an episode (the sampling support)
  start: jax.Array  # (F,) int32 first frame of the frame's episode
  end: jax.Array  # (F,) int32 last frame of the frame's episode


class DeviceData(NamedTuple):
  """What the train step reads. ``images`` is empty in host-prefetch mode."""

  index: FrameIndex
  actions: jax.Array  # (F, A) float32, normalised
  images: dict[str, jax.Array]  # "image_primary" -> (F, H, W, 3) uint8
  proprio: jax.Array | None = None  # (F, P) float32, normalised; None = images only


class WindowIndex(NamedTuple):
  obs: jax.Array  # (B, W) frame of each window timestep
  timestep_pad_mask: jax.Array  # (B, W) False before the episode start
  act: jax.Array  # (B, W, H) frame of each chunk action
  action_pad_mask: jax.Array  # (B, W, H) False past the episode end


def frame_index(episode_starts: np.ndarray, episode_lengths: np.ndarray,
                num_frames: int) -> dict[str, np.ndarray]:
  """Per-frame episode bounds; errors name the offending episode."""
  starts = np.asarray(episode_starts, np.int64)
  lengths = np.asarray(episode_lengths, np.int64)
  if starts.shape != lengths.shape or starts.ndim != 1 or starts.size == 0:
    raise ValueError(f"episode index: starts {starts.shape} and lengths {lengths.shape} must be "
                     f"equal non-empty 1-D arrays")
  start = np.full(num_frames, -1, np.int64)
  end = np.full(num_frames, -1, np.int64)
  for e, (s, n) in enumerate(zip(starts, lengths)):
    if n < 1 or s < 0 or s + n > num_frames:
      raise ValueError(f"episode index: episode {e} (start {s}, length {n}) is empty or runs "
                       f"past the {num_frames} frames")
    if (start[s:s + n] >= 0).any():
      raise ValueError(f"episode index: episode {e} overlaps an earlier episode")
    start[s:s + n] = s
    end[s:s + n] = s + n - 1
  frames = np.flatnonzero(start >= 0)
  start = np.where(start >= 0, start, 0)
  end = np.where(end >= 0, end, 0)
  return {"frames": frames.astype(np.int32), "start": start.astype(np.int32),
          "end": end.astype(np.int32)}


def normalize_actions(actions: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
  return ((np.asarray(actions, np.float32) - mean) / (std + NORM_EPS)).astype(np.float32)


def proprio_norm(stats: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
  """(mean, std) the proprio input is normalised with, in training and at eval; a column
  that never moved in the demos (std ~ 0) is only centred, not blown up."""
  mean = np.asarray(stats["mean"], np.float32)
  std = np.asarray(stats["std"], np.float32)
  return mean, np.where(std > 1e-6, std, 1.0).astype(np.float32)


def normalized_proprio(arrays: DemoArrays, norm: tuple[np.ndarray, np.ndarray] | None,
                       where: str) -> np.ndarray | None:
  """``arrays.proprio`` normalised with ``norm`` (``proprio_norm``'s); None for images only."""
  if arrays.proprio is None:
    return None
  if norm is None:
    raise ValueError(f"{where}: the arrays carry proprio but no normalisation was given")
  return ((np.asarray(arrays.proprio, np.float32) - norm[0]) / norm[1]).astype(np.float32)


def sample_window_index(key: jax.Array, index: FrameIndex, batch_size: int, window: int,
                        horizon: int) -> WindowIndex:
  """Draw ``batch_size`` windows; a pure function of ``key`` (the same on any device count)."""
  j = jax.random.randint(key, (batch_size,), 0, index.frames.shape[0])
  return window_index_at(index, index.frames[j], window, horizon)


def window_index_at(index: FrameIndex, t: jax.Array, window: int, horizon: int) -> WindowIndex:
  """The windows whose current frames are ``t`` (B,): the sampler's, and the fixed val set's."""
  start, end = index.start[t], index.end[t]
  raw = t[:, None] + jnp.arange(1 - window, 1)[None]  # (B, W): t-W+1 .. t
  tpm = raw >= start[:, None]
  obs = jnp.maximum(raw, start[:, None])
  act_raw = obs[:, :, None] + jnp.arange(horizon)[None, None]  # (B, W, H)
  apm = act_raw <= end[:, None, None]
  act = jnp.minimum(act_raw, end[:, None, None])
  return WindowIndex(obs, tpm, act, apm)


def assemble_batch(data: DeviceData, wi: WindowIndex,
                   images: Mapping[str, jax.Array] | None = None) -> dict[str, Any]:
  """An octo batch: {"observation": {...}, "action": (B,W,H,A), "action_pad_mask": same}.

  ``images`` (already gathered, (B, W, H, W, 3)) replaces the on-device gather in
  host-prefetch mode.
  """
  if images is None:
    if not data.images:
      raise ValueError("assemble_batch: the data has no images on the device (host-prefetch "
                       "mode) and no gathered images were passed")
    images = {k: v[wi.obs] for k, v in data.images.items()}
  obs = dict(images)
  if data.proprio is not None:
    obs["proprio"] = data.proprio[wi.obs]  # (B, W, P): the window's frames, as the images
  obs["timestep_pad_mask"] = wi.timestep_pad_mask
  obs["pad_mask_dict"] = {k: jnp.ones(wi.obs.shape, bool) for k in obs
                          if k != "timestep_pad_mask"}
  actions = data.actions[wi.act]  # (B, W, H, A)
  apm = jnp.broadcast_to(wi.action_pad_mask[..., None], actions.shape)
  return {"observation": obs, "action": actions, "action_pad_mask": apm}


# ---------------------------------------------------------------- placement


def device_bytes_free(device: jax.Device) -> int | None:
  """Bytes the allocator can still hand out on ``device``; None where unknown (CPU)."""
  try:
    stats = device.memory_stats()
  except Exception:  # noqa: BLE001 - backends without memory stats
    stats = None
  if not stats or "bytes_limit" not in stats:
    return None
  return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))


def host_bytes_free() -> int:
  try:
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
  except (ValueError, OSError, AttributeError):
    return 0


def images_fit_on_device(nbytes: int, fraction: float) -> tuple[bool, str]:
  """Whether ``nbytes`` (replicated on every device) fits in ``fraction`` of free memory."""
  dev = jax.local_devices()[0]
  free = device_bytes_free(dev)
  where = f"{dev.platform} device memory"
  if free is None:  # CPU "device" memory is host memory
    free, where = host_bytes_free(), "host memory"
  ok = nbytes <= fraction * free
  return ok, (f"images {nbytes / 2**30:.2f} GiB {'fit' if ok else 'do not fit'} in "
              f"{fraction:.0%} of free {where} ({free / 2**30:.2f} GiB)")


def place_data(arrays: DemoArrays, mean: np.ndarray, std: np.ndarray,
               replicated: jax.sharding.Sharding, images_on_device: bool,
               proprio: tuple[np.ndarray, np.ndarray] | None = None) -> DeviceData:
  """The step's data on the device; ``proprio`` is the (mean, std) of ``proprio_norm``, needed
  when ``arrays`` carry proprio (small: always on the device, even in host-prefetch mode)."""
  idx = frame_index(arrays.episode_starts, arrays.episode_lengths, arrays.num_frames)
  index = FrameIndex(*(put_replicated(idx[k], replicated) for k in FrameIndex._fields))
  actions = put_replicated(normalize_actions(arrays.actions, mean, std), replicated)
  images = ({k: put_replicated(v, replicated) for k, v in arrays.images.items()}
            if images_on_device else {})
  low = normalized_proprio(arrays, proprio, "place_data")
  return DeviceData(index, actions, images,
                    None if low is None else put_replicated(low, replicated))


# ---------------------------------------------------------------- host prefetch


def gather_frames(arr: np.ndarray, frames: np.ndarray) -> np.ndarray:
  """``arr[frames]`` for any shape of ``frames``, read in sorted order (kinder to a memmap)."""
  flat = frames.reshape(-1)
  order = np.argsort(flat, kind="stable")
  got = np.empty((flat.size,) + arr.shape[1:], arr.dtype)
  got[order] = arr[flat[order]]
  return got.reshape(frames.shape + arr.shape[1:])


class HostPrefetcher:
  """Gathers the step's images on the host, ahead of the step, in a background thread.

  ``sample_fn(step) -> WindowIndex`` must be the step's own sampler, so the frames
  are exactly those the on-device path would gather. Yields, for each call of
  ``steps`` steps, {key: (steps, B, W, H, W, 3)} sharded over the batch axis.
  """

  def __init__(self, images: Mapping[str, np.ndarray], sample_fn, batch_sharding_fn,
               depth: int = 4):
    self._images = dict(images)
    self._sample_fn = sample_fn
    self._shard = batch_sharding_fn
    self._queue: queue.Queue = queue.Queue(maxsize=max(1, depth))
    self._plan: queue.Queue = queue.Queue()
    self._stop = threading.Event()
    self._thread = threading.Thread(target=self._run, name="host-prefetch", daemon=True)
    self._thread.start()

  def schedule(self, first_step: int, steps: int) -> None:
    """Ask for the images of steps [first_step, first_step + steps) as one item."""
    self._plan.put((first_step, steps))

  def _gather(self, first_step: int, steps: int) -> dict[str, jax.Array]:
    obs = [np.asarray(jax.device_get(self._sample_fn(s).obs)) for s in
           range(first_step, first_step + steps)]
    frames = np.stack(obs)  # (steps, B, W)
    return {k: self._shard(gather_frames(arr, frames)) for k, arr in self._images.items()}

  def _run(self) -> None:
    while not self._stop.is_set():
      try:
        item = self._plan.get(timeout=0.1)
      except queue.Empty:
        continue
      try:
        result: Any = self._gather(*item)
      except Exception as e:  # noqa: BLE001 - handed to the consumer
        result = e
      while not self._stop.is_set():
        try:
          self._queue.put(result, timeout=0.1)
          break
        except queue.Full:
          continue

  def get(self) -> dict[str, jax.Array]:
    item = self._queue.get()
    if isinstance(item, Exception):
      raise RuntimeError(f"host prefetch failed: {item}") from item
    return item

  def close(self) -> None:
    self._stop.set()
    self._thread.join(timeout=5)


def iter_steps(start: int, stop: int, steps_per_call: int,
               boundaries: Sequence[int]) -> Iterator[tuple[int, int]]:
  """(first_step, n) chunks covering [start, stop), never crossing a multiple of a boundary."""
  step = start
  while step < stop:
    nxt = stop
    for b in boundaries:
      if b > 0:
        nxt = min(nxt, (step // b + 1) * b)
    n = min(steps_per_call, nxt - step)
    yield step, n
    step += n
