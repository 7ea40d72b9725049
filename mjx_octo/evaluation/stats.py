"""Success-rate statistics: Wilson score intervals, pooling over seeds, steps to success.

Why Wilson: at the sample sizes we run (10 to a few thousand episodes) and rates near 0 or 1,
the normal ("Wald") interval collapses to zero width or leaves [0, 1]; Wilson stays honest.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Iterable, Sequence

import numpy as np

Z95 = 1.96  # two-sided 95% normal quantile (1.95996...), rounded as usually quoted


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
  """Wilson score interval for ``successes`` out of ``n`` trials (default 95%)."""
  successes, n = int(successes), int(n)
  if n < 0 or successes < 0 or successes > n:
    raise ValueError(f"wilson_interval: need 0 <= successes <= n, got {successes}/{n}")
  if n == 0:
    return (0.0, 1.0)  # no data: the whole range
  p = successes / n
  z2 = z * z
  denom = 1.0 + z2 / n
  centre = (p + z2 / (2 * n)) / denom
  half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
  # Clamp rounding dust so 0/n gives exactly 0 and n/n exactly 1.
  return (max(0.0, centre - half) if successes else 0.0,
          min(1.0, centre + half) if successes < n else 1.0)


@dataclasses.dataclass(frozen=True)
class SuccessStats:
  """Success rate with its 95% Wilson interval and steps-to-success over one group of episodes."""
  episodes: int
  successes: int
  rate: float
  ci_low: float
  ci_high: float
  mean_steps: float | None  # over successful episodes only; None when there are none
  median_steps: float | None
  mean_final_distance: float | None

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)

  def fmt(self, digits: int = 1) -> str:
    """``"90.0% [59.6, 98.2] (9/10)"``: rate, CI and counts, for tables and logs."""
    return (f"{100 * self.rate:.{digits}f}% [{100 * self.ci_low:.{digits}f}, "
            f"{100 * self.ci_high:.{digits}f}] ({self.successes}/{self.episodes})")


def success_stats(success: Sequence[bool] | np.ndarray, steps: Sequence[int] | np.ndarray,
                  final_distance: Sequence[float] | np.ndarray | None = None,
                  z: float = Z95) -> SuccessStats:
  """Stats for one group of episodes; ``steps`` counts control steps until done."""
  success = np.asarray(success, dtype=bool).reshape(-1)
  steps = np.asarray(steps).reshape(-1)
  if success.shape != steps.shape:
    raise ValueError(f"success_stats: success {success.shape} and steps {steps.shape} differ")
  n, k = int(success.size), int(success.sum())
  lo, hi = wilson_interval(k, n, z)
  ok = steps[success]
  fd = None
  if final_distance is not None and n:
    fd = float(np.mean(np.asarray(final_distance, dtype=np.float64)))
  return SuccessStats(
      episodes=n, successes=k, rate=(k / n if n else 0.0), ci_low=lo, ci_high=hi,
      mean_steps=float(ok.mean()) if ok.size else None,
      median_steps=float(np.median(ok)) if ok.size else None,
      mean_final_distance=fd)


def pooled_stats(groups: Iterable[SuccessStats | tuple]) -> SuccessStats:
  """Pool per-seed groups into one: counts add, the CI is Wilson on the pooled counts.

  Accepts ``(success, steps[, final_distance])`` array tuples (exact medians) or, for the
  counts only, ``SuccessStats`` (medians cannot be pooled from summaries and come back None
  unless there is a single group).
  """
  groups = list(groups)
  if groups and all(isinstance(g, tuple) for g in groups):
    succ = np.concatenate([np.asarray(g[0], bool).reshape(-1) for g in groups])
    steps = np.concatenate([np.asarray(g[1]).reshape(-1) for g in groups])
    fds = [g[2] for g in groups if len(g) > 2 and g[2] is not None]
    fd = np.concatenate([np.asarray(f).reshape(-1) for f in fds]) if len(fds) == len(groups) else None
    return success_stats(succ, steps, fd)
  if not all(isinstance(g, SuccessStats) for g in groups):
    raise TypeError("pooled_stats: pass all SuccessStats or all (success, steps) tuples")
  if len(groups) == 1:
    return groups[0]
  n = sum(g.episodes for g in groups)
  k = sum(g.successes for g in groups)
  lo, hi = wilson_interval(k, n)
  mean_steps = None
  if k:
    mean_steps = sum(g.mean_steps * g.successes for g in groups if g.successes) / k
  fd = None
  if n and all(g.mean_final_distance is not None for g in groups if g.episodes):
    fd = sum(g.mean_final_distance * g.episodes for g in groups if g.episodes) / n
  return SuccessStats(episodes=n, successes=k, rate=(k / n if n else 0.0), ci_low=lo,
                      ci_high=hi, mean_steps=mean_steps, median_steps=None,
                      mean_final_distance=fd)


@dataclasses.dataclass(frozen=True)
class PairedCounts:
  """Two policies on the same episodes: who succeeded where. Only the discordant pairs
  (``only_a``, ``only_b``) carry evidence of a difference; McNemar's test uses just them."""
  both: int
  only_a: int
  only_b: int
  neither: int

  @property
  def episodes(self) -> int:
    return self.both + self.only_a + self.only_b + self.neither

  @property
  def p_value(self) -> float:
    return mcnemar_exact(self.only_a, self.only_b)

  def to_dict(self) -> dict:
    return {**dataclasses.asdict(self), "episodes": self.episodes, "p_value": self.p_value}


