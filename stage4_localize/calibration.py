"""Stage 4's calibrations: what is measured where the detector and the student's PnP did not train, and how
it is applied to the detections of an evaluated split (pure functions; the driver measures them).

* ``hybrid_iou`` / ``base_rescored``: the detector's mean 3D IoU of its true positives per depth bin
  (:func:`detector_iou_profile`), read at each detection's own depth (:func:`expected_detector_iou`).
* ``pnp_fusion_ivw``: per fused parameter (:data:`FUSION_PARAMS`: relative depth, the two tangents of
  camera 2's viewing ray, :func:`viewing_angles`, and yaw) and detector-depth bin the robust mean square of
  the errors (:func:`error_variance_profile`, ``median(e^2) / median(chi2_1)``), read at each detection's
  depth (:func:`variance_at`); the student's PnP on the train frames stage 3 held out, the detector
  cross-fitted on the evaluated split (:func:`calibrate_detector`) or on a named split.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from neurocs import geometry as geo
from neurocs.utils.seeds import crossfit_halves
from neurocs.run.stage import StageContext
from stage4_localize.matching import GTMatch, box_errors

__all__ = ["DEPTH_BINS", "FUSION_PARAMS", "CHI2_1_MEDIAN", "MIN_BIN", "detector_iou_profile", "expected_detector_iou",
           "viewing_angles", "fusion_errors", "robust_mean_square", "error_variance_profile", "variance_at",
           "DetectorCalibration", "detector_profiles", "calibrate_detector"]

DEPTH_BINS = (0.0, 20.0, 40.0, np.inf)          # metres: the calibration's depth bins (the analysis': GT centre depth)


# ------------------------------------------------------------------------ hybrid: detector's expected IoU

def detector_iou_profile(depth: np.ndarray, iou: np.ndarray, bins=DEPTH_BINS) -> dict:
    """Mean 3D IoU of the detector's true positives per depth bin (the calibration of the hybrid rule):
    depth [M] the detector's own depth d of matched detections, iou [M] their 3D IoU with GT.
    Returns {"edges": [...], "mean_iou": [...], "n": [...]}; an empty bin takes the overall mean."""
    depth, iou = np.asarray(depth, np.float64), np.asarray(iou, np.float64)
    ok = np.isfinite(depth) & np.isfinite(iou)
    overall = float(iou[ok].mean()) if ok.any() else 0.0
    mean, n = [], []
    for lo, hi in zip(bins[:-1], bins[1:]):
        s = ok & (depth >= lo) & (depth < hi)
        n.append(int(s.sum()))
        mean.append(float(iou[s].mean()) if s.sum() >= 5 else overall)
    return {"edges": [float(b) for b in bins], "mean_iou": mean, "n": n, "overall": overall}


def expected_detector_iou(profile: dict, depth: np.ndarray) -> np.ndarray:
    """The detector's expected IoU at its own depth d (a step function of the profile's bins)."""
    edges = np.asarray(profile["edges"], np.float64)
    k = np.clip(np.searchsorted(edges, np.asarray(depth, np.float64), side="right") - 1, 0, len(edges) - 2)
    return np.asarray(profile["mean_iou"], np.float64)[k]

# ------------------------------------------------------- pnp_fusion_ivw: calibrated error variances

FUSION_PARAMS = ("depth_rel", "angle_x", "angle_y", "yaw")   # what pnp_fusion_ivw fuses, one variance each
CHI2_1_MEDIAN = 0.454936423119572                          # median of a chi-square with 1 degree of freedom
MIN_BIN = 10                                                # fewer calibration errors in a bin: the pooled value

def viewing_angles(center: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[N, 2] tangents of camera 2's viewing ray to the box centres, ((x + b_x) / (z + b_z), (y + b_y) / (z + b_z))."""
    c = np.asarray(center, np.float64) + np.asarray(b, np.float64)
    return c[:, :2] / c[:, 2:3]


def fusion_errors(center: np.ndarray, yaw: np.ndarray, b: np.ndarray, gt: GTMatch) -> dict[str, np.ndarray]:
    """Signed per-detection errors of the parameters that pnp_fusion_ivw fuses (NaN where unmatched):
    ``depth_rel`` (z - z_gt) / z_gt, ``angle_x`` / ``angle_y`` the viewing-ray tangents minus the GT's,
    ``yaw`` wrap(yaw - yaw_gt) in radians."""
    N = len(yaw)
    out = {k: np.full(N, np.nan) for k in FUSION_PARAMS}
    m = gt.matched & np.isfinite(center).all(1) & np.isfinite(yaw)
    if not m.any():
        return out
    out["depth_rel"][m] = (center[m, 2] - gt.center[m, 2]) / gt.center[m, 2]
    d = viewing_angles(center[m], b[m]) - viewing_angles(gt.center[m], b[m])
    out["angle_x"][m], out["angle_y"][m] = d[:, 0], d[:, 1]
    out["yaw"][m] = geo.wrap_angle(yaw[m] - gt.yaw[m])
    return out


def robust_mean_square(e: np.ndarray) -> float:
    """median(e^2) / median(chi2_1): the mean square of a Gaussian error (bias included), robust to the
    outliers (flips, wrong instances) a plain mean square would be dominated by. NaN if e is empty."""
    e = np.asarray(e, np.float64)
    e = e[np.isfinite(e)]
    return float(np.median(e ** 2) / CHI2_1_MEDIAN) if len(e) else float("nan")


