"""Wilson intervals against published values, pooling over seeds, steps to success, tables, the
exact McNemar test of paired episodes, Cochran's Q over several runs, and Welch's test between
two recipes' runs."""

import math

import numpy as np
import pytest

from mjx_octo.evaluation import tables
from mjx_octo.evaluation.stats import (cochran_q, fmt_p, mcnemar_exact, p_equals, paired_counts,
                                      pooled_stats, recipe_gap, success_stats, wilson_interval)

# (successes, n) -> Wilson 95% interval (z = 1.96), as quoted in the literature
# (e.g. Newcombe 1998, Brown, Cai & DasGupta 2001) and by statsmodels' proportion_confint.
KNOWN = [
    ((9, 10), (0.5958, 0.9821)),
    ((0, 10), (0.0, 0.2775)),
    ((10, 10), (0.7225, 1.0)),
    ((50, 100), (0.4038, 0.5962)),
    ((1, 10), (0.0179, 0.4042)),
    ((81, 263), (0.2553, 0.3662)),  # Newcombe's example 81/263
    ((0, 1), (0.0, 0.7935)),
]


@pytest.mark.parametrize("counts,expected", KNOWN)
def test_wilson_known_values(counts, expected):
  lo, hi = wilson_interval(*counts)
  assert lo == pytest.approx(expected[0], abs=1e-4)
  assert hi == pytest.approx(expected[1], abs=1e-4)