def mcnemar_exact(only_a: int, only_b: int) -> float:
  """Two-sided exact McNemar p-value: under "no difference" each discordant episode is a fair
  coin, so the smaller count is Binomial(only_a + only_b, 1/2); exact, because the unpaired
  two-proportion test ignores the pairing and the chi-square form misleads at small counts."""
  only_a, only_b = int(only_a), int(only_b)
  if only_a < 0 or only_b < 0:
    raise ValueError(f"mcnemar_exact: counts must be >= 0, got {only_a}, {only_b}")
  n, k = only_a + only_b, min(only_a, only_b)
  if n == 0 or 2 * k == n:
    return 1.0
  term = tail = 1  # C(n, 0); then C(n, i + 1) = C(n, i) (n - i) / (i + 1), exact integers
  for i in range(k):
    term = term * (n - i) // (i + 1)
    tail += term
  # beyond ~1075 one-sided pairs the exact value is below the smallest float: 0.0 (fmt_p: "< 1e-300")
  return min(1.0, 2 * tail / 2 ** n)


def fmt_p(p: float) -> str:
  """A p-value for tables: two significant digits; an underflowed 0.0 as "< 1e-300". A p below
  0.05 never prints as "0.05": it gets a third digit, or reads "< 0.05"."""
  if p < 1e-300:
    return "< 1e-300"
  for text in (f"{p:.2g}", f"{p:.3g}"):
    if p >= 0.05 or float(text) < 0.05:
      return text
  return "< 0.05"


def p_equals(p: float, alpha: float | None = None) -> str:
  """"p = 0.013" for prose; "p < 0.05" where ``fmt_p`` gives a bound, never "p = < 0.05".
  With ``alpha``, a p below it says so ("p = 0.013 < 0.05"), unless it already reads as a bound."""
  text = fmt_p(p)
  if text.startswith("<"):
    return f"p {text}"
  return f"p = {text}" + (f" < {alpha:g}" if alpha is not None and p < alpha else "")


def paired_counts(success_a: Sequence[bool] | np.ndarray,
                  success_b: Sequence[bool] | np.ndarray) -> PairedCounts:
  """Counts of the four outcomes over episodes given in the same order for both policies."""
  a = np.asarray(success_a, dtype=bool).reshape(-1)
  b = np.asarray(success_b, dtype=bool).reshape(-1)
  if a.shape != b.shape:
    raise ValueError(f"paired_counts: {a.size} and {b.size} episodes; pair them first")
  return PairedCounts(both=int((a & b).sum()), only_a=int((a & ~b).sum()),
                      only_b=int((~a & b).sum()), neither=int((~a & ~b).sum()))


def cochran_q(success: Sequence[Sequence[bool]] | np.ndarray) -> tuple[float, float]:
  """Cochran's Q on an (episodes, runs) success matrix: do k runs (e.g. training seeds of one
  recipe) succeed equally often on the same episodes? McNemar's test for k > 2 (for k = 2,
  Q = (only_a - only_b)^2 / (only_a + only_b)), with p from chi-square on k - 1 degrees of
  freedom, a large-sample approximation. Episodes every run solved or every run failed carry
  no evidence; with only those, Q = 0 and p = 1."""
  from scipy.stats import chi2

  x = np.asarray(success, dtype=bool)
  if x.ndim != 2 or x.shape[1] < 2:
    raise ValueError(f"cochran_q: expected an (episodes, runs >= 2) matrix, got shape {x.shape}")
  x = x.astype(np.int64)
  k = x.shape[1]
  runs, episodes, total = x.sum(axis=0), x.sum(axis=1), int(x.sum())
  denom = k * total - int((episodes ** 2).sum())
  if denom == 0:
    return 0.0, 1.0
  q = (k - 1) * (k * int((runs ** 2).sum()) - total ** 2) / denom
  return float(q), float(chi2.sf(q, k - 1))


