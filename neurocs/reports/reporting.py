"""What a stage's section of the run report is made of (``runs/<name>/report.md``, :mod:`neurocs.reports.report`).

A stage's ``StageSpec.report`` takes a :class:`SectionInput` (its published artifact as a
:class:`StageData`, the run folder, the pictures folder, the figures of the sections before it) and returns
a :class:`ReportSection`: its markdown, the figures later sections read, its entries of ``summary.json``
and, for the stage that holds the run's result, the report's headline. The helpers below are the parts
the stages' sections share: a figure table with units, links into the run folder, pictures copied into
``report_assets/``, learning curves drawn from ``metrics.jsonl``. Every section is optional: a missing
file or key leaves its lines out.
"""
from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from neurocs.run.config import PipelineConfig

__all__ = ["StageData", "SectionInput", "ReportSection", "Assets", "read_json", "fmt", "figure_table",
           "artifact_link", "add_pictures", "learning_curves"]


@dataclass
class StageData:
    """One published stage artifact as the report sees it."""
    name: str
    key: str
    ran: bool
    path: Path | None
    manifest: dict = field(default_factory=dict)

    @property
    def metrics(self) -> dict:
        return self.manifest.get("metrics", {}) or {}

    def json(self, rel: str) -> Any:
        """A JSON file of the artifact, or None when absent or unreadable."""
        return read_json(self.path / rel) if self.path else None

    def jsonl(self, rel: str) -> list[dict]:
        if not self.path or not (self.path / rel).is_file():
            return []
        out = []
        for line in (self.path / rel).read_text().splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if isinstance(rec, dict):
                out.append(rec)
        return out


def read_json(p: Path) -> Any:
    """A JSON file's content, or None when it is absent or unreadable."""
    try:
        return json.loads(Path(p).read_text())
    except (OSError, ValueError):
        return None


def fmt(v, nd: int = 2, unit: str = "") -> str:
    """A figure as the report prints it: "–" for none or non-finite, an integer with thousands separators,
    else ``nd`` decimals."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return f"{int(v):,}{unit}"
    return f"{float(v):.{nd}f}{unit}"


class Assets:
    """Pictures copied (or charts drawn) into ``report_assets/``; links relative to the report."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.items: list[str] = []

    def copy(self, src: Path, name: str) -> str:
        dst = self.folder / name
        shutil.copy2(src, dst)
        self.items.append(name)
        return f"report_assets/{name}"

    def chart(self, fig, name: str) -> str:
        """Save a :mod:`neurocs.charts` figure as ``name`` (PNG) with its SVG beside it; the PNG's link."""
        from neurocs import charts
        for p in charts.save(fig, self.folder / name):
            self.items.append(p.name)
        return f"report_assets/{name}"


def add_pictures(lines: list[str], assets: Assets, stage: StageData, patterns, caption: str, limit: int = 6) -> int:
    """Copy the artifact's files matching ``patterns`` (at most ``limit``) into the report, each with its
    caption and origin; returns how many."""
    if not stage.path:
        return 0
    files = []
    for pat in patterns:
        files += [p for p in sorted(stage.path.glob(pat)) if p.is_file() and p not in files]
    for p in files[:limit]:
        rel = p.relative_to(stage.path)
        link = assets.copy(p, f"{stage.name}_{'_'.join(rel.parts)}")
        lines += [f"![{caption}: {rel}]({link})", f"*{caption}* — `{stage.name}/{stage.key}/{rel}`", ""]
    return len(files[:limit])


def artifact_link(root: Path, stage: StageData, rel: str = "") -> str:
    """A markdown link to the artifact folder (or its file ``rel``), relative to the run folder ``root``."""
    if not stage.path:
        return "–"
    target = stage.path / rel if rel else stage.path
    try:
        shown = target.relative_to(root)
    except ValueError:
        shown = target
    return f"[`{shown}`]({shown})"


def figure_table(rows: list[tuple[str, str, str]]) -> list[str]:
    """A ``figure | value | unit`` table of the rows (figure, value, unit) that have a value; [] if none has."""
    out = ["| figure | value | unit |", "|---|---|---|"]
    out += [f"| {a} | {b} | {c} |" for a, b, c in rows if b != "–"]
    return out if len(out) > 2 else []


def _series(records: list[dict], x_key: str, keys) -> dict[str, tuple[list, list]]:
    out = {}
    for k in keys:
        xs, ys = [], []
        for r in records:
            v = r.get(k)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and x_key in r:
                xs.append(float(r[x_key]))
                ys.append(float(v))
        if xs:
            out[k] = (xs, ys)
    return out


def learning_curves(records: list[dict], x_key: str, panels: list[tuple[str, list[str], bool]]):
    """One figure of small line charts from metrics.jsonl records: panels = [(title, keys, log_y)] -> a
    :mod:`neurocs.charts` figure (save it with :meth:`Assets.chart`), or None when no panel has data."""
    from neurocs import charts
    drawn = []
    for title, keys, log_y in panels:
        s = _series(records, x_key, keys)
        if s:
            drawn.append((title, s, log_y and not any(min(y) <= 0 for _, y in s.values())))
    if not drawn:
        return None
    fig, axes = charts.figure(len(drawn), panel_size=(3.6, 2.4))
    for ax, (title, s, log_y) in zip(axes, drawn):
        charts.line_chart(ax, s, title, x_key, "log" if log_y else "", log_y=log_y)
    return fig


@dataclass
class SectionInput:
    """What a stage's report section receives."""
    cfg: PipelineConfig             # the run's config
    stage: StageData                # the stage's published artifact
    heading: str                    # its section's heading: "Stage <number>: <title>"
    root: Path                      # the run folder (links are relative to it)
    assets: Assets                  # where its pictures are copied or drawn
    figures: dict = field(default_factory=dict)     # the figures of the sections before it (ReportSection.figures)


@dataclass
class ReportSection:
    """A stage's part of the report."""
    lines: list[str]                                            # its markdown, "## <heading>" first
    lead: bool = False              # it holds the run's result: placed first, right after the headline
    figures: dict = field(default_factory=dict)                 # figures later sections read, e.g. {"label_nocs_cm": 5.8}
    summary: dict = field(default_factory=dict)                 # its entries of summary.json, e.g. {"quality": ...}
    headline: list[str] = field(default_factory=list)           # lines under the report's "## Headline"
    headline_figures: dict = field(default_factory=dict)        # summary.json's "headline"
