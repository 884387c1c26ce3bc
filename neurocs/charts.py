"""Every chart of the project, drawn with matplotlib (Agg, no display): one palette, one style, a PNG for
the report and an SVG (vector, for a paper) beside it.

A chart is built on axes (:func:`figure` gives a grid of them) by one of the drawing functions —
:func:`line_chart`, :func:`histograms`, :func:`reliability`, :func:`pr_curves` — and written by
:func:`save` (``x.png`` and ``x.svg``, each written to a temporary name and renamed, so a killed run
leaves no half-written chart). :func:`to_rgb` gives the pixels instead (an image to tile or test).

Palette: Okabe & Ito's eight colours (distinguishable with the common colour-vision deficiencies), in
order; KITTI's difficulties keep one colour each (:data:`DIFFICULTY_COLORS`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from neurocs.utils.atomic import atomic_path

__all__ = ["PALETTE", "DIFFICULTY_COLORS", "figure", "save", "to_rgb", "line_chart", "histograms",
           "reliability", "pr_curves", "VECTOR_SUFFIX"]

PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000")
DIFFICULTY_COLORS = {"easy": PALETTE[2], "moderate": PALETTE[0], "hard": PALETTE[1]}
VECTOR_SUFFIX = ".svg"
_STYLE = {"font.size": 8, "axes.titlesize": 8.5, "axes.labelsize": 8, "legend.fontsize": 7, "xtick.labelsize": 7,
          "ytick.labelsize": 7, "axes.grid": True, "axes.axisbelow": True, "grid.color": "#e6e6e6", "grid.linewidth": 0.6,
          "figure.dpi": 110, "savefig.dpi": 110, "svg.hashsalt": "neurocs",
          "svg.fonttype": "none", "lines.linewidth": 1.4}


def _plt():
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from cycler import cycler
    return plt, cycler


def _styled(fn):
    """Run ``fn`` inside the project's style (matplotlib's rc settings are left as they were after it)."""
    import functools

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        plt, cycler = _plt()
        with plt.rc_context(dict(_STYLE, **{"axes.prop_cycle": cycler(color=list(PALETTE))})):
            return fn(*a, **kw)
    return wrapper


@_styled
def figure(panels: int = 1, cols: int | None = None, panel_size=(4.2, 2.7)):
    """A figure of ``panels`` axes in rows of ``cols`` (default: up to 3) -> (fig, [axes]); unused cells hidden."""
    plt, _ = _plt()
    panels = max(int(panels), 1)
    cols = min(panels, 3) if cols is None else max(int(cols), 1)
    rows = -(-panels // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(panel_size[0] * cols, panel_size[1] * rows), squeeze=False)
    flat = list(axes.ravel())
    for ax in flat[panels:]:
        ax.set_visible(False)
    return fig, flat[:panels]


def _atomic(fig, path: Path, **kw) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix[1:], **kw)


@_styled
def save(fig, path) -> list[Path]:
    """Write ``path`` (PNG) and the same chart as SVG beside it; closes the figure. -> [png, svg]."""
    plt, _ = _plt()
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"charts.save: {path} must end in .png (the SVG is written beside it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    vec = path.with_suffix(VECTOR_SUFFIX)
    try:
        fig.tight_layout()
        _atomic(fig, path)
        _atomic(fig, vec, metadata={"Date": None})
    finally:
        plt.close(fig)
    return [path, vec]


@_styled
def to_rgb(fig) -> np.ndarray:
    """The figure's pixels, RGB uint8 [H, W, 3]; closes the figure."""
    plt, _ = _plt()
    try:
        fig.tight_layout()
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    finally:
        plt.close(fig)


@_styled
def line_chart(ax, series: dict, title: str = "", xlabel: str = "", ylabel: str = "", log_y: bool = False) -> int:
    """Lines of ``series`` = {name: (x [N], y [N])} on ``ax``; non-finite points are skipped (and non-positive
    ones with ``log_y``); a single point is a marker. -> the number of series drawn ("no data" when 0)."""
    n = 0
    for k, (name, (xs, ys)) in enumerate(series.items()):
        xs, ys = np.asarray(xs, np.float64).ravel(), np.asarray(ys, np.float64).ravel()
        if xs.shape != ys.shape:
            raise ValueError(f"line_chart {title!r}: series {name!r} has {xs.size} x and {ys.size} y values")
        ok = np.isfinite(xs) & np.isfinite(ys) & ((ys > 0) if log_y else True)
        if ok.any():
            ax.plot(xs[ok], ys[ok], marker="o" if ok.sum() == 1 else None, markersize=3,
                    color=PALETTE[k % len(PALETTE)], label=str(name))
            n += 1
    if log_y and n:
        ax.set_yscale("log")
    _decorate(ax, title, xlabel, ylabel, n)
    return n