def error_variance_profile(depth: np.ndarray, errors: dict[str, np.ndarray], bins=DEPTH_BINS,
                           min_n: int = MIN_BIN) -> dict:
    """Per fused parameter and depth bin (``depth``: the *detector's* depth of each calibration detection, the
    quantity known at test time) the robust mean square of the errors; a bin with fewer than ``min_n``
    errors takes the pooled value. {"edges", "n": [...], "variance": {param: [...]}, "pooled": {param: v}}."""
    depth = np.asarray(depth, np.float64)
    out = {"edges": [float(x) for x in bins], "n": [], "variance": {}, "pooled": {}}
    for p in FUSION_PARAMS:
        e = np.asarray(errors[p], np.float64)
        ok = np.isfinite(e) & np.isfinite(depth)
        pooled = robust_mean_square(e[ok])
        out["pooled"][p] = pooled
        vals, ns = [], []
        for lo, hi in zip(bins[:-1], bins[1:]):
            s = ok & (depth >= lo) & (depth < hi)
            ns.append(int(s.sum()))
            vals.append(robust_mean_square(e[s]) if s.sum() >= min_n else pooled)
        out["variance"][p] = vals
        out["n"] = ns
    return out


def variance_at(profile: dict, depth: np.ndarray) -> dict[str, np.ndarray]:
    """Each fused parameter's calibrated variance at the detector's depth (a step function of the bins)."""
    edges = np.asarray(profile["edges"], np.float64)
    k = np.clip(np.searchsorted(edges, np.asarray(depth, np.float64), side="right") - 1, 0, len(edges) - 2)
    return {p: np.asarray(profile["variance"][p], np.float64)[k] for p in FUSION_PARAMS}

# ------------------------------------------------------------------ applied to an evaluated split

@dataclass
class DetectorCalibration:
    """The detector's calibration as applied to the detections of one evaluated split (per detection)."""
    variance: dict                  # FUSION_PARAMS -> [N] the detector's error variance at its depth
    expected_iou: np.ndarray        # [N] the detector's expected 3D IoU at its depth (hybrid_iou's rule)
    source: str                     # where it was measured, in words (variant descriptions)
    record: dict                    # the profiles, for the stage's metrics
    half: np.ndarray | None = None  # [N] 0 / 1 the cross-fitting half of each detection's frame (None: a split)


def detector_profiles(sd, gt: GTMatch, sel: np.ndarray | None = None) -> dict:
    """The detector's mean 3D IoU of its true positives per depth bin (hybrid_iou's rule) and its error
    variance profile (pnp_fusion_ivw) over the detections ``sel`` (all when None) of the split's
    detections ``sd`` (:class:`stage4_localize.sources.SplitDetections`)."""
    sel = np.ones(len(sd.frame_of), bool) if sel is None else sel
    e = box_errors(sd.base_center, sd.dims, sd.base_ry, gt)
    m = gt.matched & sel
    prof = detector_iou_profile(sd.depth[m], e["iou3d"][m])
    err = {k: np.where(sel, v, np.nan) for k, v in fusion_errors(sd.base_center, sd.base_ry, sd.b, gt).items()}
    prof["fusion_profile"] = error_variance_profile(sd.depth, err)
    prof["detections"] = int(sel.sum())
    return prof


def calibrate_detector(ctx: StageContext, split_profile: dict | None, sd, gt: GTMatch | None,
                       split: str) -> DetectorCalibration | None:
    """The detector's calibration for the detections of the evaluated ``split``. ``crossfit``: the split's
    frames in two seeded halves (``neurocs.utils.seeds.crossfit_halves``), each half's detections calibrated on the
    other half's errors -- frames the detector did not train on, and never the frames a calibration is
    applied to; a split name: that split's profiles ``split_profile`` (measured once per run, None when it
    could not be)."""
    mode = ctx.section.detector_calibration
    if not mode:
        return None
    if mode != "crossfit":
        prof = split_profile
        if prof is None:
            return None
        return DetectorCalibration(variance_at(prof["fusion_profile"], sd.depth),
                                   expected_detector_iou(prof, sd.depth), f"{prof['split']} (detector)", prof)
    if gt is None:
        warnings.warn(f"stage4: hybrid_iou and pnp_fusion_ivw disabled on {split}: detector_calibration = "
                      f"crossfit needs the split's labels")
        return None
    frame_half = crossfit_halves(ctx.cfg.run.seed, sd.frame_ids)
    half = frame_half[sd.frame_of] if len(sd.frame_of) else np.zeros(0, np.int64)
    profs = [detector_profiles(sd, gt, half == h) for h in (0, 1)]
    if not all(np.isfinite(v).all() for pr in profs for v in pr["fusion_profile"]["variance"].values()):
        warnings.warn(f"stage4: hybrid_iou and pnp_fusion_ivw disabled on {split}: a cross-fitting half has no "
                      f"detection matched to a GT car to calibrate the other on")
        return None
    other = [profs[1], profs[0]]                     # half h is calibrated on the other half
    var = {p: np.where(half == 0, variance_at(other[0]["fusion_profile"], sd.depth)[p],
                       variance_at(other[1]["fusion_profile"], sd.depth)[p]) for p in FUSION_PARAMS}
    exp_iou = np.where(half == 0, expected_detector_iou(other[0], sd.depth),
                       expected_detector_iou(other[1], sd.depth))
    record = {"mode": "crossfit", "split": split, "frames": [int((frame_half == h).sum()) for h in (0, 1)],
              "halves": profs}
    return DetectorCalibration(var, exp_iou, f"the other half of {split} (detector, cross-fitted)", record, half)
