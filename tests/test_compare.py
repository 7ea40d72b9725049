"""train.compare: pairing two evals episode by episode, the McNemar table, its refusals,
Cochran's Q over three or more evals, and --recipes' test between recipes' runs."""

import json

import pytest

from mjx_octo.evaluation import episodes as ep_io
from mjx_octo.evaluation.stats import cochran_q, mcnemar_exact, recipe_gap
from train import compare


def records(policy, successes, seeds=(0, 1), shift=0.0):
  """One record per (seed, episode); targets and starts depend on (seed, episode) only."""
  out, i = [], 0
  for seed in seeds:
    for ep in range(len(successes) // len(seeds)):
      ok = bool(successes[i])
      i += 1
      out.append(ep_io.EpisodeRecord(
          policy=policy, seed=seed, episode=ep, success=ok, steps=5 if ok else 200,
          start_distance=0.1 + 0.1 * ep, final_distance=0.03 if ok else 0.3, min_distance=0.03,
          target=(0.3 + 0.01 * ep + shift, 0.01 * seed, 0.45 + 0.1 * (ep % 2)), init_qpos=(0.1 * seed,) * 7))
  return out


def write(path, recs):
  path.mkdir(parents=True)
  ep_io.write_csv(path / "episodes.csv", recs)
  return str(path)


def test_counts_per_seed_and_distance_bin(tmp_path, capsys):
  sa = [1, 1, 1, 0, 1, 1, 0, 0]  # seed 0 episodes 0-3, then seed 1
  sb = [1, 0, 0, 0, 1, 0, 1, 0]
  a = write(tmp_path / "a", records("wrist", sa))
  # B's file lists its episodes in another order: pairing goes by (seed, episode), not by row
  b = write(tmp_path / "b", records("overhead", sb)[::-1])
  doc = compare.main([a, b, "--distance-bins", "0.25", "--out", str(tmp_path / "cmp")])
  rows = {r["group"]: r for r in doc["rows"]}
  assert (rows["all"]["both"], rows["all"]["only_a"], rows["all"]["only_b"],
          rows["all"]["neither"]) == (2, 3, 1, 2)
  assert rows["all"]["p_value"] == mcnemar_exact(3, 1)
  assert (rows["seed 0"]["only_a"], rows["seed 1"]["only_a"]) == (2, 1)
  # start distances 0.1, 0.2 (< 0.25) and 0.3, 0.4 per seed
  near, far = rows["start < 0.25 m"], rows["start >= 0.25 m"]
  assert near["episodes"] == far["episodes"] == 4
  assert (near["only_a"], near["only_b"], far["only_a"], far["only_b"]) == (2, 0, 1, 1)
  # an edge on a start distance puts it in the upper bin; repeated edges are one edge
  edge = {r["group"]: r["episodes"] for r in compare.main(
      [a, b, "--distance-bins", "0.3", "0.3"])["rows"]}
  assert (edge["start < 0.3 m"], edge["start >= 0.3 m"]) == (4, 4)
  # target heights 0.45 (episodes 0, 2) and 0.55 (1, 3) per seed
  high = {r["group"]: r for r in compare.main([a, b, "--height-bins", "0.5"])["rows"]}
  low, up = high["target z < 0.5 m"], high["target z >= 0.5 m"]
  assert (low["both"], low["only_a"], low["only_b"], low["neither"]) == (2, 1, 1, 0)
  assert (up["both"], up["only_a"], up["only_b"], up["neither"]) == (0, 2, 0, 2)
  assert doc["a"]["name"] == "wrist" and doc["b"]["name"] == "overhead"
  assert "not told apart" in doc["verdict"] and "both hold" not in doc["verdict"]
  assert doc["episodes_compared"] == doc["episodes_a"] == doc["episodes_b"] == 8
  saved = json.loads((tmp_path / "cmp" / "compare.json").read_text())
  assert saved["table"] == doc["table"]
  assert doc["table"] in (tmp_path / "cmp" / "compare.md").read_text()
  # the verdict, then what it cannot say: two checkpoints are not two recipes
  out = capsys.readouterr().out.rstrip().splitlines()
  assert out[-2] == doc["verdict"] and out[-1] == doc["scope"] == compare.CHECKPOINTS_NOT_RECIPES
  assert "training seed" in doc["scope"]
  assert doc["scope"] in (tmp_path / "cmp" / "compare.md").read_text()


def test_a_clear_difference_is_called_one(tmp_path):
  n = 40
  a = write(tmp_path / "a", records("a", [1] * n, seeds=(0,)))
  b = write(tmp_path / "b", records("b", [0] * 30 + [1] * 10, seeds=(0,)))
  doc = compare.main([a, b, "--names", "A", "B"])
  assert doc["rows"][0]["only_a"] == 30 and doc["rows"][0]["p_value"] < 1e-8
  assert doc["verdict"].startswith("A and B differ")
  assert len(doc["rows"]) == 1  # one seed: no per-seed rows
  # variable-length flags before A and B (or between them) would swallow the evals as values
  for argv in (["--names", "A", "B", "--distance-bins", "0.2", a, b],
               [a, "--names", "A", "B", b, "--distance-bins", "0.2"]):
    flags_first = compare.main(argv)
    assert flags_first["rows"][0] == doc["rows"][0]
    assert (flags_first["a"]["name"], flags_first["b"]["name"]) == ("A", "B")
  # labels that name eval dirs stay labels
  labelled = compare.main([a, b, "--names", a, b])
  assert (labelled["a"]["name"], labelled["b"]["name"]) == (a, b)
  assert labelled["rows"][0] == doc["rows"][0]
  # an --out dir that is itself an eval dir stays --out's value
  doc_out = compare.main([a, b, "--out", a, "--names", "A", "B"])
  assert doc_out["a"]["episodes"].startswith(a) and (tmp_path / "a" / "compare.json").is_file()


def test_refuses_unmatched_or_different_episodes(tmp_path):
  a = write(tmp_path / "a", records("a", [1, 0, 1, 0]))
  b_fewer = write(tmp_path / "fewer", records("b", [1, 0], seeds=(0,)))
  with pytest.raises(SystemExit, match=r"2 episode\(s\) are in one file only, e.g. seed 1 "
                                       r"episode 0 is missing from .*fewer"):
    compare.main([a, b_fewer])
  with pytest.raises(SystemExit, match=r"seed 1 episode 0 is missing from .*fewer"):
    compare.main([b_fewer, a])  # as A or as B: the file that lacks it is named
  # --common-only keeps the shared seed 0, and says what it dropped
  doc = compare.main([a, b_fewer, "--common-only"])
  assert doc["rows"][0]["episodes"] == doc["episodes_compared"] == 2
  assert doc["verdict"].endswith("compared on the 2 episodes both hold (A has 4, B 2)")
  twice = write(tmp_path / "curve", records("b", [1, 0]) + records("b", [0, 1])[:1])
  with pytest.raises(SystemExit, match=r"curve/episodes.csv: seed 0 episode 0 appears more "
                                       r"than once; a --training-curve"):
    compare.main([a, twice])
  moved = write(tmp_path / "moved", records("b", [1, 0, 1, 0], shift=0.01))
  with pytest.raises(SystemExit, match=r"not the same episodes: seed 0 episode 0 has another "
                                       r"target"):
    compare.main([a, moved])
  with pytest.raises(SystemExit, match=r"nowhere: no episodes.csv there"):
    compare.main([a, str(tmp_path / "nowhere")])
  with pytest.raises(SystemExit, match="give two or more evals"):
    compare.main([a])
  with pytest.raises(SystemExit, match="--names takes one label per eval"):
    compare.main([a, a, a, "--names", "x", "y"])
  for bad in ("0", "nan"):
    with pytest.raises(SystemExit, match="--distance-bins must be > 0"):
      compare.main([a, a, "--distance-bins", bad])
    with pytest.raises(SystemExit, match="--height-bins must be > 0"):
      compare.main([a, a, "--height-bins", bad])


def test_three_evals_get_cochrans_q_on_the_episodes_all_hold(tmp_path, capsys):
  """One recipe's training seeds: each eval's rate on the shared episodes, per seed too, and
  Cochran's Q; flags may come before or after the evals, and --names takes one label each."""
  import numpy as np
  runs = [[1, 1, 1, 1, 0, 0, 0, 0], [1, 1, 0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1, 0, 0]]
  a = write(tmp_path / "s0", records("s0", runs[0]))
  b = write(tmp_path / "s1", records("s1", runs[1])[::-1])  # rows in another order
  c = write(tmp_path / "s2", records("s2", runs[2]) + records("s2", [1, 1], seeds=(2,)))
  doc = compare.main(["--names", "seed 0", "seed 1", "seed 2", a, b, c, "--common-only",
                      "--out", str(tmp_path / "cmp")])
  q, p = cochran_q(np.array(runs, bool).T)
  top = doc["rows"][0]
  assert top["group"] == "all" and top["episodes"] == doc["episodes_compared"] == 8
  assert top["rates"] == [0.5, 0.25, 0.75] and top["cochran_q"] == pytest.approx(q)
  assert top["p_value"] == pytest.approx(p)
  assert [r["group"] for r in doc["rows"]] == ["all", "seed 0", "seed 1"]
  assert doc["rows"][1]["rates"] == [1.0, 0.5, 1.0]
  assert doc["verdict"].startswith(f"the 3 evals differ (Cochran's Q = 6.00, p = {p:.3g} < 0.05)")
  assert "C has 10" in doc["verdict"]
  md = (tmp_path / "cmp" / "compare.md").read_text()
  header = next(ln for ln in md.splitlines() if ln.startswith("| episodes"))
  assert [h.strip() for h in header.split("|")[1:-1]] == [
      "episodes", "n", "A: seed 0", "B: seed 1", "C: seed 2", "Cochran's Q", "p"]
  assert json.loads((tmp_path / "cmp" / "compare.json").read_text())["sd"] == pytest.approx(0.25)
  # without --common-only an episode one eval lacks is an error, as for two
  with pytest.raises(SystemExit, match="missing from"):
    compare.main([a, b, c])
  # flags first: --out's value is never an eval, and labels that name eval dirs stay labels
  # while enough eval-like tokens are left for them
  assert compare.evals_first(["--out", a, "--names", "x", "y", "z", a, b, c]) == [
      a, b, c, "--out", a, "--names", "x", "y", "z"]
  assert compare.evals_first(["--names", a, b, a, b]) == [a, b, "--names", a, b]
  assert compare.evals_first(["--names", a, b, c, a, b, c]) == [a, b, c, "--names", a, b, c]
  with pytest.raises(SystemExit, match=r"one label per eval \(3; got 2\)"):
    compare.main(["--names", "x", "y", a, b, c, "--common-only"])


def test_recipes_set_each_recipes_runs_against_the_firsts(tmp_path, capsys):
  """--recipes groups the evals into recipes: each one's runs, mean and sd on the shared
  episodes, and each later recipe's gap to the first by Welch's test on the runs' rates."""
  runs = {"a0": [1, 1, 1, 0, 0, 0, 0, 0], "a1": [1, 1, 0, 0, 0, 0, 0, 0],
          "b0": [1, 1, 1, 1, 1, 1, 0, 0], "b1": [1, 1, 1, 1, 1, 1, 1, 0],
          "b2": [1, 1, 1, 1, 1, 0, 0, 0]}
  dirs = {k: write(tmp_path / k, records(k, v)) for k, v in runs.items()}
  # the recipes' runs need not be listed together: labels go by eval
  order = ["a0", "b0", "a1", "b1", "b2"]
  doc = compare.main([*(dirs[k] for k in order), "--recipes", "A", "B", "A", "B", "B",
                      "--out", str(tmp_path / "cmp")])
  rows = {r["recipe"]: r for r in doc["recipes"]}
  assert list(rows) == ["A", "B"]
  assert rows["A"]["runs"] == ["a0", "a1"] and rows["B"]["runs"] == ["b0", "b1", "b2"]
  assert rows["A"]["rates"] == [0.375, 0.25] and rows["B"]["mean"] == pytest.approx(0.75)
  assert rows["A"]["vs_first"] is None
  gap = recipe_gap([0.375, 0.25], [0.75, 0.875, 0.625])
  vs = rows["B"]["vs_first"]
  assert vs["against"] == "A" and vs["diff"] == pytest.approx(0.4375)
  assert vs["p_value"] == pytest.approx(gap.p_value) and vs["df"] == pytest.approx(gap.df)
  told = "differ" if gap.p_value < 0.05 else "are not told apart"
  assert doc["recipe_verdict"].startswith(
      f"'B' against 'A': +43.8 points, 95% CI [{100 * gap.ci_low:+.1f}, "
      f"{100 * gap.ci_high:+.1f}] (Welch t = {gap.t:.2f} on {gap.df:.1f} df")
  assert f"the recipes {told}." in doc["recipe_verdict"]
  assert doc["recipe_verdict"].endswith(compare.RUNS_ARE_THE_SAMPLE)
  md = (tmp_path / "cmp" / "compare.md").read_text()
  assert "## Recipes" in md and doc["recipe_table"] in md
  assert doc["recipe_plot"] == "recipes.png" and "](recipes.png)" in md
  assert (tmp_path / "cmp" / "recipes.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  assert "| B      | 3    | 75.0%, 87.5%, 62.5% | 75.0% | 12.5" in doc["recipe_table"]
  assert capsys.readouterr().out.rstrip().endswith(doc["recipe_verdict"])
  # without --recipes: no recipe section
  assert "recipes" not in compare.main([dirs["a0"], dirs["a1"], dirs["b0"]])
  # one label per eval, two or more recipes, two or more runs each: else a clear error
  five = [dirs[k] for k in order]
  with pytest.raises(SystemExit, match=r"--recipes takes one recipe label per eval \(5; got 4\)"):
    compare.main([*five, "--recipes", "A", "B", "A", "B"])
  with pytest.raises(SystemExit, match=r"--recipes names one recipe \('A'\)"):
    compare.main([*five, "--recipes", "A", "A", "A", "A", "A"])
  with pytest.raises(SystemExit, match=r"recipes 'A' and 'B' have one run each"):
    compare.main([dirs["a0"], dirs["b0"], "--recipes", "A", "B"])
  with pytest.raises(SystemExit, match=r"recipes 'A' and 'C' have one run each"):
    compare.main([dirs["a0"], dirs["b0"], dirs["b1"], dirs["a1"], "--recipes", "A", "B", "B", "C"])

  # a recipe of one run: tested as a new run of the first recipe's runs (t prediction interval)
  lone = compare.main([dirs["b0"], dirs["b1"], dirs["b2"], dirs["a0"], "--recipes", "B", "B",
                       "B", "A (one run)", "--out", str(tmp_path / "lone")])
  one = lone["recipes"][1]
  assert one["sd"] is None and one["vs_first"]["test"] == "one run against the other recipe's runs"
  g1 = recipe_gap([0.75, 0.875, 0.625], [0.375])
  assert one["vs_first"]["p_value"] == pytest.approx(g1.p_value) and one["vs_first"]["df"] == 2
  assert lone["recipe_verdict"].startswith(
      f"'A (one run)' against 'B': -37.5 points, 95% CI [{100 * g1.ci_low:+.1f}, "
      f"{100 * g1.ci_high:+.1f}] if both spread alike (t = {g1.t:.2f} on 2 df, p = "
      f"{g1.p_value:.2g}): the one run of 'A (one run)' could be a run of 'B': not told apart.")
  # only the note of the test that ran: no Welch line here
  assert lone["recipe_verdict"].endswith(compare.LONE_RUN_NOTE)
  assert compare.RUNS_ARE_THE_SAMPLE not in lone["recipe_verdict"]
  assert "(one run)" in lone["recipe_table"].splitlines()[-1]
  assert (tmp_path / "lone" / "recipes.png").is_file()
  # the lone run listed first, and far enough out to be no run of the other recipe
  zero = write(tmp_path / "z0", records("z0", [0] * 8))
  first = compare.main([zero, dirs["b0"], dirs["b1"], dirs["b2"],
                        "--recipes", "Z", "B", "B", "B"])
  gz = recipe_gap([0.0], [0.75, 0.875, 0.625])
  assert gz.p_value < 0.05 and first["recipes"][0]["sd"] is None
  assert first["recipe_verdict"].startswith("'B' against 'Z': +75.0 points")
  assert ": the one run of 'Z' is no run of 'B', so the recipes differ." in first["recipe_verdict"]

  # each recipe's runs alike: no spread, so no test, and the JSON holds None, not NaN
  flat = {k: write(tmp_path / k, records(k, v)) for k, v in {
      "f0": [1, 1, 0, 0] * 2, "f1": [1, 1, 0, 0] * 2, "g0": [1, 1, 1, 0] * 2,
      "g1": [1, 1, 1, 0] * 2}.items()}
  doc_flat = compare.main([*flat.values(), "--recipes", "F", "F", "G", "G",
                           "--out", str(tmp_path / "flat")])
  assert doc_flat["recipe_verdict"] == ("'G' against 'F': +25.0 points, not tested (each "
                                        "recipe's runs score alike: no spread to test against).")
  assert "+25.0 (not tested)" in doc_flat["recipe_table"]
  saved = json.loads((tmp_path / "flat" / "compare.json").read_text())
  assert saved["recipes"][1]["vs_first"]["p_value"] is None
  assert "NaN" not in (tmp_path / "flat" / "compare.json").read_text()

  # --recipes' labels stay labels even when they name eval dirs, as --names' do
  a, b = dirs["a0"], dirs["b0"]
  assert compare.evals_first(["--recipes", a, b, a, b]) == [a, b, "--recipes", a, b]
