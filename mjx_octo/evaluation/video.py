"""Episode videos: overhead and wrist cameras side by side over a caption strip.

Frames are re-rendered from the runner's recorded joint trajectory (the renderer is
deterministic, so they equal what an image policy saw), which lets any policy, state-only
included, get a video of chosen episodes: successes and failures both. MP4 (H.264 through
imageio-ffmpeg) by default; GIF when ffmpeg is unavailable.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

CAPTION_H = 32  # keeps 256 + 32 = 288 a multiple of 16 for H.264


def select_episodes(results: Sequence[Any], k: int) -> list[tuple[int, int]]:
  """Up to ``k`` (result index, env index) pairs: half failures (if any), the rest successes."""
  succ, fail = [], []
  for ri, r in enumerate(results):
    for ei in range(r.num_envs):
      (succ if r.success[ei] else fail).append((ri, ei))
  n_fail = min(len(fail), max(k // 2, k - len(succ)))
  pick = fail[:n_fail] + succ[: k - n_fail]
  return sorted(pick)


def _upsample(img: np.ndarray, size: int) -> np.ndarray:
  f = size // img.shape[0]
  return img if f <= 1 else np.repeat(np.repeat(img, f, axis=0), f, axis=1)


def _caption(text: str, width: int, color: tuple[int, int, int]) -> np.ndarray:
  strip = np.full((CAPTION_H, width, 3), 24, np.uint8)
  try:
    from PIL import Image, ImageDraw, ImageFont
  except ImportError:  # no Pillow: a coloured strip still tells success from failure
    strip[:, :8] = color
    return strip
  im = Image.fromarray(strip)
  draw = ImageDraw.Draw(im)
  try:
    font = ImageFont.load_default(size=14)
  except TypeError:  # Pillow < 10.1
    font = ImageFont.load_default()
  draw.rectangle([0, 0, 7, CAPTION_H], fill=color)
  draw.text((14, 8), text, fill=(235, 235, 235), font=font)
  return np.asarray(im)


def compose_frame(overhead: np.ndarray, wrist: np.ndarray, caption: str,
                  color: tuple[int, int, int] = (128, 128, 128)) -> np.ndarray:
  """(H, W, 3) uint8: overhead | wrist (scaled to the overhead's height), caption below."""
  h = overhead.shape[0]
  top = np.concatenate([overhead, _upsample(wrist, h)], axis=1)
  return np.concatenate([top, _caption(caption, top.shape[1], color)], axis=0)


def episode_frames(result: Any, env: int, renderer: Any, hold: int = 10) -> list[np.ndarray]:
  """Composited frames of episode ``env`` of ``result`` (an ``EpisodeResults``)."""
  if result.qpos_traj is None:
    raise ValueError("episode_frames: results were run with keep_trajectory=False")
  n = int(result.steps[env])
  qpos = result.qpos_traj[: n + 1, env]
  target = np.repeat(result.target[env][None], n + 1, axis=0)
  overhead, wrist = renderer.render(qpos, target)
  ok = bool(result.success[env])
  color = (60, 190, 75) if ok else (215, 60, 50)
  dist = getattr(result, "dist_traj", None)
  frames = []
  for t in range(n + 1):
    d = f" d={dist[t, env]:.3f}m" if dist is not None else ""
    cap = (f"{result.policy} seed {result.seed} ep {env}  step {t}/{n}{d}  "
           f"{'SUCCESS' if ok else 'FAIL'}")
    frames.append(compose_frame(overhead[t], wrist[t], cap, color))
  frames += [frames[-1]] * hold  # pause on the outcome
  return frames


def write_video(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: int = 20) -> Path:
  """Write MP4 (libx264); on any ffmpeg failure write a GIF beside it. Returns the file written."""
  import imageio.v2 as imageio

  from mjx_octo.config import write_atomic

  frames = list(frames)
  if not frames:
    raise ValueError(f"write_video({path}): no frames")
  path = Path(path)

  def write_mp4(tmp: Path) -> None:
    with warnings.catch_warnings():  # ffmpeg is started with fork+exec: JAX's warning is moot
      warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
      with imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                              quality=7, pixelformat="yuv420p", macro_block_size=16) as w:
        for f in frames:
          w.append_data(f)

  if path.suffix.lower() == ".mp4":
    try:
      return write_atomic(path, write_mp4)
    except Exception as e:  # noqa: BLE001 - ffmpeg missing or broken: fall back to GIF
      print(f"[video] MP4 failed ({type(e).__name__}: {e}); writing GIF instead")
      path = path.with_suffix(".gif")
  return write_atomic(path, lambda tmp: imageio.mimsave(tmp, [f[::2, ::2] for f in frames],
                                                        format="GIF", duration=1000 / fps, loop=0))


def write_episodes_video(path: str | os.PathLike, results: Sequence[Any], renderer: Any,
                         k: int = 4, fps: int = 20) -> tuple[Path, list[tuple[int, int]]]:
  """One video of ``k`` chosen episodes (successes and failures), played one after another."""
  picks = select_episodes(results, k)
  frames: list[np.ndarray] = []
  for ri, ei in picks:
    frames += episode_frames(results[ri], ei, renderer)
  return write_video(path, frames, fps), picks
