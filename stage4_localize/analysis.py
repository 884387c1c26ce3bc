"""Stage 4 error analysis: where the AP goes (pure functions; the driver writes ``analysis.json`` and PNGs).

Each variant's box errors against the GT box of its detection (:mod:`stage4_localize.matching`: relative
depth, lateral, yaw, 3D IoU) are summarized by GT distance (centre depth), occlusion level, truncation and 2D box height. The student's NOCS (synthetic world only)
is compared with the exact NOCS at the crop's pixel centres (:func:`nocs_error_record`): error in cm
(NOCS error times the GT size), silhouette edge against interior, the shrinkage of the predicted NOCS toward
the centre (mean ``|o_hat|`` over mean ``|o|`` per axis: a shrunk NOCS map makes PnP put the car too close),
and a reliability table of the predicted Laplace scale against the real error.
"""
from __future__ import annotations

import cv2
import numpy as np

from neurocs import geometry as geo
from stage4_localize.calibration import DEPTH_BINS
from stage4_localize.matching import GTMatch

OCCLUSION_LEVELS = (0, 1, 2)                     # KITTI occluded field (3 = unknown is folded into 2)
TRUNCATION_BINS = (0.0, 0.01, 0.3, np.inf)       # KITTI truncated field (0 = not truncated)
BOX_HEIGHT_BINS = (0.0, 25.0, 40.0, np.inf)      # GT 2D box height, px (KITTI's difficulty edges 25 / 40 px)
EDGE_PX = 2.0                                    # crop pixels within this distance of the silhouette edge
SIGMA_BINS = (0.0, 0.02, 0.04, 0.08, 0.16, np.inf)  # predicted Laplace scale (NOCS units) for reliability


def _stats(e: dict[str, np.ndarray], sel: np.ndarray) -> dict:
    n = int(sel.sum())
    if n == 0:
        return {"n": 0}
    d, lat, y, iou = (e[k][sel] for k in ("depth_rel", "lateral", "yaw_err", "iou3d"))
    r = lambda v, k=4: round(float(v), k)
    return {"n": n, "depth_rel_median": r(np.median(d)), "depth_rel_mean": r(d.mean()),
            "abs_depth_rel_median": r(np.median(np.abs(d))), "abs_lateral_m_median": r(np.median(np.abs(lat))),
            "yaw_err_deg_median": r(np.median(y), 2), "flip_rate": r((y > 90.0).mean()),
            "iou3d_mean": r(iou.mean()), "iou3d_ge_0.7": r((iou >= 0.7).mean()), "iou3d_ge_0.5": r((iou >= 0.5).mean())}


def _bin_name(lo, hi, unit: str = "m") -> str:
    return f"{lo:g}-{hi:g}{unit}" if np.isfinite(hi) else f">{lo:g}{unit}"


def _strata(gt: GTMatch, index=None) -> dict[str, dict[str, np.ndarray]]:
    """{table name: {bin name: bool selector}} of the detections (all, or ``index``): truncation and GT box
    height (the by_distance / by_occlusion tables are built beside, kept in their order)."""
    tr = gt.truncated if index is None else gt.truncated[index]
    h = gt.box_height if index is None else gt.box_height[index]
    return {"by_truncation": {("0" if lo == 0 else _bin_name(lo, hi, "")): (tr >= lo) & (tr < hi)
                              for lo, hi in zip(TRUNCATION_BINS[:-1], TRUNCATION_BINS[1:])},
            "by_box_height": {_bin_name(lo, hi, "px"): (h >= lo) & (h < hi)
                              for lo, hi in zip(BOX_HEIGHT_BINS[:-1], BOX_HEIGHT_BINS[1:])}}


def summarize_errors(e: dict[str, np.ndarray], gt: GTMatch) -> dict:
    """{"all": stats, "by_distance": {bin: stats}, "by_occlusion": {level: stats}} over matched detections
    whose box is finite."""
    ok = np.isfinite(e["iou3d"])
    out = {"all": _stats(e, ok), "by_distance": {}, "by_occlusion": {}}
    for lo, hi in zip(DEPTH_BINS[:-1], DEPTH_BINS[1:]):
        out["by_distance"][_bin_name(lo, hi)] = _stats(e, ok & (gt.depth >= lo) & (gt.depth < hi))
    for lev in OCCLUSION_LEVELS:
        out["by_occlusion"][str(lev)] = _stats(e, ok & (gt.occluded == lev))
    for table, bins in _strata(gt).items():
        out[table] = {b: _stats(e, ok & sel) for b, sel in bins.items()}
    return out


# ------------------------------------------------------------------------------- the student's NOCS

