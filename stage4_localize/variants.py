"""Stage 4 variants: per-detection boxes of every result variant, each with honest counts (pure functions).

A variant is one box (centre, size, yaw) and one score for every detection of a split, plus ``own`` [N]:
True where the variant gives its own box, False where the detection keeps the base detector's row. Every
variant states how many detections took its own box and how many kept the detector's, and why
(:func:`counts`). The names:

``base``                 the base detector's rows.
``pnp``                  the PnP box (detector size) for every detection that has a PnP solution; only true
                         failures (no correspondences, non-finite, behind the camera or beyond 200 m) keep the detector's
                         row. Score: predicted IoU x detector score (student with score head), else the
                         detector's.
``pnp_fusion``           ``pnp`` + scale fusion with the detector's direct depth (paper: 50/50).
``hybrid_iou``           a *selection*, named as such: the ``pnp_fusion`` box where the student's predicted
                         IoU exceeds the detector's expected IoU at its depth (measured on a calibration
                         split of the detector's own results), the detector's box elsewhere; every row
                         scored by its expected IoU x detector score.
``pnp_fusion_ivw``       every parameter (depth, viewing ray, yaw) of the pnp box fused with the detector's
                         by inverse variances calibrated on held-out data (the student's PnP on the train
                         frames stage 3 held out, the detector on its calibration split); a 3-sigma gate
                         keeps the detector's value where the two disagree. Score: as ``pnp``.
``base_student_score``   the detector's boxes with ``pnp``'s score: the student's score alone (what
                         ``pnp_fusion_ivw`` gains over it is the PnP's contribution to the boxes).
``base_rescored``        the detector's boxes scored by their expected IoU x detector score: the hybrid's
                         rescoring alone, without any PnP box (what ``hybrid_iou`` gains over it is the
                         PnP's contribution).
``base_pnp_yaw``         the detector's box with the PnP's yaw (where solved).
``swap_*``               oracle swaps (need GT labels): one component replaced by the truth at a time, to
                         measure what each is worth; never results to publish.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from neurocs import geometry as geo
from stage4_localize import localize as L
from stage4_localize.calibration import FUSION_PARAMS, viewing_angles


@dataclass
class Variant:
    """One result variant over the N detections of a split (numpy, float64)."""
    center: np.ndarray       # [N, 3] box centre, camera frame
    dims: np.ndarray         # [N, 3] h w l
    yaw: np.ndarray          # [N]
    score: np.ndarray        # [N]
    own: np.ndarray          # [N] bool: the variant's own box (False: the detector's box)
    why: np.ndarray          # [N] int Status: why a detection kept the detector's box (SOLVED where own)
    description: str = ""
    oracle: bool = False     # uses ground truth: a measurement, not a result
    extra: dict = field(default_factory=dict)


@dataclass
class Base:
    """The detector's boxes of a split (flat, detection order) and which rows are in the evaluated classes."""
    center: np.ndarray       # [N, 3]
    dims: np.ndarray         # [N, 3] h w l
    yaw: np.ndarray          # [N]
    score: np.ndarray        # [N]
    depth: np.ndarray        # [N] the detector's direct depth d (location z)
    b: np.ndarray            # [N, 3] camera-2 offset
    in_class: np.ndarray     # [N] bool


def base_variant(base: Base) -> Variant:
    N = len(base.yaw)
    why = np.where(base.in_class, int(L.Status.SOLVED), int(L.OTHER_CLASS))
    return Variant(base.center.copy(), base.dims.copy(), base.yaw.copy(), base.score.copy(), np.zeros(N, bool),
                   why, "the base detector's rows")


def _take(base: Base, own: np.ndarray, center, dims, yaw, score, why, description, oracle=False, **extra) -> Variant:
    own = np.asarray(own, bool)
    pick = lambda a, b: np.where(own.reshape(-1, *([1] * (np.ndim(a) - 1))), a, b)
    return Variant(pick(center, base.center), pick(dims, base.dims), pick(yaw, base.yaw),
                   np.asarray(score, np.float64), own, np.where(own, int(L.Status.SOLVED), why), description,
                   oracle, dict(extra))


