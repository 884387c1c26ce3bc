"""Stage 3's part of the stage contract, kept here until ``stage3_student`` carries it itself (issue 26).

Stages 1, 2 and 4 carry their title, input check and report section on their ``StageSpec``; stage 3's
package was being changed elsewhere while the contract moved, so its three pieces wait here and
:func:`complete` puts them on its spec when the stages are discovered. To finish the move:
``git mv neurocs/pending_stage3.py stage3_student/report.py``, delete :func:`complete` and ``TITLE``,
set ``title="crop NOCS student", check_inputs=check_inputs, report=section`` on ``stage3_student``'s
``STAGE`` (``check_inputs`` beside its ``data_reads``), and drop the call in ``neurocs.pipeline.discover_stages``.

Nothing here imports the stage: it reads what stage 3 publishes (``manifest.json``'s metrics,
``metrics.jsonl``, its panels) and checks the paths it reads. It gives the later sections
``figures["student_nocs_cm"]``: the median NOCS error (cm) of the student against the exact NOCS on val.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from neurocs.reporting import (ReportSection, SectionInput, add_pictures, artifact_link, figure_table, fmt,
                               learning_curves)
from neurocs.stage import DataSource, StageSpec, kitti_root_problems, split_file_problems

__all__ = ["complete", "check_inputs", "section"]

NAME = "stage3_student"
TITLE = "crop NOCS student"


def complete(spec: StageSpec) -> StageSpec:
    """Stage 3's spec with its title, input check and report section (any other spec as it is)."""
    if spec.name != NAME or spec.report is not None:
        return spec
    return dataclasses.replace(spec, title=TITLE, check_inputs=check_inputs, report=section)


def check_inputs(cfg, data: DataSource) -> list[str]:
    """What stage 3 reads that is missing: the frames of the train and val splits, their lists and the
    pretrained backbone weights (``stage3.pretrained``)."""
    bad = kitti_root_problems(cfg, data) + split_file_problems(data, (cfg.dataset.train_split, cfg.dataset.val_split))
    if cfg.stage3.pretrained and not Path(cfg.stage3.pretrained).is_file():
        bad.append(f"{cfg.stage3.pretrained}: stage3.pretrained weights not found")
    return bad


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
        img = learning_curves(recs, "epoch", [
            ("training losses", [k for k in ("loss", "mask", "nocs", "score") if any(k in r for r in recs)], True),
            ("uncertainty NLL", ["unc"], False),
            ("val NOCS error median, cm", ["exact_nocs_err_cm_median", "labels_nocs_err_cm_median"], False),
            ("val mask IoU / score rho", ["exact_mask_iou", "exact_score_spearman"], False),
            ("learning rate", ["lr"], False), ("crops/s", ["crops_per_s"], False)])
        if img is not None:
            lines += [f"![stage 3 learning curves]({assets.draw(img, 'stage3_curves.png')})",
                      "*Stage-3 learning curves* (from metrics.jsonl; validation every `stage3.val_every` epochs)", ""]
    add_pictures(lines, assets, s, ["panels*.png", "panels/*.png", "pictures/*.png"],
                 "Student NOCS next to its labels", 4)
    v = m.get("exact_nocs_err_cm_median")
    return ReportSection(lines, figures={"student_nocs_cm": float(v) if isinstance(v, (int, float)) else None})
