"""The simulated detector's error budget, measured the way the published figures were, beside them.

What ``bench/bench_detector_budget.py`` prints and ``tests/test_detector_budget.py`` pins:

* **Oracle swaps** (MonoDLE, Ma et al., CVPR 2021, Table 1 left): AP40 3D Moderate (Car, IoU 0.7) when one
  predicted quantity of every detection matched to a GT car is replaced by the truth. Following MonoDLE's
  Eq. 1 (the 3D centre from the projected 3D centre and the depth): ``depth`` keeps the detection's
  projected 3D centre and puts it at the GT depth, ``center`` keeps the detection's depth and takes the GT
  projected centre, ``location`` takes the GT 3D centre (both), ``size`` the GT h w l about the detection's
  centre, ``yaw`` the GT rotation. Table 1 right ("w/o"): everything true except that quantity.
* **Depth MAE by distance** (MonoUNI, Jia et al., NeurIPS 2023, Table 7): |z - z_gt| of the box centres of
  the detections matched to GT cars, by the GT depth 0-20 / 20-40 / 40+ m.
* **Size error per dimension** (h, w, l): median |relative error| and mean absolute error in metres.
* **Score vs 3D IoU**: Spearman rank correlation of the score with the 3D IoU to the matched GT (0 for a
  detection matched to none), over all detections and over the matched ones.
* 2D AP40 (bbox) and AOS, Moderate.

Matching: greedy one-to-one by 2D IoU >= 0.5 (highest first) against the frame's ``Car`` rows.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neurocs import geometry as G
from neurocs.data import kitti as K
from neurocs.evaluation import evaluate
from neurocs.geometry.iou import iou_3d

MATCH_IOU = 0.5
DEPTH_BINS = ((0.0, 20.0), (20.0, 40.0), (40.0, np.inf))
SWAPS = ("depth", "center", "location", "size", "yaw")

# Published figures on KITTI val (Car). Sources:
#   MonoDLE Table 1 (CVPR 2021, arXiv 2103.16237), AP40 3D Moderate: baseline 11.12; w/ GT projected centre 23.90
#     (the paper's §3.3 text says 18.97); w/ GT depth 38.01; w/ GT 3D location 78.84; w/ GT size 11.96;
#     w/ GT orientation 11.88; right column, all GT but: proj. centre 46.33, depth 25.25, location 12.13,
#     size 80.50, orientation 70.89.
#   MonoUNI Table 7 (NeurIPS 2023), depth MAE (m) at 0-20 / 20-40 / 40+ m and all: GUPNet 0.45 / 1.10 / 1.85 /
#     0.89, DEVIANT 0.40 / 1.09 / 1.80 / 0.87, MonoUNI 0.38 / 0.92 / 1.79 / 0.865, M3D-RPN 0.56 / 1.33 / 2.73 / 1.26.
#   KITTI Car size spread (MonoFlex config/defaults.py, the dataset's statistics): mean l h w 3.884 / 1.526 /
#     1.629 m, std 0.426 / 0.137 / 0.102 m (11.0 / 9.0 / 6.3 %). No per-dimension error of a monocular
#     detector is published that we could find; the detector's relative errors follow this spread's order.
MONODLE_BASE = 11.12
MONODLE_SWAP = {"center": 23.90, "depth": 38.01, "location": 78.84, "size": 11.96, "yaw": 11.88}
MONODLE_ALL_BUT = {"center": 46.33, "depth": 25.25, "location": 12.13, "size": 80.50, "yaw": 70.89}
PUBLISHED_DEPTH_MAE = {"GUPNet": (0.45, 1.10, 1.85, 0.89), "DEVIANT": (0.40, 1.09, 1.80, 0.87),
                       "MonoUNI": (0.38, 0.92, 1.79, 0.865), "M3D-RPN": (0.56, 1.33, 2.73, 1.26)}
KITTI_SIZE_STD_REL = {"h": 0.137 / 1.526, "w": 0.102 / 1.629, "l": 0.426 / 3.884}
# the targets the detector is calibrated to (issue: each within +-25 %): the swap lifts as MonoDLE's ratios, the
# depth MAE as the mean of GUPNet and DEVIANT (DID-M3D's generation of detectors)
TARGET_LIFT = {k: v / MONODLE_BASE for k, v in MONODLE_SWAP.items()}
TARGET_LOCATION_OVER_DEPTH = MONODLE_SWAP["location"] / MONODLE_SWAP["depth"]
TARGET_DEPTH_MAE = tuple(round((a + b) / 2, 3) for a, b in zip(PUBLISHED_DEPTH_MAE["GUPNet"],
                                                               PUBLISHED_DEPTH_MAE["DEVIANT"]))


@dataclass
class Matched:
    """Detections matched to GT cars, flat over the frames (indices into each frame's rows)."""
    frame: list[str]        # [M] frame id
    det_row: np.ndarray     # [M]
    gt_row: np.ndarray      # [M]


def match_frame(gt: K.Labels, det: K.Labels, min_iou: float = MATCH_IOU) -> tuple[np.ndarray, np.ndarray]:
    """Greedy one-to-one matching of a frame's detections to its Car rows by 2D IoU (highest first).
    Returns (det rows, gt rows) of the matched pairs."""
    g = np.flatnonzero(gt.type == "Car")
    d = np.flatnonzero(det.type == "Car")
    m = K.match_boxes_greedy(det.bbox[d], gt.bbox[g], min_iou)
    ok = m >= 0
    return d[ok].astype(np.int64), g[m[ok]].astype(np.int64)


def match_all(gt: dict, dt: dict) -> Matched:
    frames, dr, gr = [], [], []
    for fid in sorted(gt):
        d = dt.get(fid, K.Labels())
        a, b = match_frame(gt[fid], d)
        frames += [fid] * len(a)
        dr.append(a)
        gr.append(b)
    cat = (lambda x: np.concatenate(x) if x else np.zeros(0, np.int64))
    return Matched(frames, cat(dr), cat(gr))


def _backproject(uv: np.ndarray, z: float, P2: np.ndarray) -> np.ndarray:
    """The camera-0 point whose camera-2 projection is ``uv`` at camera-0 depth ``z`` (as the detector builds it)."""
    K2, b = G.split_p2(P2)
    n = G.image_to_normalized(uv, K2)
    zp = z + b[2]
    return np.array([n[0] * zp, n[1] * zp, zp]) - b


def swap_row(det: K.Labels, r: int, gt: K.Labels, g: int, what: str, P2: np.ndarray) -> tuple:
    """(loc, dims, ry) of detection row r with ``what`` taken from GT row g (see the module docstring)."""
    c_det = G.bottom_center_to_center(det.loc[r], det.dims[r])
    c_gt = G.bottom_center_to_center(gt.loc[g], gt.dims[g])
    dims, ry = det.dims[r].copy(), float(det.ry[r])
    if what == "depth":
        uv, _ = G.project_rect_to_image(c_det, P2)
        c = _backproject(uv, c_gt[2], P2)
    elif what == "center":
        uv, _ = G.project_rect_to_image(c_gt, P2)
        c = _backproject(uv, c_det[2], P2)
    elif what == "location":
        c = c_gt
    elif what == "size":
        c, dims = c_det, gt.dims[g].copy()
    elif what == "yaw":
        c, ry = c_det, float(gt.ry[g])
    else:
        raise ValueError(f"unknown swap {what!r} (one of {SWAPS})")
    return G.center_to_bottom_center(c, dims), dims, ry


def _replace_rows(det: K.Labels, rows: dict) -> K.Labels:
    """A copy of det with rows r -> (loc, dims, ry) replaced (alpha recomputed)."""
    loc, dims, ry, alpha = det.loc.copy(), det.dims.copy(), det.ry.copy(), det.alpha.copy()
    for r, (l_, d_, y_) in rows.items():
        loc[r], dims[r], ry[r] = l_, d_, y_
        alpha[r] = float(G.alpha_from_ry(y_, l_[0], l_[2]))
    return K.Labels.from_arrays(type=list(det.type), truncated=det.truncated, occluded=det.occluded, alpha=alpha,
                                bbox=det.bbox, dims=dims, loc=loc, ry=ry, score=det.score)


def swapped(gt: dict, dt: dict, m: Matched, what: str, P2: np.ndarray, all_but: bool = False) -> dict:
    """The detections with ``what`` (or, ``all_but``, everything except ``what``) true on matched rows."""
    by_frame: dict[str, dict] = {}
    for fid, r, g in zip(m.frame, m.det_row, m.gt_row):
        det, lab = dt[fid], gt[fid]
        if not all_but:
            val = swap_row(det, r, lab, g, what, P2)
        else:               # start from the GT box, then put the detector's ``what`` back
            truth = _replace_rows(det, {r: (lab.loc[g], lab.dims[g].copy(), float(lab.ry[g]))})
            val = swap_row(truth, r, det, r, what, P2)   # the GT box, the detection's ``what`` put back
        by_frame.setdefault(fid, {})[int(r)] = val
    return {fid: (_replace_rows(d, by_frame[fid]) if fid in by_frame else d) for fid, d in dt.items()}


def ap3d_moderate(gt: dict, dt: dict) -> float:
    return float(evaluate(gt, dt).ap40["iou_0.7"]["3d"]["moderate"])


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 3:
        return float("nan")
    ra = np.argsort(np.argsort(a, kind="stable"), kind="stable").astype(float)
    rb = np.argsort(np.argsort(b, kind="stable"), kind="stable").astype(float)
    return float(np.corrcoef(ra, rb)[0, 1])


def error_budget(gt: dict, dt: dict, P2: np.ndarray) -> dict:
    """Every figure of the module docstring for one split (gt / dt: {frame id: Labels})."""
    m = match_all(gt, dt)
    res = evaluate(gt, dt)
    base = float(res.ap40["iou_0.7"]["3d"]["moderate"])
    swap = {w: ap3d_moderate(gt, swapped(gt, dt, m, w, P2)) for w in SWAPS}
    all_but = {w: ap3d_moderate(gt, swapped(gt, dt, m, w, P2, all_but=True)) for w in SWAPS}
    cd = np.array([G.bottom_center_to_center(dt[f].loc[r], dt[f].dims[r]) for f, r in zip(m.frame, m.det_row)]).reshape(-1, 3)
    cg = np.array([G.bottom_center_to_center(gt[f].loc[g], gt[f].dims[g]) for f, g in zip(m.frame, m.gt_row)]).reshape(-1, 3)
    dd = np.array([dt[f].dims[r] for f, r in zip(m.frame, m.det_row)]).reshape(-1, 3)
    dg = np.array([gt[f].dims[g] for f, g in zip(m.frame, m.gt_row)]).reshape(-1, 3)
    zerr = np.abs(cd[:, 2] - cg[:, 2])
    mae = {}
    for lo, hi in DEPTH_BINS:
        sel = (cg[:, 2] >= lo) & (cg[:, 2] < hi)
        mae[f"{lo:g}-{hi:g}"] = float(zerr[sel].mean()) if sel.any() else float("nan")
    mae["all"] = float(zerr.mean()) if len(zerr) else float("nan")
    size = {}
    for k, name in enumerate("hwl"):
        size[name] = {"median_abs_rel": float(np.median(np.abs(dd[:, k] / dg[:, k] - 1))) if len(dd) else float("nan"),
                      "mae_m": float(np.abs(dd[:, k] - dg[:, k]).mean()) if len(dd) else float("nan")}
    # score vs 3D IoU: every detection (unmatched: IoU 0)
    scores, ious, matched = [], [], []
    pairs_of: dict[str, list[int]] = {}
    for i, f in enumerate(m.frame):
        pairs_of.setdefault(f, []).append(i)
    for fid in sorted(dt):
        d = dt[fid]
        if not len(d):
            continue
        iou = np.zeros(len(d))
        sel = pairs_of.get(fid, [])
        for i in sel:
            r, g = m.det_row[i], m.gt_row[i]
            iou[r] = iou_3d(d.loc[r:r + 1], d.dims[r:r + 1], d.ry[r:r + 1], gt[fid].loc[g:g + 1],
                            gt[fid].dims[g:g + 1], gt[fid].ry[g:g + 1])[0, 0]
        mk = np.zeros(len(d), bool)
        mk[[m.det_row[i] for i in sel]] = True
        cls = d.type == "Car"
        scores.append(d.score[cls])
        ious.append(iou[cls])
        matched.append(mk[cls])
    s, io, mk = (np.concatenate(x) if x else np.zeros(0) for x in (scores, ious, matched))
    mk = mk.astype(bool)
    lateral = np.abs(cd[:, 0] - cg[:, 0])
    return {"ap3d_moderate": base, "ap_bbox_moderate": float(res.ap40["iou_0.7"]["bbox"]["moderate"]),
            "aos_moderate": float(res.ap40["iou_0.7"]["aos"]["moderate"]),
            "ap_bev_moderate": float(res.ap40["iou_0.7"]["bev"]["moderate"]),
            "swap": swap, "swap_lift": {w: (v / base if base > 0 else float("nan")) for w, v in swap.items()},
            "location_over_depth": swap["location"] / swap["depth"] if swap["depth"] > 0 else float("nan"),
            "all_but": all_but, "depth_mae": mae, "lateral_mae": float(lateral.mean()) if len(lateral) else float("nan"),
            "size": size, "score_iou_spearman": _spearman(s, io),
            "score_iou_spearman_matched": _spearman(s[mk], io[mk]),
            "detections": int(len(s)), "matched": int(mk.sum()),
            "gt_cars": int(sum((g.type == "Car").sum() for g in gt.values()))}


def read_split(root: Path, det_dir: Path, split: str) -> tuple[dict, dict]:
    """(gt, dt) of one split of a KITTI-layout root and a results folder ``det_dir/<split>/``."""
    ids = K.read_split(Path(root) / "ImageSets" / f"{split}.txt")
    gt = {f: K.read_label(Path(root) / "training" / "label_2" / f"{f}.txt") for f in ids}
    dt = {}
    for f in ids:
        p = Path(det_dir) / split / f"{f}.txt"
        dt[f] = K.read_label(p, result=True) if p.exists() else K.Labels()
    return gt, dt
