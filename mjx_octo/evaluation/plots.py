"""Eval plots as PNGs. Uses ``matplotlib.figure.Figure`` directly (Agg, no pyplot global state),
so it works headless and never fights another module's backend choice."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np


def _figure(w: float = 6.0, h: float = 4.0):
  from matplotlib.figure import Figure
  fig = Figure(figsize=(w, h), dpi=110, layout="constrained")
  return fig, fig.add_subplot(1, 1, 1)


def _save(fig, path: str | os.PathLike) -> Path:
  from mjx_octo.config import write_atomic
  return write_atomic(path, lambda tmp: fig.savefig(tmp, format="png"))


def steps_histogram(steps_by_policy: Mapping[str, np.ndarray], path: str | os.PathLike,
                    max_steps: int = 200) -> Path:
  """Histogram of steps to success, one outline per policy (successful episodes only)."""
  fig, ax = _figure()
  bins = np.linspace(0, max_steps, min(max_steps, 40) + 1)
  any_data = False
  for name, steps in steps_by_policy.items():
    steps = np.asarray(steps)
    if steps.size:
      any_data = True
      ax.hist(steps, bins=bins, histtype="step", linewidth=1.6,
              label=f"{name} (n={steps.size}, median {np.median(steps):.0f})")
  if not any_data:
    ax.text(0.5, 0.5, "no successful episodes", ha="center", va="center", transform=ax.transAxes)
  else:
    ax.legend(fontsize=8)
  ax.set_xlabel("control steps to success")
  ax.set_ylabel("episodes")
  ax.set_xlim(0, max_steps)
  ax.set_title("Steps to success")
  return _save(fig, path)


def distance_scatter(start: np.ndarray, final: np.ndarray, success: np.ndarray,
                     path: str | os.PathLike, success_dist: float = 0.05,
                     title: str = "Final vs start distance") -> Path:
  """Final against start distance per episode; failures far from the line show coverage gaps."""
  fig, ax = _figure(5.5, 4.5)
  start, final = np.asarray(start), np.asarray(final)
  success = np.asarray(success, bool)
  ax.scatter(start[success], final[success], s=10, c="tab:green", alpha=0.6,
             label=f"success ({success.sum()})")
  ax.scatter(start[~success], final[~success], s=14, c="tab:red", marker="x", alpha=0.8,
             label=f"failure ({(~success).sum()})")
  ax.axhline(success_dist, color="k", linestyle="--", linewidth=0.8, label=f"{success_dist:g} m")
  hi = max(float(start.max(initial=0.1)), float(final.max(initial=0.1))) * 1.05
  ax.plot([0, hi], [0, hi], color="0.6", linewidth=0.8, label="no progress")
  ax.set_xlim(0, hi)
  ax.set_ylim(0, hi)
  ax.set_xlabel("start distance (m)")
  ax.set_ylabel("final distance (m)")
  ax.set_title(title)
  ax.legend(fontsize=8, loc="upper left")
  return _save(fig, path)


def success_curve(points: Sequence[Mapping], path: str | os.PathLike,
                  title: str = "Success vs training step") -> Path:
  """Success (with Wilson 95% bars) per checkpoint; train (and held-out) loss on a twin axis."""
  pts = sorted(points, key=lambda p: p["step"])
  steps = np.array([p["step"] for p in pts], float)
  rate = np.array([p["pooled"]["rate"] for p in pts]) * 100
  lo = np.array([p["pooled"]["ci_low"] for p in pts]) * 100
  hi = np.array([p["pooled"]["ci_high"] for p in pts]) * 100
  fig, ax = _figure()
  ax.errorbar(steps, rate, yerr=[rate - lo, hi - rate], marker="o", capsize=3, color="tab:blue",
              label="eval success (95% CI)")
  ax.set_ylim(-2, 102)
  ax.set_xlabel("training step")
  ax.set_ylabel("success (%)", color="tab:blue")
  curves = [(key, label, color) for key, label, color in (
      ("loss", "train loss", "tab:orange"), ("val_loss", "held-out loss", "tab:green"))
      if any(p.get(key) is not None for p in pts)]
  if curves:
    ax2 = ax.twinx()
    for key, label, color in curves:
      ls, lv = zip(*[(p["step"], p[key]) for p in pts if p.get(key) is not None])
      ax2.plot(ls, lv, color=color, marker=".", label=label)
    ax2.set_ylabel(" / ".join(label for _, label, _ in curves))
    ax2.legend(loc="upper right", fontsize=8)
  ax.set_title(title)
  return _save(fig, path)


def recipe_runs(recipes: Sequence[Mapping], path: str | os.PathLike,
                title: str = "Success per training run, by recipe") -> Path:
  """Each recipe's runs as dots with their mean and ±1 sd between runs: how far one recipe's
  runs spread is what a single run's interval cannot show."""
  fig, ax = _figure(max(4.0, 1.6 * len(recipes) + 1.5), 4.0)
  for i, r in enumerate(recipes):
    rates = np.asarray(r["rates"], float) * 100
    offsets = np.linspace(-0.12, 0.12, rates.size) if rates.size > 1 else np.zeros(1)
    ax.scatter(i + offsets, rates, s=28, color="tab:blue", zorder=3,
               label="one training run" if i == 0 else None)
    mean = 100 * r["mean"]
    if r.get("sd") is not None:  # one run has no spread to draw
      ax.errorbar([i + 0.3], [mean], yerr=[[100 * r["sd"]], [100 * r["sd"]]], fmt="_",
                  markersize=16, capsize=4, color="black", label="mean ± sd between runs")
    ax.annotate(f"{mean:.1f}%", (i + 0.38, mean), fontsize=8, va="center")
  ax.set_xticks(range(len(recipes)))
  ax.set_xticklabels([f"{r['recipe']}\n({len(r['rates'])} run{'s' if len(r['rates']) > 1 else ''})"
                      for r in recipes], fontsize=8)
  ax.set_xlim(-0.5, len(recipes) - 0.2)
  ax.set_ylim(-2, 102)
  ax.set_ylabel("success on the shared episodes (%)")
  ax.grid(axis="y", alpha=0.3)
  handles, labels = ax.get_legend_handles_labels()
  unique = dict(zip(labels, handles))  # one entry per kind, however many recipes drew it
  ax.legend(unique.values(), unique.keys(), fontsize=8, loc="lower right")
  ax.set_title(title, fontsize=10)
  return _save(fig, path)
