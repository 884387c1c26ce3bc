"""Stage 4 configuration: PnP, IoU score, scale fusion, KITTI result files, evaluation."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class Stage4Config:
    nocs_source: Literal["student", "oracle"] = "student"  # NOCS of the published results: the stage-3 student or the synthetic world's exact NOCS
    oracle_reference: bool = True  # on the synthetic world also solve with the exact NOCS (the upper bound) side by side
    splits: tuple[str, ...] = ("val",)  # splits to localize and evaluate
    fusion: bool = True  # scale fusion with the detector's direct depth: k = (d + t_z) / (2 t_z)
    use_score_head: bool = True  # score = predicted IoU x detector score (False: detector score only)
    tta_flip: bool = True  # average the student's prediction with that on the flipped crop
    fg_threshold: float = 0.5  # pixels with foreground probability above this are correspondences
    max_points: int = 1024  # at most this many correspondences per detection (subsampled)
    num_proposals: int = 64  # random-sample LM proposals per object
    points_per_proposal: int = 16  # points per proposal
    num_iter: int = 15  # LM iterations of the final refinement
    huber_delta: float = 0.01  # Huber threshold in normalized image units
    eval_protocol: Literal["python", "devkit"] = "python"  # evaluator semantics
    pictures: int = 4  # frames drawn with boxes and bird's-eye views
    primary: str = ""  # the variant published as results/ ("" = pnp_fusion if fusion else pnp; any variant name, e.g. hybrid_iou)
    hybrid_calibration_split: str = "train"  # split whose detector results calibrate hybrid_iou (the detector's expected IoU by depth) and pnp_fusion_ivw (the detector's error variances); "" = neither
    analysis: bool = True  # error analysis (analysis.json, analysis/*.png) and oracle swaps (swap_*) where GT labels exist