def pnp_variant(base: Base, sol: L.SolveOutput, score: np.ndarray, description: str) -> Variant:
    """The PnP box (detector size) wherever the PnP has a solution."""
    ok = sol.status == L.SOLVED
    sc = np.where(ok, score, base.score)
    return _take(base, ok, sol.center, base.dims, sol.yaw, sc, sol.status, description)


def fusion_variant(base: Base, v: Variant, description: str) -> Variant:
    """Scale fusion of a variant's own boxes with the detector's direct depth (localize.scale_fusion)."""
    c, d, k = L.scale_fusion(np.where(v.own[:, None], v.center, base.center), base.dims, base.depth, base.b)
    out = _take(base, v.own, c, d, v.yaw, v.score, v.why, description, v.oracle)
    out.extra["k"] = np.where(v.own, k, np.nan)
    return out


GATE_SIGMA = 3.0   # pnp_fusion_ivw: a parameter whose PnP and detector values differ by more than this many
                   # combined standard deviations keeps the detector's value (a chi-square gate, counted)


def ivw_fusion_variant(base: Base, pnp: Variant, var_det: dict, var_pnp: dict, calibration: str,
                       gate: float = GATE_SIGMA) -> Variant:
    """``pnp_fusion_ivw``: per detection with a PnP box, each of depth, the two viewing-ray tangents and yaw
    is the inverse-variance weighted mean of the PnP's and the detector's value, ``w_pnp = v_det / (v_det +
    v_pnp)``, with variances calibrated on held-out data (``var_*``: calibration.variance_at, [N] per parameter;
    depth as relative error). Where the two differ by more than ``gate`` combined standard deviations (e.g.
    a flipped yaw) the parameter keeps the detector's value. Size: the detector's. Score: the PnP variant's."""
    own = pnp.own
    zd, zp = base.center[:, 2], np.where(own, pnp.center[:, 2], base.center[:, 2])
    ad, ap = viewing_angles(base.center, base.b), viewing_angles(np.where(own[:, None], pnp.center, base.center), base.b)
    dyaw = np.where(own, geo.wrap_angle(pnp.yaw - base.yaw), 0.0)
    diff = {"depth_rel": (zp - zd) / zd, "angle_x": ap[:, 0] - ad[:, 0], "angle_y": ap[:, 1] - ad[:, 1], "yaw": dyaw}
    w, gated = {}, {}
    for p in FUSION_PARAMS:
        vd, vp = np.asarray(var_det[p], np.float64), np.asarray(var_pnp[p], np.float64)
        wp = vd / (vd + vp)
        far = np.abs(diff[p]) > gate * np.sqrt(vd + vp)
        w[p] = np.where(own & ~far & np.isfinite(wp), wp, 0.0)
        gated[p] = int((own & base.in_class & far).sum())
    z = zd * (1.0 + w["depth_rel"] * diff["depth_rel"])
    tx = ad[:, 0] + w["angle_x"] * diff["angle_x"]
    ty = ad[:, 1] + w["angle_y"] * diff["angle_y"]
    zc = z + base.b[:, 2]
    center = np.stack([tx * zc - base.b[:, 0], ty * zc - base.b[:, 1], z], -1)
    yaw = geo.wrap_angle(base.yaw + w["yaw"] * dyaw)
    sel = own & base.in_class
    summary = {"mean_pnp_weight": {p: round(float(w[p][sel].mean()), 4) if sel.any() else None for p in FUSION_PARAMS},
               "gated": gated, "gate_sigma": gate, "calibration": calibration}
    return _take(base, own, center, base.dims, yaw, pnp.score, pnp.why,
                 f"pnp and the detector's box fused per parameter (depth, viewing ray, yaw) by inverse variances "
                 f"calibrated on {calibration}; {gate:g}-sigma gate", summary=summary)


def base_student_score_variant(base: Base, pnp: Variant) -> Variant:
    """The detector's boxes with the score of the PnP variant (the student's predicted IoU x detector score
    where solved): what the student's score alone is worth, without any PnP box."""
    v = base_variant(base)
    v.score = np.asarray(pnp.score, np.float64).copy()
    v.description = "the detector's boxes scored like pnp (student's predicted IoU x detector score): the score alone"
    return v