def test_wilson_properties():
  for n in (1, 7, 100, 1000):
    for k in range(0, n + 1, max(1, n // 7)):
      lo, hi = wilson_interval(k, n)
      assert 0.0 <= lo <= k / n <= hi <= 1.0
  # Symmetric: k/n and (n-k)/n mirror each other.
  lo, hi = wilson_interval(3, 20)
  lo2, hi2 = wilson_interval(17, 20)
  assert lo == pytest.approx(1 - hi2) and hi == pytest.approx(1 - lo2)
  # Narrows with n at a fixed rate.
  assert np.diff([np.subtract(*wilson_interval(n // 2, n)[::-1]) for n in (10, 100, 1000)]).max() < 0
  assert wilson_interval(0, 0) == (0.0, 1.0)
  with pytest.raises(ValueError, match="successes <= n"):
    wilson_interval(11, 10)


def test_success_stats_steps():
  s = success_stats([True, False, True, True], [10, 200, 30, 20], [0.04, 0.3, 0.01, 0.02])
  assert (s.episodes, s.successes, s.rate) == (4, 3, 0.75)
  assert s.mean_steps == pytest.approx(20.0) and s.median_steps == pytest.approx(20.0)
  assert s.mean_final_distance == pytest.approx(0.0925)
  assert (s.ci_low, s.ci_high) == wilson_interval(3, 4)
  none = success_stats([False, False], [200, 200])
  assert none.mean_steps is None and none.median_steps is None and none.rate == 0.0
  assert "9/10" in success_stats([True] * 9 + [False], [5] * 10).fmt()


def test_pooled_over_seeds():
  a = ([True] * 9 + [False], list(range(1, 11)))
  b = ([True] * 5 + [False] * 5, [100] * 10)
  pooled = pooled_stats([a, b])
  assert (pooled.successes, pooled.episodes) == (14, 20)
  assert (pooled.ci_low, pooled.ci_high) == wilson_interval(14, 20)
  assert pooled.mean_steps == pytest.approx((sum(range(1, 10)) + 500) / 14)
  assert pooled.median_steps == pytest.approx(np.median(list(range(1, 10)) + [100] * 5))
  # From summaries: the same counts and mean; the median cannot be pooled.
  from_summ = pooled_stats([success_stats(*a), success_stats(*b)])
  assert from_summ.successes == 14 and from_summ.mean_steps == pytest.approx(pooled.mean_steps)
  assert from_summ.median_steps is None and math.isclose(from_summ.ci_low, pooled.ci_low)


def test_markdown_tables():
  s = success_stats([True] * 9 + [False], [12] * 9 + [200])
  t = tables.headline_table([{"policy": "teacher", "pooled": s,
                              "info": {"params": 150_000, "input": "state", "training": "SAC"}}])
  lines = t.splitlines()
  assert lines[0].startswith("| policy") and set(lines[1]) <= {"|", "-"}
  assert "90.0% [59.6, 98.2]" in t and "150.0K" in t and "9/10" in t and "12.0" in t
  assert tables.fmt_params(27_042_060) == "27.0M" and tables.fmt_params(None) == "—"


# discordant counts -> two-sided exact McNemar p (scipy's binomtest agrees: the test below)
MCNEMAR_KNOWN = [
    ((1, 9), 22 / 1024),  # 2 * (C(10,0) + C(10,1)) / 2^10
    ((2, 10), 158 / 4096),  # 2 * (1 + 12 + 66) / 2^12
    ((8, 12), 0.5034446716308594),
    ((0, 3), 0.25),
    ((0, 1), 1.0),  # one discordant episode cannot tell anything
    ((5, 5), 1.0),
    ((0, 0), 1.0),
]


@pytest.mark.parametrize("counts,expected", MCNEMAR_KNOWN)
def test_mcnemar_exact_known_values(counts, expected):
  assert mcnemar_exact(*counts) == pytest.approx(expected, rel=1e-12)
  assert mcnemar_exact(*reversed(counts)) == pytest.approx(expected, rel=1e-12)  # symmetric


def test_mcnemar_exact_large_counts_and_errors():
  # hundreds of discordant pairs: exact integers, no underflow to 0 or overflow
  p = mcnemar_exact(45, 321)
  assert 1e-53 < p < 1e-51
  assert mcnemar_exact(100, 197) == pytest.approx(1.917e-8, rel=1e-3)
  # more lopsided -> smaller p at a fixed number of discordant pairs
  ps = [mcnemar_exact(k, 40 - k) for k in range(0, 21)]
  assert all(x < y for x, y in zip(ps, ps[1:]))
  with pytest.raises(ValueError, match="counts must be >= 0"):
    mcnemar_exact(-1, 3)


def test_mcnemar_exact_equals_scipys_binomial_test():
  stats = pytest.importorskip("scipy.stats")
  for a in range(0, 30, 3):
    for b in range(0, 30, 4):
      if a + b:
        assert mcnemar_exact(a, b) == pytest.approx(stats.binomtest(a, a + b).pvalue, rel=1e-9)
  # past the float range the exact value underflows to 0, shown as such, never as "0"
  assert mcnemar_exact(0, 1100) == 0.0 and fmt_p(mcnemar_exact(0, 1100)) == "< 1e-300"
  assert fmt_p(mcnemar_exact(45, 321)) == "1.7e-52"
  assert [fmt_p(p) for p in (0.0498, 0.04996, 0.05, 0.051, 0.0494)] == [
      "0.0498", "< 0.05", "0.05", "0.051", "0.049"]
  # prose: a bound reads "p < ...", never "p = < 0.05", and a verdict adds no second "< 0.05"
  assert [p_equals(p) for p in (0.04996, 0.0, 0.013, 0.21)] == [
      "p < 0.05", "p < 1e-300", "p = 0.013", "p = 0.21"]
  assert [p_equals(p, alpha=0.05) for p in (0.04996, 0.0, 0.013, 0.21)] == [
      "p < 0.05", "p < 1e-300", "p = 0.013 < 0.05", "p = 0.21"]


def test_paired_counts():
  a = np.array([1, 1, 0, 0, 1, 0], bool)
  b = np.array([1, 0, 1, 0, 0, 0], bool)
  c = paired_counts(a, b)
  assert (c.both, c.only_a, c.only_b, c.neither, c.episodes) == (1, 2, 1, 2, 6)
  assert c.to_dict()["p_value"] == mcnemar_exact(2, 1) == 1.0
  with pytest.raises(ValueError, match="pair them first"):
    paired_counts(a, b[:5])


def test_cochran_q_known_value_and_mcnemar_case():
  # 12 episodes x 3 runs; statsmodels' cochrans_q gives Q = 6.8889, p = 0.031922 (df 2)
  x = np.array([[1, 1, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1], [1, 1, 0], [0, 0, 0], [1, 0, 1],
                [1, 1, 0], [1, 1, 0], [0, 1, 0], [1, 1, 1], [1, 0, 0]], bool)
  q, p = cochran_q(x)
  assert q == pytest.approx(62 / 9, rel=1e-12) and p == pytest.approx(0.031922491834895705, rel=1e-9)
  # two runs: Q is McNemar's chi-square without continuity correction, (b - c)^2 / (b + c)
  a = np.array([1] * 7 + [0] * 2 + [1] * 5 + [0] * 6, bool)
  b = np.array([0] * 7 + [1] * 2 + [1] * 5 + [0] * 6, bool)
  q2, p2 = cochran_q(np.stack([a, b], axis=1))
  assert q2 == pytest.approx((7 - 2) ** 2 / 9) and p2 == pytest.approx(math.erfc(math.sqrt(q2 / 2)))
  # identical runs, or only all-or-nothing episodes: no evidence of a difference
  assert cochran_q(np.stack([a, a, a], axis=1)) == (0.0, 1.0)
  assert cochran_q(np.zeros((5, 3), bool)) == (0.0, 1.0)
  with pytest.raises(ValueError, match="runs >= 2"):
    cochran_q(a[:, None])


def test_recipe_gap_is_welchs_test_on_the_runs_rates():
  """Written out from Welch's formulas: se from each recipe's own variance, Welch-Satterthwaite
  df, a two-sided t p-value and interval."""
  from scipy.stats import t as t_dist

  a, b = np.array([0.654, 0.609, 0.697]), np.array([0.414, 0.622, 0.734, 0.70])
  va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
  se = math.sqrt(va + vb)
  df = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
  diff = b.mean() - a.mean()
  g = recipe_gap(a, b)
  assert (g.runs_a, g.runs_b) == (3, 4)
  assert g.diff == pytest.approx(diff) and g.t == pytest.approx(diff / se)
  assert g.df == pytest.approx(df) and g.p_value == pytest.approx(2 * t_dist.sf(abs(diff / se), df))
  half = t_dist.ppf(0.975, df) * se
  assert (g.ci_low, g.ci_high) == (pytest.approx(diff - half), pytest.approx(diff + half))
  assert g.sd_a == pytest.approx(a.std(ddof=1)) and g.mean_b == pytest.approx(b.mean())
  assert g.tested and recipe_gap(b, a).diff == pytest.approx(-diff)
  # the same rates, tighter runs: the same gap becomes a clear one
  tight = recipe_gap([0.60, 0.61, 0.59], [0.70, 0.71, 0.69])
  assert tight.diff == pytest.approx(0.10) and tight.p_value < 1e-3 and tight.ci_low > 0
  assert g.test == "Welch"
  # no spread in either recipe: nothing to set the gap against
  flat = recipe_gap([0.5, 0.5], [0.6, 0.6])
  assert not flat.tested and flat.diff == pytest.approx(0.1) and math.isnan(flat.ci_low)
  # one run against three: a new draw from the three runs' spread, on n - 1 df
  lone = recipe_gap(a, [0.94])
  se1 = a.std(ddof=1) * math.sqrt(1 + 1 / 3)
  assert lone.test == "one run against the other recipe's runs" and lone.sd_b is None
  assert lone.df == 2 and lone.t == pytest.approx((0.94 - a.mean()) / se1)
  assert lone.p_value == pytest.approx(2 * t_dist.sf(lone.t, 2))
  assert lone.ci_high - lone.diff == pytest.approx(t_dist.ppf(0.975, 2) * se1)
  assert recipe_gap([0.94], a).t == pytest.approx(-lone.t)  # either side may be the lone run
  with pytest.raises(ValueError, match="two or more runs"):
    recipe_gap([0.5], [0.6])