def nocs_error_record(nocs_pred: np.ndarray, fg_prob: np.ndarray, log_sigma: np.ndarray, window,
                      exact_nocs: np.ndarray, exact_inst: np.ndarray, inst_id: int, dims_hwl: np.ndarray,
                      fg_threshold: float) -> np.ndarray | None:
    """Compare one crop prediction with the exact NOCS at the crop's pixel centres.

    nocs_pred [S, S, 3], fg_prob / log_sigma [S, S] over window (x0, y0, x1, y1); exact_nocs [H, W, 3] and
    exact_inst [H, W] of the frame (nearest pixel), inst_id the matched GT row + 1, dims_hwl the GT size.
    Pixels: the exact instance's pixels that the student also calls foreground. Returns a record vector
    (see :data:`RECORD_FIELDS`) or None when no pixel qualifies."""
    from neurocs.data.dataset import crop_pixel_centres
    S0, S1 = fg_prob.shape
    uv = crop_pixel_centres(window, (S0, S1)).reshape(S0, S1, 2)
    H, W = exact_inst.shape
    u = np.clip(np.round(uv[..., 0]).astype(np.int64), 0, W - 1)
    v = np.clip(np.round(uv[..., 1]).astype(np.int64), 0, H - 1)
    inside = (uv[..., 0] >= -0.5) & (uv[..., 0] < W - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] < H - 0.5)
    gt_m = inside & (exact_inst[v, u] == inst_id)
    sel = gt_m & (fg_prob > fg_threshold) & np.isfinite(nocs_pred).all(-1)
    if not sel.any():
        return None
    o = exact_nocs[v, u].astype(np.float64)
    lhw = geo.dims_hwl_to_lhw(dims_hwl)
    err_cm = np.linalg.norm((nocs_pred.astype(np.float64) - o) * lhw, axis=-1) * 100.0
    dist = cv2.distanceTransform(np.pad(gt_m.astype(np.uint8), 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
    edge = sel & (dist <= EDGE_PX)
    inner = sel & ~edge
    abs_err_nocs = np.abs(nocs_pred.astype(np.float64) - o).mean(-1)
    sig = np.exp(log_sigma.astype(np.float64))
    rel = []
    for lo, hi in zip(SIGMA_BINS[:-1], SIGMA_BINS[1:]):
        s = sel & (sig >= lo) & (sig < hi)
        rel += [float(s.sum()), float(abs_err_nocs[s].sum()), float(sig[s].sum())]
    rec = [float(sel.sum()), float(err_cm[sel].sum()), float(np.median(err_cm[sel])),
           float(edge.sum()), float(err_cm[edge].sum()), float(inner.sum()), float(err_cm[inner].sum()),
           *np.abs(nocs_pred[sel].astype(np.float64)).sum(0).tolist(), *np.abs(o[sel]).sum(0).tolist(),
           float(gt_m.sum()), float((gt_m & (fg_prob > fg_threshold)).sum()), float((fg_prob > fg_threshold).sum()),
           *rel]
    return np.asarray(rec, np.float64)


RECORD_FIELDS = ("n", "err_sum", "err_median", "n_edge", "err_sum_edge", "n_inner", "err_sum_inner",
                 "abs_pred_x", "abs_pred_y", "abs_pred_z", "abs_true_x", "abs_true_y", "abs_true_z",
                 "gt_px", "gt_and_fg_px", "fg_px") + tuple(
    f"rel{i}_{k}" for i in range(len(SIGMA_BINS) - 1) for k in ("n", "err", "sigma"))


def _nocs_stats(R: np.ndarray) -> dict:
    if len(R) == 0:
        return {"n_instances": 0}
    f = {k: i for i, k in enumerate(RECORD_FIELDS)}
    tot = R.sum(0)
    r = lambda v, k=3: round(float(v), k)
    div = lambda a, b: r(a / b) if b > 0 else None
    shrink = [div(tot[f[f"abs_pred_{a}"]], tot[f[f"abs_true_{a}"]]) for a in "xyz"]
    return {"n_instances": int(len(R)), "n_pixels": int(tot[f["n"]]),
            "err_cm_mean": div(tot[f["err_sum"]], tot[f["n"]]),
            "err_cm_median_of_instances": r(np.median(R[:, f["err_median"]])),
            "err_cm_edge": div(tot[f["err_sum_edge"]], tot[f["n_edge"]]),
            "err_cm_interior": div(tot[f["err_sum_inner"]], tot[f["n_inner"]]),
            "edge_pixel_fraction": div(tot[f["n_edge"]], tot[f["n"]]),
            "shrinkage_xyz": shrink,
            "mask_recall": div(tot[f["gt_and_fg_px"]], tot[f["gt_px"]]),
            "mask_precision_vs_visible": div(tot[f["gt_and_fg_px"]], tot[f["fg_px"]])}


def summarize_nocs(R: np.ndarray, gt: GTMatch, det_index: np.ndarray) -> dict:
    """Tables over the records R [M, F] of detections det_index [M]: overall, by distance, by occlusion,
    and the reliability of the predicted scale (mean predicted sigma vs mean |error| per sigma bin)."""
    R = np.asarray(R, np.float64).reshape(-1, len(RECORD_FIELDS))
    depth = gt.depth[det_index] if len(det_index) else np.zeros(0)
    occ = gt.occluded[det_index] if len(det_index) else np.zeros(0, np.int64)
    out = {"all": _nocs_stats(R), "by_distance": {}, "by_occlusion": {}, "reliability": []}
    for lo, hi in zip(DEPTH_BINS[:-1], DEPTH_BINS[1:]):
        out["by_distance"][_bin_name(lo, hi)] = _nocs_stats(R[(depth >= lo) & (depth < hi)])
    for lev in OCCLUSION_LEVELS:
        out["by_occlusion"][str(lev)] = _nocs_stats(R[occ == lev])
    for table, bins in _strata(gt, np.asarray(det_index, np.int64)).items():
        out[table] = {b: _nocs_stats(R[sel]) for b, sel in bins.items()}
    tot = R.sum(0) if len(R) else np.zeros(len(RECORD_FIELDS))
    f = {k: i for i, k in enumerate(RECORD_FIELDS)}
    for i, (lo, hi) in enumerate(zip(SIGMA_BINS[:-1], SIGMA_BINS[1:])):
        n = tot[f[f"rel{i}_n"]]
        out["reliability"].append({"sigma_bin": _bin_name(lo, hi).replace("m", ""), "pixels": int(n),
                                   "mean_sigma": round(float(tot[f[f"rel{i}_sigma"]] / n), 4) if n else None,
                                   "mean_abs_err": round(float(tot[f[f"rel{i}_err"]] / n), 4) if n else None})
    return out


# ------------------------------------------------------------------------------------------ pictures
