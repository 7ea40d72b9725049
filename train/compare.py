"""Evals on identical episodes, compared pair by pair: ``python -m train.compare A B``.

A and B are eval dirs of ``train.eval`` (or their ``episodes.csv``). Since the same seed gives
every policy the same targets and start states, each episode is a matched pair: the table counts
where both, only A, only B or neither succeeded, and the exact McNemar test on the discordant
pairs says whether the gap is more than episode-to-episode luck. That is far more sensitive than
comparing two Wilson intervals. ``--distance-bins 0.2`` splits the counts by start distance
and ``--height-bins 0.7`` by the target's height (metres), to show where one policy gains.
Three or more evals (``A B C ...``, e.g. one recipe's training seeds) get Cochran's Q instead,
McNemar's test for k runs: do they succeed equally often on the episodes all of them hold?
Those p-values test checkpoints. To test recipes, give each eval its recipe with ``--recipes``
(``A1 A2 A3 B1 B2 B3 --recipes 300 300 300 1000 1000 1000``): the training runs become the
sample, and each later recipe's mean rate is set against the first's by Welch's t-test.
See docs/EVAL.md.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import tyro

from mjx_octo.config import cli, write_json, write_text_atomic
from mjx_octo.evaluation.stats import fmt_p, p_equals

POSITION_TOL = 1e-5  # metres / radians: CSV floats of one episode, written by two runs


@dataclasses.dataclass
class CompareConfig:
  """Paired comparison of evals on the same episodes (python -m train.compare A B [C ...])."""
  evals: tyro.conf.Positional[tuple[str, ...]] = ()  # two or more eval dirs (or episodes.csv files)
  names: tuple[str, ...] = ()  # one label per eval; default: each file's policy name
  # one recipe label per eval: evals sharing one are training runs of one recipe (two or more
  # each), and each later recipe is tested against the first on its runs' rates
  recipes: tuple[str, ...] = ()
  distance_bins: tuple[float, ...] = ()  # start-distance edges (m) for per-bin rows, e.g. 0.2
  height_bins: tuple[float, ...] = ()  # target-height (z) edges (m) for per-bin rows, e.g. 0.7
  # compare on the episodes both hold (seeds 0-2 of a 0-3 sweep); off: any unmatched one is an error
  common_only: bool = False
  out: str | None = None  # write compare.json and compare.md here; None: print only


# Two evals' p counts their episodes only. At 1000 demos three training seeds of one recipe gave
# 41.4%, 62.2% and 73.4% (docs/RESULTS.md), so one run a side says little about the recipes.
CHECKPOINTS_NOT_RECIPES = (
    "The p counts eval episodes only: it tests these two checkpoints, not their recipes, whose "
    "runs can differ by more with the training seed alone; to compare recipes, train each with "
    "several seeds and set their means against their spread (a findings group, or "
    "--recipes).")

# Welch's p below treats the runs as the sample; say so beside it, since with three runs a side
# only gaps of several between-run sds can show.
RUNS_ARE_THE_SAMPLE = (
    "Recipes are compared on their runs' rates (Welch's t-test, the training runs as the "
    "sample): with few runs a side the interval is wide, and only a gap of several sds between "
    "runs can show.")
# A lone run has no spread of its own: it is tested as a new run of the other recipe.
LONE_RUN_NOTE = (
    "A recipe of one run is tested as a new run of the other (t prediction interval): a small "
    "p rejects \"the same recipe\", but the interval for the gap assumes both recipes spread "
    "alike, which only repeats of the lone run can show.")


def recipe_groups(num_evals: int, recipes: Sequence[str], where: str) -> dict[str, list[int]]:
  """Eval indices per recipe label, in order of first appearance. Each later recipe is set
  against the first, so of each such pair one needs two or more runs, to show a spread."""
  if len(recipes) != num_evals:
    raise SystemExit(f"{where}: --recipes takes one recipe label per eval ({num_evals}; got "
                     f"{len(recipes)})")
  groups: dict[str, list[int]] = {}
  for i, label in enumerate(recipes):
    groups.setdefault(label, []).append(i)
  if len(groups) < 2:
    raise SystemExit(f"{where}: --recipes names one recipe ({recipes[0]!r}); give two or more, "
                     "each with its training runs")
  labels = list(groups)
  if len(groups[labels[0]]) < 2:
    lone = [label for label in labels[1:] if len(groups[label]) < 2]
    if lone:
      raise SystemExit(f"{where}: --recipes: recipes {labels[0]!r} and {lone[0]!r} have one run "
                       "each; of two recipes set against each other one needs two or more "
                       "training runs to show a spread")
  return groups


def recipe_comparison(names: Sequence[str], groups: dict[str, list[int]],
                      rates: np.ndarray) -> tuple[list[dict[str, Any]], str, str]:
  """Each recipe's runs, mean and sd, and each later recipe's gap to the first (Welch, or a lone
  run's t prediction test): the rows, a markdown table and one sentence per later recipe."""
  from mjx_octo.evaluation.stats import LONE_RUN, WELCH, recipe_gap
  from mjx_octo.evaluation.tables import markdown_table

  labels = list(groups)
  first = rates[groups[labels[0]]]
  rows, lines, used = [], [], set()
  for label in labels:
    r = rates[groups[label]]
    row = {"recipe": label, "runs": [names[i] for i in groups[label]], "rates": r.tolist(),
           "mean": float(r.mean()), "sd": float(np.std(r, ddof=1)) if r.size > 1 else None,
           "vs_first": None}
    if label != labels[0]:
      gap = recipe_gap(first, r)
      row["vs_first"] = {"against": labels[0], **gap.to_dict()}
      head = f"{label!r} against {labels[0]!r}: {100 * gap.diff:+.1f} points"
      if not gap.tested:
        lines.append(f"{head}, not tested (each recipe's runs score alike: no spread to test "
                     "against)")
        rows.append(row)
        continue
      used.add(gap.test)
      if gap.test == LONE_RUN:
        lone_label, other = (label, labels[0]) if r.size == 1 else (labels[0], label)
        told = (f"the one run of {lone_label!r} is no run of {other!r}, so the recipes differ"
                if gap.p_value < 0.05 else
                f"the one run of {lone_label!r} could be a run of {other!r}: not told apart")
        lines.append(f"{head}, 95% CI [{100 * gap.ci_low:+.1f}, {100 * gap.ci_high:+.1f}] if both "
                     f"spread alike (t = {gap.t:.2f} on {gap.df:.0f} df, "
                     f"{p_equals(gap.p_value, alpha=0.05)}): {told}")
      else:
        told = "differ" if gap.p_value < 0.05 else "are not told apart"
        lines.append(f"{head}, 95% CI [{100 * gap.ci_low:+.1f}, {100 * gap.ci_high:+.1f}] (Welch "
                     f"t = {gap.t:.2f} on {gap.df:.1f} df, {p_equals(gap.p_value, alpha=0.05)}): "
                     f"the recipes {told}")
    rows.append(row)

  def gap_cells(v: dict[str, Any] | None) -> list[str]:
    if v is None:
      return ["—", "—"]
    if v["p_value"] is None:
      return [f"{100 * v['diff']:+.1f} (not tested)", "—"]
    return [f"{100 * v['diff']:+.1f} [{100 * v['ci_low']:+.1f}, {100 * v['ci_high']:+.1f}]",
            fmt_p(v["p_value"]) + (" (one run)" if v["test"] == LONE_RUN else "")]

  table = markdown_table(
      ["recipe", "runs", "each run", "mean", "sd between runs", f"vs {labels[0]}: points [95% CI]",
       "p"],
      [[r["recipe"], str(len(r["runs"])), ", ".join(f"{100 * v:.1f}%" for v in r["rates"]),
        f"{100 * r['mean']:.1f}%", "—" if r["sd"] is None else f"{100 * r['sd']:.1f}",
        *gap_cells(r["vs_first"])] for r in rows])
  notes = [RUNS_ARE_THE_SAMPLE] if WELCH in used else []
  notes += [LONE_RUN_NOTE] if LONE_RUN in used else []
  return rows, table, " ".join(["; ".join(lines) + ".", *notes])


def episodes_path(arg: str) -> Path:
  path = Path(arg)
  if path.is_dir():
    path = path / "episodes.csv"
  if not path.exists():
    raise SystemExit(f"train.compare: {arg}: no episodes.csv there (train.eval writes one)")
  return path


def load(arg: str) -> tuple[Path, dict[str, np.ndarray], str]:
  from mjx_octo.evaluation import episodes as ep_io

  path = episodes_path(arg)
  try:
    recs = ep_io.read_csv(path)
  except ep_io.EpisodeSchemaError as e:
    raise SystemExit(f"train.compare: {e}") from None
  if not recs:
    raise SystemExit(f"train.compare: {path}: no episodes")
  names = sorted({r.policy for r in recs})
  return path, ep_io.records_to_arrays(recs), names[0] if len(names) == 1 else ",".join(names)


def pair(a: dict[str, np.ndarray], b: dict[str, np.ndarray], where_a: Path,
         where_b: Path, common_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
  """Index arrays putting A's and B's episodes in one (seed, episode) order; refuses episodes
  that differ in target or start state, since then the pairs would not be matched."""
  keys_a = list(zip(a["seed"].tolist(), a["episode"].tolist()))
  keys_b = list(zip(b["seed"].tolist(), b["episode"].tolist()))
  for keys, where in ((keys_a, where_a), (keys_b, where_b)):
    if len(set(keys)) != len(keys):
      seen: set = set()
      seed, ep = next(k for k in keys if k in seen or seen.add(k))
      raise SystemExit(
          f"train.compare: {where}: seed {seed} episode {ep} appears more than once; a "
          f"--training-curve eval holds one row per checkpoint: compare one checkpoint's eval")
  index_b = {k: i for i, k in enumerate(keys_b)}
  missing = sorted(set(keys_a) ^ set(keys_b))
  if common_only:
    common = set(keys_a) & set(keys_b)
    if not common:
      raise SystemExit(f"train.compare: {where_a} and {where_b} share no (seed, episode)")
    keys_a = [k if k in common else None for k in keys_a]
    missing = []
  if missing:
    seed, ep = missing[0]
    side = where_b if (seed, ep) in set(keys_a) else where_a
    raise SystemExit(
        f"train.compare: {len(missing)} episode(s) are in one file only, e.g. seed {seed} "
        f"episode {ep} is missing from {side}; evaluate both with the same --seeds and "
        f"--num-envs")
  kept = [i for i, k in enumerate(keys_a) if k is not None]
  ia = np.array(sorted(kept, key=lambda i: keys_a[i]), dtype=np.int64)
  ib = np.array([index_b[keys_a[i]] for i in ia], dtype=np.int64)
  for field in ("target", "init_qpos"):
    bad = np.abs(a[field][ia] - b[field][ib]).max(axis=1) > POSITION_TOL
    if bad.any():
      i = int(ia[np.argmax(bad)])
      raise SystemExit(
          f"train.compare: not the same episodes: seed {keys_a[i][0]} episode {keys_a[i][1]} has "
          f"another {field} in {where_a} than in {where_b} ({int(bad.sum())} episodes differ); "
          f"were they made with other env settings?")
  return ia, ib


def bin_labels(values: np.ndarray, edges: Sequence[float],
               what: str = "start") -> list[tuple[str, np.ndarray]]:
  """Half-open bins of ``values`` between sorted, deduplicated ``edges``, labelled by ``what``."""
  edges = sorted({float(e) for e in edges})
  if not edges:
    return []
  bounds = [-np.inf, *edges, np.inf]
  out = []
  for lo, hi in zip(bounds[:-1], bounds[1:]):
    label = (f"{what} < {hi:g} m" if lo == -np.inf else f"{what} >= {lo:g} m" if hi == np.inf
             else f"{lo:g} <= {what} < {hi:g} m")
    out.append((label, (values >= lo) & (values < hi)))
  return out


def _row(label: str, counts: Any) -> list[str]:
  n = counts.episodes
  rate_a = (counts.both + counts.only_a) / n if n else 0.0
  rate_b = (counts.both + counts.only_b) / n if n else 0.0
  return [label, str(n), f"{100 * rate_a:.1f}%", f"{100 * rate_b:.1f}%", str(counts.both),
          str(counts.only_a), str(counts.only_b), str(counts.neither), fmt_p(counts.p_value)]


def _episode_groups(a: dict[str, np.ndarray], ia: np.ndarray,
                    cfg: CompareConfig) -> list[tuple[str, np.ndarray]]:
  """All compared episodes, then per seed (when several), start-distance and height bins."""
  seeds = a["seed"][ia]
  groups = [("all", np.ones(ia.size, bool))]
  groups += [(f"seed {s}", seeds == s) for s in sorted(set(seeds.tolist()))] if len(
      set(seeds.tolist())) > 1 else []
  groups += bin_labels(a["start_distance"][ia], cfg.distance_bins)
  groups += bin_labels(a["target"][ia, 2], cfg.height_bins, "target z")
  return groups


def _write(out: Path, doc: dict[str, Any], md: list[str]) -> None:
  write_json(out / "compare.json", doc)
  write_text_atomic(out / "compare.md", "\n".join(md))
  print(f"[compare] wrote {out}/compare.json, compare.md")


def run(cfg: CompareConfig) -> dict[str, Any]:
  from mjx_octo.evaluation.stats import paired_counts
  from mjx_octo.evaluation.tables import markdown_table

  if len(cfg.evals) < 2:
    raise SystemExit(f"train.compare: give two or more evals, A B [C ...] (got {len(cfg.evals)})")
  if cfg.names and len(cfg.names) != len(cfg.evals):
    raise SystemExit(f"train.compare: --names takes one label per eval ({len(cfg.evals)}; got "
                     f"{len(cfg.names)})")
  groups = recipe_groups(len(cfg.evals), cfg.recipes, "train.compare") if cfg.recipes else None
  for flag, edges in (("--distance-bins", cfg.distance_bins), ("--height-bins", cfg.height_bins)):
    if not all(math.isfinite(e) and e > 0 for e in edges):
      raise SystemExit(f"train.compare: {flag} must be > 0 m (got {edges})")
  if len(cfg.evals) > 2:
    return run_many(cfg, groups)
  (pa, a, name_a), (pb, b, name_b) = load(cfg.evals[0]), load(cfg.evals[1])
  name_a, name_b = cfg.names or (name_a, name_b)
  ia, ib = pair(a, b, pa, pb, cfg.common_only)
  coverage = (f"compared on the {ia.size} episodes both hold (A has {a['seed'].size}, B "
              f"{b['seed'].size})" if ia.size < max(a["seed"].size, b["seed"].size) else "")
  sa, sb = a["success"][ia], b["success"][ib]
  rows = [(label, paired_counts(sa[m], sb[m])) for label, m in _episode_groups(a, ia, cfg)]
  header = ["episodes", "n", f"A: {name_a}", f"B: {name_b}", "both", "only A", "only B",
            "neither", "McNemar p"]
  table = markdown_table(header, [_row(label, c) for label, c in rows])
  total = rows[0][1]
  p_text = p_equals(total.p_value, alpha=0.05)
  verdict = (f"A and B differ ({p_text}): {total.only_a} episodes "
             f"succeed only with A, {total.only_b} only with B" if total.p_value < 0.05 else
             f"not told apart ({p_text}): {total.only_a} episodes succeed only "
             f"with A, {total.only_b} only with B")
  if coverage:
    verdict += f"; {coverage}"
  doc = {"a": {"name": name_a, "episodes": str(pa)}, "b": {"name": name_b, "episodes": str(pb)},
         "rows": [{"group": label, **c.to_dict()} for label, c in rows], "table": table,
         "verdict": verdict, "scope": CHECKPOINTS_NOT_RECIPES,
         "distance_bins": list(cfg.distance_bins),
         "height_bins": list(cfg.height_bins),
         "common_only": cfg.common_only, "episodes_a": int(a["seed"].size),
         "episodes_b": int(b["seed"].size), "episodes_compared": int(ia.size)}
  if cfg.out:
    _write(Path(cfg.out), doc, [f"# {name_a} (A) against {name_b} (B), paired by episode", "",
                                f"A: `{pa}`  ", f"B: `{pb}`", "", table, "", verdict + ".", "",
                                CHECKPOINTS_NOT_RECIPES, ""])
  print(f"A = {name_a} ({pa})\nB = {name_b} ({pb})\n\n{table}\n\n{verdict}\n"
        f"{CHECKPOINTS_NOT_RECIPES}", flush=True)
  return doc


def shared_successes(loaded: Sequence[tuple[Path, dict[str, np.ndarray], str]],
                     common_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
  """The first eval's indices of the episodes every eval holds, in (seed, episode) order, and
  the (episodes, evals) success matrix over them; ``pair`` refuses mismatched episodes."""
  p0, a0, _ = loaded[0]
  keep = np.ones(a0["seed"].size, bool)
  index = []
  for pj, aj, _ in loaded[1:]:
    ia, ib = pair(a0, aj, p0, pj, common_only)
    at = np.full(a0["seed"].size, -1, np.int64)
    at[ia] = ib
    index.append(at)
    keep &= at >= 0
  order = pair(a0, a0, p0, p0)[0]
  ia = order[keep[order]]
  x = np.stack([a0["success"][ia]] + [aj["success"][at[ia]]
                                      for (_, aj, _), at in zip(loaded[1:], index)], axis=1)
  return ia, x


def run_many(cfg: CompareConfig, groups: dict[str, list[int]] | None = None) -> dict[str, Any]:
  """k >= 3 evals on the episodes all of them hold: each one's rate, and Cochran's Q; with
  ``groups`` (eval indices per recipe, from ``recipe_groups``), the recipes' test too."""
  from mjx_octo.evaluation.stats import cochran_q, rate_spread
  from mjx_octo.evaluation.tables import markdown_table

  loaded = [load(e) for e in cfg.evals]
  names = list(cfg.names or [name for _, _, name in loaded])
  letters = [chr(ord("A") + i) if i < 26 else f"#{i + 1}" for i in range(len(loaded))]
  a0 = loaded[0][1]
  ia, x = shared_successes(loaded, cfg.common_only)
  if not ia.size:
    raise SystemExit(f"train.compare: {', '.join(str(pj) for pj, _, _ in loaded)} share no "
                     "(seed, episode); evaluate them with the same --seeds and --num-envs")
  sizes = [int(aj["seed"].size) for _, aj, _ in loaded]
  held = ", ".join(f"{letter} has {n}" for letter, n in zip(letters, sizes))
  coverage = f"compared on the {ia.size} episodes all hold ({held})" if ia.size < max(sizes) else ""
  rows = []
  for label, m in _episode_groups(a0, ia, cfg):
    q, p = cochran_q(x[m]) if m.any() else (0.0, 1.0)
    rows.append({"group": label, "episodes": int(m.sum()),
                 "rates": x[m].mean(axis=0).tolist() if m.any() else [0.0] * len(loaded),
                 "cochran_q": q, "p_value": p})
  header = ["episodes", "n", *[f"{l}: {n}" for l, n in zip(letters, names)], "Cochran's Q", "p"]
  table = markdown_table(header, [[r["group"], str(r["episodes"]),
                                   *[f"{100 * v:.1f}%" for v in r["rates"]],
                                   f"{r['cochran_q']:.2f}", fmt_p(r["p_value"])] for r in rows])
  rates, sd, noise = rate_spread(x)
  p = rows[0]["p_value"]
  p_text = p_equals(p, alpha=0.05)
  each = ", ".join(f"{100 * v:.1f}%" for v in rates)
  verdict = (f"the {len(loaded)} evals {'differ' if p < 0.05 else 'are not told apart'} "
             f"(Cochran's Q = {rows[0]['cochran_q']:.2f}, {p_text}): rates {each}, "
             f"sd {100 * sd:.1f} points between them against {100 * noise:.1f} points of one "
             f"eval's episode noise")
  if coverage:
    verdict += f"; {coverage}"
  doc = {"evals": [{"name": n, "episodes": str(pj), "size": sz}
                   for n, (pj, _, _), sz in zip(names, loaded, sizes)],
         "rows": rows, "table": table, "verdict": verdict, "sd": sd, "binomial_sd": noise,
         "distance_bins": list(cfg.distance_bins), "height_bins": list(cfg.height_bins),
         "common_only": cfg.common_only, "episodes_compared": int(ia.size)}
  legend = "\n".join(f"{l} = {n} ({pj})" for l, n, (pj, _, _) in zip(letters, names, loaded))
  md = [f"# {len(loaded)} evals on the same episodes: {', '.join(names)}", "",
        *(f"{l}: `{pj}`  " for l, (pj, _, _) in zip(letters, loaded)), "", table, "",
        verdict + ".", ""]
  text = f"{legend}\n\n{table}\n\n{verdict}"
  if groups:
    doc["recipes"], doc["recipe_table"], doc["recipe_verdict"] = recipe_comparison(
        names, groups, rates)
    md += ["## Recipes", "", doc["recipe_table"], "", doc["recipe_verdict"], ""]
    text += f"\n\n{doc['recipe_table']}\n\n{doc['recipe_verdict']}"
  if cfg.out:
    if groups:
      from mjx_octo.evaluation.plots import recipe_runs
      doc["recipe_plot"] = recipe_runs(doc["recipes"], Path(cfg.out) / "recipes.png").name
      md += [f"![runs by recipe]({doc['recipe_plot']})", ""]
    _write(Path(cfg.out), doc, md)
  print(text, flush=True)
  return doc


def evals_first(argv: Sequence[str]) -> list[str]:
  """tyro's variable-length flags (--names, --distance-bins, --height-bins) take every later
  token as a value, so ``--names a b A B`` would leave no evals: move the arguments that are
  evals (a dir holding episodes.csv, or a .csv file) to the front, so flags may come before or
  after them. ``--out``'s value is never an eval; ``--names`` and ``--recipes`` take a label
  that names an eval dir only while enough eval-like tokens are left for their labels."""
  def looks_like_eval(tok: str) -> bool:
    path = Path(tok)
    return not tok.startswith("-") and (
        (path / "episodes.csv").is_file() or (path.suffix == ".csv" and path.is_file()))

  out_value = {i + 1 for i, tok in enumerate(argv) if tok == "--out"}
  left = sum(looks_like_eval(t) for i, t in enumerate(argv) if i not in out_value)
  evals, rest, labels, naming = [], [], 0, False
  for i, tok in enumerate(argv):
    if i in out_value:
      rest.append(tok)
    elif tok.startswith("-"):
      naming, labels = tok in ("--names", "--recipes"), 0
      rest.append(tok)
    elif naming and (not looks_like_eval(tok) or labels + 1 <= left - 1):
      left -= looks_like_eval(tok)  # a label, though it names an eval dir
      labels += 1
      rest.append(tok)
    else:
      naming = naming and not looks_like_eval(tok)
      (evals if looks_like_eval(tok) else rest).append(tok)
  return evals + rest


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
  argv = list(sys.argv[1:] if argv is None else argv)
  return run(cli(CompareConfig, evals_first(argv), description=__doc__))


if __name__ == "__main__":
  main()
