"""Stage 3's report section: what the student's artifact says (its manifest's metrics, ``metrics.jsonl``,
its panels), placed in the run's report through ``STAGE.report``.

It gives the later sections ``figures["student_nocs_cm"]``: the median NOCS error (cm) of the student against
the exact NOCS on val.
"""
from __future__ import annotations

from neurocs.reports.reporting import (ReportSection, SectionInput, add_pictures, artifact_link, figure_table, fmt,
                               learning_curves)
__all__ = ["section"]


def section(inp: SectionInput) -> ReportSection:
    s, root, assets = inp.stage, inp.root, inp.assets
    m = s.metrics
    lines = [f"## {inp.heading}", "",
             "The student's NOCS on the val split's GT boxes: against the exact NOCS (`exact_`) and against the "
             "stage-2 labels (`labels_`); the score head's rank correlation with the true 3D IoU of its PnP box.", ""]
    rows = [("NOCS error median / p90 vs exact NOCS, val",
             f"{fmt(m.get('exact_nocs_err_cm_median'), 1)} / {fmt(m.get('exact_nocs_err_cm_p90'), 1)}"
             if "exact_nocs_err_cm_median" in m else "–", "cm"),
            ("NOCS error median / p90 vs labels, val",
             f"{fmt(m.get('labels_nocs_err_cm_median'), 1)} / {fmt(m.get('labels_nocs_err_cm_p90'), 1)}"
             if "labels_nocs_err_cm_median" in m else "–", "cm"),
            ("mask IoU, val", fmt(m.get("exact_mask_iou", m.get("labels_mask_iou")), 3), "fraction"),
            ("score Spearman with true IoU, val", fmt(m.get("exact_score_spearman", m.get("labels_score_spearman")), 3),
             "rank corr."),
            ("training crops / epochs", f"{fmt(m.get('train_instances'))} / {fmt(m.get('epochs'))}"
             if "epochs" in m else "–", "crops / epochs"),
            ("training throughput (last epoch)", fmt(m.get("crops_per_s"), 1), "crops/s"),
            ("final training loss", fmt(m.get("loss"), 4), "weighted sum")]
    lines += figure_table(rows) + [""]
    lines += [f"Artifact: {artifact_link(root, s)}; curves: {artifact_link(root, s, 'metrics.jsonl')}.", ""]
    recs = s.jsonl("metrics.jsonl")
    if recs:
        fig = learning_curves(recs, "epoch", [
            ("training losses", [k for k in ("loss", "mask", "nocs", "score") if any(k in r for r in recs)], True),
            ("uncertainty NLL", ["unc"], False),
            ("val NOCS error median, cm", ["exact_nocs_err_cm_median", "labels_nocs_err_cm_median"], False),
            ("val mask IoU / score rho", ["exact_mask_iou", "exact_score_spearman"], False),
            ("learning rate", ["lr"], False), ("crops/s", ["crops_per_s"], False)])
        if fig is not None:
            lines += [f"![stage 3 learning curves]({assets.chart(fig, 'stage3_curves.png')})",
                      "*Stage-3 learning curves* (from metrics.jsonl; validation every `stage3.val_every` epochs)", ""]
    add_pictures(lines, assets, s, ["panels*.png", "panels/*.png", "pictures/*.png"],
                 "Student NOCS next to its labels", 4)
    v = m.get("exact_nocs_err_cm_median")
    return ReportSection(lines, figures={"student_nocs_cm": float(v) if isinstance(v, (int, float)) else None})
