"""neurocs.charts: PNG + SVG written whole, deterministic SVG, what each chart draws (hand-computed)."""
from __future__ import annotations

import numpy as np
import pytest

from neurocs import charts


def test_save_writes_png_and_svg_atomically_and_deterministically(tmp_path):
    def draw(path):
        fig, (ax,) = charts.figure(1)
        charts.line_chart(ax, {"a": ([0, 1, 2], [1.0, 0.5, 0.25])}, "t", "x", "y")
        return charts.save(fig, path)

    png, svg = draw(tmp_path / "c.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert svg.suffix == ".svg" and b"<svg" in svg.read_bytes()[:400]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.png", "c.svg"]      # nothing partial left
    _, svg2 = draw(tmp_path / "d.png")
    assert svg.read_bytes() == svg2.read_bytes()                                  # same chart, same bytes
    with pytest.raises(ValueError, match=r"\.png"):
        charts.save(charts.figure(1)[0], tmp_path / "c.svg")


def test_line_chart_skips_bad_points_and_uses_the_palette():
    fig, (ax,) = charts.figure(1)
    n = charts.line_chart(ax, {"a": ([0, 1, 2, 3], [1.0, np.nan, -1.0, 4.0]), "b": ([5], [2.0]), "c": ([1], [np.inf])},
                          log_y=True)
    assert n == 2 and ax.get_yscale() == "log"
    a, b = ax.get_lines()
    np.testing.assert_array_equal(a.get_xdata(), [0, 3])          # NaN and the non-positive value skipped
    assert b.get_marker() == "o" and a.get_color() == charts.PALETTE[0] and b.get_color() == charts.PALETTE[1]
    with pytest.raises(ValueError, match="series 'x' has 2 x and 3 y"):
        charts.line_chart(ax, {"x": ([0, 1], [0, 1, 2])})
    fig2, (ax2,) = charts.figure(1)
    assert charts.line_chart(ax2, {}) == 0 and any(t.get_text() == "no data" for t in ax2.texts)
    img = charts.to_rgb(fig)
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and (img < 200).any()


def test_histograms_are_normalized_with_clipping_into_the_end_bins():
    fig, (ax,) = charts.figure(1)
    charts.histograms(ax, {"a": np.r_[np.zeros(10), 5.0, np.nan], "b": np.full(4, 0.55)}, np.linspace(0, 1, 11))
    (a, b) = [p for p in ax.patches]
    va, vb = a.get_data().values, b.get_data().values
    np.testing.assert_allclose(va, np.r_[10 / 11, np.zeros(8), 1 / 11])          # 5.0 clipped into the last bin
    np.testing.assert_allclose(vb, np.eye(10)[5])
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["a (n=11, median 0)", "b (n=4, median 0.55)"]


def test_reliability_plots_the_bins_against_the_diagonal():
    fig, (ax,) = charts.figure(1)
    n = charts.reliability(ax, [{"mean_sigma": 0.02, "mean_abs_err": 0.03}, {"mean_sigma": 0.08, "mean_abs_err": 0.07},
                                {"mean_sigma": None, "mean_abs_err": None}])
    diag, pts = ax.get_lines()
    assert n == 2 and ax.get_xscale() == ax.get_yscale() == "log"
    np.testing.assert_allclose(pts.get_xydata(), [[0.02, 0.03], [0.08, 0.07]])
    np.testing.assert_allclose(diag.get_xdata(), diag.get_ydata())


def test_figure_grid_hides_unused_cells():
    fig, axes = charts.figure(4, cols=3)
    assert len(axes) == 4 and sum(a.get_visible() for a in fig.axes) == 4 and len(fig.axes) == 6