def _plain_log_ticks(axis) -> None:
    """Tick labels of a log axis as plain numbers (20, 15, 0.03), not powers of ten; minor ticks labelled
    only where the axis spans less than a decade (otherwise the decades are enough)."""
    from matplotlib.ticker import FuncFormatter, NullFormatter
    fmt = FuncFormatter(lambda v, _: f"{v:g}")
    lo, hi = sorted(axis.get_view_interval())
    axis.set_major_formatter(fmt)
    axis.set_minor_formatter(fmt if lo > 0 and hi / lo < 10 else NullFormatter())


def _decorate(ax, title, xlabel, ylabel, n):
    ax.set_title(title, loc="left")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    for axis, scale in ((ax.xaxis, ax.get_xscale()), (ax.yaxis, ax.get_yscale())):
        if scale == "log":
            _plain_log_ticks(axis)
    if n:
        ax.legend(loc="best", frameon=True, framealpha=0.85, edgecolor="none")
    else:
        ax.text(0.5, 0.5, "no data", ha="center", va="center", color="#777777", transform=ax.transAxes)


@_styled
def histograms(ax, series: dict, edges, title: str = "", xlabel: str = "") -> int:
    """Overlaid normalized histograms (step lines, one colour per series, legend with n and median) of
    ``series`` = {name: values}; values outside the edges are clipped into the first / last bin."""
    edges = np.asarray(edges, np.float64)
    n = 0
    for k, (name, v) in enumerate(series.items()):
        v = np.asarray(v, np.float64)
        v = v[np.isfinite(v)]
        h = np.histogram(np.clip(v, edges[0], edges[-1]), edges)[0].astype(np.float64)
        h = h / max(h.sum(), 1.0)
        med = f"{np.median(v):.3g}" if len(v) else "-"
        ax.stairs(h, edges, color=PALETTE[k % len(PALETTE)], linewidth=1.0 if k == 0 else 1.6,
                  label=f"{name} (n={len(v)}, median {med})")
        n += 1
    ax.set_xlim(edges[0], edges[-1])
    ax.set_ylim(bottom=0)
    _decorate(ax, title, xlabel, "fraction", n)
    return n


@_styled
def reliability(ax, rel: list[dict], title: str = "") -> int:
    """Mean |NOCS error| against the mean predicted sigma per sigma bin, log-log, with the diagonal (for a
    Laplace scale the calibrated mean error equals it). rel: [{"mean_sigma", "mean_abs_err"}, ...]."""
    pts = np.array([(r["mean_sigma"], r["mean_abs_err"]) for r in rel
                    if r.get("mean_sigma") and r.get("mean_abs_err")], np.float64).reshape(-1, 2)
    lo, hi = 0.005, 0.5
    ax.plot([lo, hi], [lo, hi], color="#bbbbbb", linewidth=0.8, label="calibrated")
    if len(pts):
        ax.plot(pts[:, 0], pts[:, 1], marker="o", markersize=3.5, color=PALETTE[0], label="student")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    _decorate(ax, title, "predicted sigma (NOCS units)", "mean |NOCS error|", 1 + int(len(pts) > 0))
    return len(pts)


@_styled
def pr_curves(result, metrics, groups, difficulties=("easy", "moderate", "hard")):
    """KITTI's precision (orientation similarity for aos) against recall at its 40 recall steps: one panel
    per metric (columns) and overlap set (rows), Easy / Moderate / Hard with their AP40 in the legend.
    result: :class:`neurocs.evaluation.EvalResult` -> the figure."""
    fig, axes = figure(len(groups) * len(metrics), cols=len(metrics), panel_size=(3.2, 2.7))
    for r, g in enumerate(groups):
        for c, m in enumerate(metrics):
            ax = axes[r * len(metrics) + c]
            for d in difficulties:
                y = np.asarray(result.curves[g][m][d]["precision"], np.float64)
                x = np.linspace(0.0, 1.0, len(y))
                ok = np.isfinite(y)
                ax.plot(x[ok], np.clip(y[ok], 0, 1), color=DIFFICULTY_COLORS[d],
                        label=f"{d[0].upper()}: AP40 {result.ap40[g][m][d]:.2f}")
            mo = result.min_overlaps.get(g, {}).get("bbox" if m == "aos" else m, float("nan"))
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1.02)
            _decorate(ax, f"{result.current_class} {m} @ IoU {mo:.2f}", "recall", "OS" if m == "aos" else "precision", 1)
    return fig
