"""Contact sheet: start / middle / end frames of a few episodes, both cameras, in one PNG.

Frames are shown at their stored resolution (no scaling), so the sheet shows
exactly what the policy sees.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mjx_octo.dataset.reader import Dataset

PAD, LABEL_H = 6, 16
BG = (255, 255, 255)


def _pick_episodes(ds: Dataset, num: int, seed: int) -> np.ndarray:
  n = ds.num_episodes
  if n <= num:
    return np.arange(n)
  return np.sort(np.random.default_rng(seed).choice(n, size=num, replace=False))


def make_contact_sheet(ds: Dataset, path: str | os.PathLike, num_episodes: int = 4,
                       seed: int = 0) -> Path:
  """Write a PNG grid: one row per episode, columns start/middle/end, overhead above wrist."""
  from PIL import Image, ImageDraw

  cams = list(ds.cameras)
  sizes = [ds.cameras[c] for c in cams]
  cell_w = max(sizes)
  cell_h = LABEL_H + sum(sizes) + PAD * (len(sizes) - 1)
  rows = _pick_episodes(ds, num_episodes, seed)
  if rows.size == 0:
    raise ValueError(f"{ds.path}: no episodes for a contact sheet")
  cols = ("start", "middle", "end")
  sheet = Image.new("RGB", (PAD + len(cols) * (cell_w + PAD), LABEL_H + PAD + rows.size * (cell_h + PAD)), BG)
  draw = ImageDraw.Draw(sheet)
  draw.text((PAD, 2), f"{ds.path.name}: {ds.num_episodes} episodes, {ds.num_frames} frames; "
                      f"per cell: {' above '.join(f'{c} {s}x{s}' for c, s in zip(cams, sizes))}",
            fill=(0, 0, 0))
  starts, lengths = ds.episode_starts, ds.episode_lengths
  dist = ds["distance"]
  for r, ep in enumerate(rows):
    s, n = int(starts[ep]), int(lengths[ep])
    for c, t in enumerate((0, (n - 1) // 2, n - 1)):
      x0, y0 = PAD + c * (cell_w + PAD), LABEL_H + PAD + r * (cell_h + PAD)
      draw.text((x0, y0 + 2), f"ep {ep} {cols[c]} t={t} d={float(dist[s + t]):.3f}m", fill=(0, 0, 0))
      y = y0 + LABEL_H
      for cam, size in zip(cams, sizes):
        img = np.asarray(ds.images(cam)[s + t])
        sheet.paste(Image.fromarray(img), (x0 + (cell_w - size) // 2, y))
        y += size + PAD
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  sheet.save(path)
  return path