def rate_spread(success: Sequence[Sequence[bool]] | np.ndarray) -> tuple[np.ndarray, float, float]:
  """Each run's rate over an (episodes, runs) success matrix, the sd of those rates between runs
  (ddof 1), and one run's binomial sd at their mean rate: how far the runs differ beside what
  the episodes alone would give."""
  x = np.asarray(success, dtype=bool)
  rates = x.mean(axis=0)
  mean = float(rates.mean())
  return rates, float(np.std(rates, ddof=1)), float(np.sqrt(mean * (1 - mean) / x.shape[0]))


@dataclasses.dataclass(frozen=True)
class RecipeGap:
  """Two recipes, each trained one or more times: the gap between their mean success rates
  (``diff`` = mean_b - mean_a), its 95% interval and p. ``test`` says which: Welch's t-test when
  both have two or more runs, else a t prediction test of the lone run against the other's."""
  runs_a: int
  runs_b: int
  mean_a: float
  mean_b: float
  sd_a: float | None  # None for a recipe of one run
  sd_b: float | None
  diff: float
  ci_low: float
  ci_high: float
  t: float
  df: float
  p_value: float
  test: str

  @property
  def tested(self) -> bool:
    """False when each recipe's runs score alike: no spread to set the gap against."""
    return math.isfinite(self.p_value)

  def to_dict(self) -> dict:
    """Untested fields as None, not NaN, which strict JSON readers refuse."""
    return {k: (None if isinstance(v, float) and math.isnan(v) else v)
            for k, v in dataclasses.asdict(self).items()}


WELCH = "Welch"
LONE_RUN = "one run against the other recipe's runs"


def recipe_gap(rates_a: Sequence[float] | np.ndarray, rates_b: Sequence[float] | np.ndarray,
               confidence: float = 0.95) -> RecipeGap:
  """Do two recipes differ, judged by their training runs? One run's rate on many episodes
  measures that checkpoint closely, but runs of one recipe can differ by far more than the
  episodes' noise (docs/RESULTS.md), so the runs are the sample: Welch's t-test on their rates
  (unequal spreads, since one recipe can be less stable than another). Each run's eval noise is
  inside its rate. A recipe of one run has no spread of its own; it is then tested as a new
  draw from the other recipe's runs (t prediction interval, n - 1 df): a small p rejects "the
  same recipe", but the gap is sized only by assuming both spread alike. Few runs give wide
  intervals; that width is the honest answer."""
  from scipy.stats import t as t_dist
  from scipy.stats import ttest_ind

  a = np.asarray(rates_a, dtype=np.float64).reshape(-1)
  b = np.asarray(rates_b, dtype=np.float64).reshape(-1)
  if min(a.size, b.size) < 1 or max(a.size, b.size) < 2:
    raise ValueError(f"recipe_gap: one recipe needs two or more runs to show a spread, got "
                     f"{a.size} and {b.size}")

  def sd(x: np.ndarray) -> float | None:
    return float(np.std(x, ddof=1)) if x.size > 1 else None

  sd_a, sd_b = sd(a), sd(b)
  diff = float(b.mean() - a.mean())
  base = dict(runs_a=a.size, runs_b=b.size, mean_a=float(a.mean()), mean_b=float(b.mean()),
              sd_a=sd_a, sd_b=sd_b, diff=diff)
  nan = float("nan")
  if not (sd_a or sd_b):
    return RecipeGap(**base, ci_low=nan, ci_high=nan, t=nan, df=nan, p_value=nan,
                     test=WELCH if min(a.size, b.size) > 1 else LONE_RUN)
  if min(a.size, b.size) > 1:
    with warnings.catch_warnings():  # one recipe at zero spread: scipy warns, the result holds
      warnings.simplefilter("ignore", RuntimeWarning)
      res = ttest_ind(b, a, equal_var=False)
    ci = res.confidence_interval(confidence_level=confidence)
    return RecipeGap(**base, ci_low=float(ci.low), ci_high=float(ci.high),
                     t=float(res.statistic), df=float(res.df), p_value=float(res.pvalue),
                     test=WELCH)
  runs = b if a.size == 1 else a
  se = float(np.std(runs, ddof=1)) * math.sqrt(1 + 1 / runs.size)
  df = runs.size - 1
  t = diff / se
  half = float(t_dist.ppf(0.5 + confidence / 2, df)) * se
  return RecipeGap(**base, ci_low=diff - half, ci_high=diff + half, t=t, df=float(df),
                   p_value=float(2 * t_dist.sf(abs(t), df)), test=LONE_RUN)
