"""Markdown results tables: the headline table (one row per policy) and a per-seed breakdown."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

from mjx_octo.evaluation.stats import SuccessStats

HEADLINE_COLUMNS = ("policy", "params", "input", "training", "success ± 95% CI", "episodes",
                    "mean steps", "median steps")


def fmt_params(n: int | None) -> str:
  if n is None:
    return "—"
  if n >= 1e9:
    return f"{n / 1e9:.2f}B"
  if n >= 1e6:
    return f"{n / 1e6:.1f}M"
  if n >= 1e3:
    return f"{n / 1e3:.1f}K"
  return str(int(n))


def _fmt_steps(x: float | None) -> str:
  return "—" if x is None else f"{x:.1f}"


def fmt_success(s: SuccessStats | Mapping[str, Any]) -> str:
  """``"90.0% [59.6, 98.2]"``; the CI is Wilson 95%."""
  d = s.to_dict() if isinstance(s, SuccessStats) else s
  return f"{100 * d['rate']:.1f}% [{100 * d['ci_low']:.1f}, {100 * d['ci_high']:.1f}]"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
  cells = [[str(c) for c in header]] + [[str(c) for c in r] for r in rows]
  widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
  line = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |"
  sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
  return "\n".join([line(cells[0]), sep] + [line(r) for r in cells[1:]])


def headline_row(policy: str, pooled: SuccessStats | Mapping[str, Any],
                 info: Mapping[str, Any] | None = None) -> list[str]:
  d = pooled.to_dict() if isinstance(pooled, SuccessStats) else dict(pooled)
  info = dict(info or {})
  return [policy, fmt_params(info.get("params")), str(info.get("input") or "—"),
          str(info.get("training") or "—"), fmt_success(d), f"{d['successes']}/{d['episodes']}",
          _fmt_steps(d.get("mean_steps")), _fmt_steps(d.get("median_steps"))]


def headline_table(rows: Sequence[Mapping[str, Any]]) -> str:
  """Rows of ``{"policy", "pooled": stats, "info": {...}}`` (as in summary.json)."""
  return markdown_table(HEADLINE_COLUMNS,
                        [headline_row(r["policy"], r["pooled"], r.get("info")) for r in rows])


def per_seed_table(policy: str, per_seed: Sequence[Mapping[str, Any]],
                   pooled: SuccessStats | Mapping[str, Any] | None = None) -> str:
  """One row per seed (dicts from ``EpisodeResults.summary()``), then the pooled row."""
  rows = []
  for d in per_seed:
    rows.append([policy, d["seed"], fmt_success(d), f"{d['successes']}/{d['episodes']}",
                 _fmt_steps(d.get("mean_steps")), _fmt_steps(d.get("median_steps")),
                 f"{d.get('wall_s', 0.0):.1f}"])
  if pooled is not None:
    p = pooled.to_dict() if isinstance(pooled, SuccessStats) else pooled
    rows.append([policy, "pooled", fmt_success(p), f"{p['successes']}/{p['episodes']}",
                 _fmt_steps(p.get("mean_steps")), _fmt_steps(p.get("median_steps")), ""])
  return markdown_table(("policy", "seed", "success ± 95% CI", "episodes", "mean steps",
                         "median steps", "wall s"), rows)


def curve_table(points: Sequence[Mapping[str, Any]]) -> str:
  """Success against training step: ``{"step", "pooled", "loss"?, "val_loss"?}`` per
  checkpoint; the held-out loss column only when some point has one."""
  with_val = any(p.get("val_loss") is not None for p in points)

  def fmt(x):
    return "—" if x is None else f"{x:.4g}"

  rows = []
  for p in points:
    rows.append([p["step"], fmt_success(p["pooled"]),
                 f"{p['pooled']['successes']}/{p['pooled']['episodes']}", fmt(p.get("loss"))]
                + ([fmt(p.get("val_loss"))] if with_val else []))
  cols = ("checkpoint step", "success ± 95% CI", "episodes", "train loss")
  return markdown_table(cols + (("held-out loss",) if with_val else ()), rows)
