"""Plots are written whole or not at all."""

import numpy as np
import pytest

from mjx_octo.evaluation import plots


def test_plot_is_a_png(tmp_path):
  path = plots.steps_histogram({"teacher": np.array([12, 30, 31])}, tmp_path / "steps.png")
  assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  assert sorted(p.name for p in tmp_path.iterdir()) == ["steps.png"]


def test_failed_plot_leaves_no_temp_file(tmp_path):
  blocked = tmp_path / "steps.png"  # a non-empty directory where the PNG should go: rename fails
  blocked.mkdir()
  (blocked / "keep.txt").write_text("x")
  with pytest.raises(OSError):
    plots.steps_histogram({"teacher": np.array([12, 30])}, blocked)
  assert sorted(p.name for p in tmp_path.iterdir()) == ["steps.png"]
  assert [p.name for p in blocked.iterdir()] == ["keep.txt"]
