"""Stage 2's section of the run report: the quality of the labels against the exact NOCS
(``quality.json`` and its pictures, written by :mod:`stage2_labels.quality`) and the rendering throughput.

It gives the later sections ``figures["label_nocs_cm"]``: the median NOCS error (cm) of the rendered
labels of the train split (None without exact NOCS)."""
from __future__ import annotations

from typing import Any

from neurocs.reports.reporting import ReportSection, SectionInput, add_pictures, artifact_link, fmt

__all__ = ["section"]


def _quality_all(quality: Any, split: str, source: str) -> dict | None:
    try:
        return quality[split]["buckets"]["all"]["sources"][source]
    except (KeyError, TypeError):
        return None


def section(inp: SectionInput) -> ReportSection:
    s, root, assets = inp.stage, inp.root, inp.assets
    q = s.json("quality.json")
    lines = [f"## {inp.heading}", "",
             "The label quality: the labels the student learns from, against the exact NOCS of the synthetic world (NOCS error × car "
             "size, all cars of the split); coverage = share of GT-mask pixels that get a label.", ""]
    label_cm = None
    if isinstance(q, dict):
        rows = ["| split | source | median cm | p90 cm | coverage % |", "|---|---|---|---|---|"]
        for split in q:
            for src in ("rendered", "lidar", "depth"):
                x = _quality_all(q, split, src)
                if x:
                    cov = x.get("coverage")
                    rows.append(f"| {split} | {src} | {fmt(x.get('median_cm'), 1)} | {fmt(x.get('p90_cm'), 1)} | "
                                f"{fmt(None if cov is None else 100 * cov, 1)} |")
        if len(rows) > 2:
            lines += rows + [""]
        r = _quality_all(q, inp.cfg.dataset.train_split, "rendered")
        label_cm = r.get("median_cm") if r else None
    sp = s.metrics.get("splits") or {}
    if sp:
        lines += ["Rendered " + ", ".join(f"{k}: {fmt(v.get('instances'))} instances ({fmt(v.get('instances_per_s'), 1)}/s)"
                                        for k, v in sp.items() if isinstance(v, dict)) + ".", ""]
    lines += [f"Artifact: {artifact_link(root, s)}; full table: {artifact_link(root, s, 'quality.json')}.", ""]
    add_pictures(lines, assets, s, ["quality_*.png", "panels/*.png"],
                 "Stage-2 labels next to the exact NOCS: crop | GT mask | label NOCS | exact NOCS | error", 4)
    return ReportSection(lines, figures={"label_nocs_cm": label_cm}, summary={"quality": q})