def hybrid_variant(base: Base, fused: Variant, pred_iou: np.ndarray, expected_iou: np.ndarray,
                   calibration: str) -> Variant:
    """``hybrid_iou``: the fused PnP box where predicted IoU > the detector's expected IoU, else the
    detector's box; score = the chosen box's expected IoU x detector score."""
    take = fused.own & (pred_iou > expected_iou)
    score = np.where(take, pred_iou, expected_iou) * base.score
    why = np.where(fused.own & ~take, int(L.Status.NOT_SELECTED), fused.why)
    v = _take(base, take, fused.center, fused.dims, fused.yaw, score, why,
              f"pnp_fusion where the student's predicted IoU > the detector's expected IoU at its depth "
              f"(calibrated on {calibration}), else the detector's box")
    return v


def base_rescored_variant(base: Base, expected_iou: np.ndarray, calibration: str) -> Variant:
    v = base_variant(base)
    v.score = expected_iou * base.score
    v.description = f"the detector's boxes scored by their expected IoU at their depth (calibrated on {calibration})"
    return v


def base_pnp_yaw_variant(base: Base, sol: L.SolveOutput) -> Variant:
    ok = sol.status == L.SOLVED
    return _take(base, ok, base.center, base.dims, sol.yaw, base.score, sol.status,
                 "the detector's box with the PnP's yaw where solved")


def _along_ray(center: np.ndarray, b: np.ndarray, z_new: np.ndarray) -> np.ndarray:
    """Move box centres along camera 2's viewing ray to centre depth z_new (projection of the centre kept)."""
    k = (z_new + b[:, 2]) / (center[:, 2] + b[:, 2])
    return k[:, None] * (center + b) - b


def swap_variants(base: Base, pnp: Variant, fused: Variant, gt, true_iou_fused: np.ndarray) -> dict[str, Variant]:
    """Oracle swaps: the truth for one component at a time on detections matched to GT (``gt``:
    matching.GTMatch); unmatched detections keep the variant's own values."""
    m = gt.matched
    zt = np.where(m, gt.center[:, 2], np.nan)
    out = {}
    c = np.where((m & pnp.own)[:, None], _along_ray(pnp.center, base.b, zt), pnp.center)
    out["swap_true_depth"] = _take(base, pnp.own, c, pnp.dims, pnp.yaw, pnp.score, pnp.why,
                                   "pnp with the GT depth (centre moved along its viewing ray)", True)
    y = np.where(m & pnp.own, gt.yaw, pnp.yaw)
    out["swap_true_yaw"] = _take(base, pnp.own, pnp.center, pnp.dims, y, pnp.score, pnp.why,
                                 "pnp with the GT yaw", True)
    s = np.where(m, true_iou_fused, np.where(base.in_class, 0.0, base.score))   # other classes: untouched
    out["swap_true_score"] = _take(base, fused.own, fused.center, fused.dims, fused.yaw, s, fused.why,
                                   "pnp_fusion scored by its true 3D IoU (0 for false positives)", True)
    cb = np.where(m[:, None], _along_ray(base.center, base.b, zt), base.center)
    own = m & base.in_class
    out["swap_base_true_depth"] = _take(base, own, cb, base.dims, base.yaw, base.score,
                                        np.where(base.in_class, int(L.NO_MATCH), int(L.OTHER_CLASS)),
                                        "the detector's box at the GT depth", True)
    return out


REASON_NAMES = {int(L.NO_MATCH): "no_match", int(L.FEW_POINTS): "few_points", int(L.NON_FINITE): "non_finite",
                int(L.BEHIND_CAMERA): "behind_camera", int(L.BEYOND_RANGE): "beyond_range", int(L.Status.NOT_SELECTED): "not_selected",
                int(L.Status.SOLVED): "variant_keeps_detector"}


def counts(v: Variant, in_class: np.ndarray) -> dict:
    """{"pnp": own boxes, "detector": detector boxes, "detector_why": {reason: n}} over the evaluated
    classes (``pnp`` counts the variant's own boxes, whatever made them)."""
    sel = np.asarray(in_class, bool)
    own, why = v.own[sel], v.why[sel]
    out = {"detections": int(sel.sum()), "pnp": int(own.sum()), "detector": int((~own).sum()), "detector_why": {}}
    for code in np.unique(why[~own]):
        out["detector_why"][REASON_NAMES.get(int(code), str(int(code)))] = int((why[~own] == code).sum())
    return out
