"""Stage 1's section of the run report: how well the shape model reproduces cars from their crops (the
figures of ``manifest.json``'s metrics), its learning curves (``metrics.jsonl``) and its previews
(``previews/``), all written by :mod:`stage1_shape.driver`."""
from __future__ import annotations

from neurocs.reports.reporting import (ReportSection, SectionInput, add_pictures, artifact_link, figure_table, fmt,
                               learning_curves)

__all__ = ["section"]


def section(inp: SectionInput) -> ReportSection:
    s, root, assets = inp.stage, inp.root, inp.assets
    m = s.metrics
    ev, et, fin = m.get("eval_val") or {}, m.get("eval_train") or {}, m.get("final") or {}
    rows = [("occupancy IoU, held-out val cars", fmt(ev.get("mean_iou"), 3), "fraction"),
            ("NOCS error median / p90, val cars", f"{fmt(ev.get('nocs_median_cm'), 1)} / {fmt(ev.get('nocs_p90_cm'), 1)}"
             if ev else "–", "cm"),
            ("NOCS error median / p90, train cars", f"{fmt(et.get('nocs_median_cm'), 1)} / {fmt(et.get('nocs_p90_cm'), 1)}"
             if et else "–", "cm"),
            ("instances (high-quality for the bases)", f"{fmt(m.get('instances'))} ({fmt(m.get('hq_instances'))})"
             if "instances" in m else "–", "cars"),
            ("training steps", fmt(m.get("steps")), "steps"),
            ("training rays", fmt(m.get("train_rays_per_s"), 0), "rays/s"),
            ("final loss", fmt(fin.get("loss"), 4), "weighted sum")]
    lines = [f"## {inp.heading}", "",
             "How well the category shape model reproduces cars from their crops (mean of q(z|I)): the rendered "
             "silhouette against the GT mask, and the rendered NOCS against the exact NOCS (error × car size).", ""]
    lines += figure_table(rows) + [""]
    lines += [f"Artifact: {artifact_link(root, s)}; curves: {artifact_link(root, s, 'metrics.jsonl')}.", ""]
    recs = [r for r in s.jsonl("metrics.jsonl") if "loss" in r]
    if recs:
        terms = [k for k in ("occ", "rgb", "lidar", "depth", "kl", "prior") if any(k in r for r in recs)]
        fig = learning_curves(recs, "step", [("total loss", ["loss"], True), ("loss terms (unweighted)", terms, True),
                                             ("learning-rate factor", ["lr_factor"], False),
                                             ("training rays/s", ["rays_per_s"], False)])
        if fig is not None:
            lines += [f"![stage 1 learning curves]({assets.chart(fig, 'stage1_curves.png')})",
                      "*Stage-1 learning curves* (from metrics.jsonl)", ""]
    add_pictures(lines, assets, s, ["previews/*.png"], "Stage-1 preview: crop | mask | occupancy | RGB | NOCS | exact NOCS", 4)
    return ReportSection(lines)
