"""KITTI object evaluation on the CPU: AP40 / AP11 for 2D boxes ("bbox"), "bev", "3d" and "aos".

Semantics (``protocol="python"``, the default) are those of the Python port of the KITTI devkit used by
second.pytorch, OpenPCDet and mmdetection3d (``kitti_object_eval_python/eval.py``), re-implemented here
with flat arrays and numba kernels:

* ``clean_data``: MIN_HEIGHT = [40, 25, 25] px, MAX_OCCLUSION = [0, 1, 2], MAX_TRUNCATION =
  [0.15, 0.3, 0.5] for Easy / Moderate / Hard. Class names compare lower-cased. A ground-truth (GT) row
  of the current class is *valid* (ignored_gt = 0) unless ``occluded > max_occ``, ``truncated >
  max_trunc`` or ``y2 - y1 <= min_height`` (then ignored_gt = 1); the neighbouring class (Van for Car,
  Person_sitting for Pedestrian) is ignored_gt = 1; every other class is -1 (not looked at). A detection
  with ``|y2 - y1| < min_height`` is ignored_dt = 1 whatever its class; otherwise 0 for the current class
  and -1 for others. DontCare regions are the GT rows named exactly ``"DontCare"``.
* Overlaps: 2D IoU (``image_box_overlap``), rotated BEV IoU on (x, z, l, w, ry), 3D IoU = BEV
  intersection x vertical overlap (y down, box spans [y - h, y]) / union volume (:mod:`neurocs.geometry.iou`).
* ``compute_statistics``: first pass (no FP) assigns each non-ignored GT the highest-scoring free
  detection with overlap > min_overlap and collects the scores of the true positives (TPs);
  ``get_thresholds`` picks up to 41 score thresholds from them so that recall steps by ~1/40; the second
  pass, at each threshold, assigns the free detection of greatest overlap (a detection with ignored_dt = 1
  only when no valid one overlaps), counts TP / FP / FN, and, for the bbox metric only, removes from the
  FPs the unassigned valid detections whose 2D box lies inside a DontCare region (intersection / detection
  area > min_overlap). Matches to an ignored GT or by an ignored detection count as neither TP nor FP.
* AOS: TPs contribute ``(1 + cos(alpha_gt - alpha_dt)) / 2``, FPs 0; computed with the bbox matching.
  It is evaluated when the first detection (in frame order) has ``alpha != -10``.
* precision[i] = TP / (TP + FP) at threshold i (41 entries, 0 beyond the last threshold), then
  ``precision[i] = max(precision[i:])``; AP11 = mean of precision[0, 4, ..., 40]; AP40 = mean of
  precision[1..40]; both in percent.
* Two overlap sets, reported as groups: ``"iou_0.7"`` (Car: bbox 0.7, bev 0.7, 3d 0.7) and ``"iou_0.5"``
  (Car: bbox 0.7, bev 0.5, 3d 0.5); other classes use the port's tables.

Deliberate differences from the port
------------------------------------
* Rotated IoU is exact float64 polygon clipping; the port's ``rotate_iou_gpu_eval`` works in float32
  (|difference| up to ~1e-6) and returns 0 or 1/3 instead of 1 for exactly coincident rotated boxes
  (duplicate vertices confuse its angle sort): the port gives GT copied into the results ~0 BEV/3D AP,
  we give 100. On real detections (never exactly coincident) the two agree except for IoUs within
  ~1e-6 of a threshold. Checked out of tree: on 5 random 200-frame worlds (Van, DontCare, all
  difficulties, ties) and the 3,769-frame benchmark set, all 48 AP values equal the port's (run with a
  CPU transcription of its IoU kernel) with a max difference of 0.0. In tree: the port's own output on a
  30-frame fixture (tests/fixtures/kitti_eval, written by scripts/kitti_port_fixture.py, its CUDA IoU
  kernel run in numba's CUDA simulator) is matched to 1e-9 by tests/test_evaluation.py.
* With no detections at all the port skips AOS; here AOS is then evaluated (and is 0). AOS is NaN (JSON
  null) only when detections carry ``alpha == -10``.
* The port evaluates the files it is given; here a listed frame without a result file has no detections
  and result files of frames outside the GT set are ignored (sub-split evaluation).

``protocol="devkit"`` (the C++ ``evaluate_object_3d_offline.cpp``) differs in exactly these points:
* a GT is too small when ``y2 - y1 < min_height`` (the port uses ``<=``; a 40.0 px box is Easy here);
* DontCare rows are found case-insensitively;
* the DontCare test runs for every metric with that metric's own overlap, criterion 0 (intersection over
  the detection's area or volume) against the DontCare row's box: 2D box for bbox, its BEV/3D box for
  bev/3d (KITTI DontCare rows carry dims -1 and location -1000, so in practice it never fires there);
* AOS is evaluated only when *no* detection has ``alpha == -10``.
The devkit's integer truncation of detection heights (``int32_t height``) gives the same test as the
float one for integer minimum heights, so it is not a difference. The devkit's "evaluate a class only if
it was detected at least once" is not reproduced (it prints nothing where we print 0).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numba import njit
from neurocs.utils.progress import progress_bar as tqdm  # tqdm on a terminal, a line every N s in a log

from neurocs.geometry.iou import bev_boxes_from_kitti, bev_overlap_blocks, boxes7_from_kitti, overlap_3d_blocks
from neurocs.data.kitti import KittiFormatError, Labels, read_label, write_png

__all__ = ["EvalResult", "evaluate", "evaluate_dirs", "format_table", "plot_pr_curves",
           "MIN_HEIGHT", "MAX_OCCLUSION", "MAX_TRUNCATION", "N_SAMPLE_PTS", "METRICS", "DIFFICULTIES",
           "GROUPS", "min_overlaps_for"]

from neurocs.data.difficulty import MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT  # noqa: E402  (the one home)
N_SAMPLE_PTS = 41
DIFFICULTIES = ("easy", "moderate", "hard")
METRICS = ("bbox", "bev", "3d")       # plus "aos", computed with the bbox matching
GROUPS = ("iou_0.7", "iou_0.5")
PROTOCOLS = ("python", "devkit")

_CLASS_NAMES = ("car", "pedestrian", "cyclist", "van", "person_sitting", "truck")
_NEIGHBOUR = {"car": "van", "pedestrian": "person_sitting"}
# The port's min_overlaps [set, metric (bbox, bev, 3d), class]
_OVERLAP_07 = np.array([[0.7, 0.5, 0.5, 0.7, 0.5, 0.7]] * 3)
_OVERLAP_05 = np.array([[0.7, 0.5, 0.5, 0.7, 0.5, 0.5],
                        [0.5, 0.25, 0.25, 0.5, 0.25, 0.5],
                        [0.5, 0.25, 0.25, 0.5, 0.25, 0.5]])


def min_overlaps_for(current_class: str) -> dict:
    """{"iou_0.7": {"bbox": o, "bev": o, "3d": o}, "iou_0.5": {...}} for a class (the port's tables)."""
    name = current_class.lower()
    if name not in _CLASS_NAMES:
        raise ValueError(f"current_class {current_class!r} is not one of {', '.join(_CLASS_NAMES)}")
    c = _CLASS_NAMES.index(name)
    return {g: {m: float(tab[k, c]) for k, m in enumerate(METRICS)}
            for g, tab in zip(GROUPS, (_OVERLAP_07, _OVERLAP_05))}


@dataclass
class EvalResult:
    """Evaluation figures, in percent.

    ap40 / ap11: {"iou_0.7" | "iou_0.5": {"bbox" | "bev" | "3d" | "aos": {"easy" | "moderate" | "hard": v}}}.
    curves: same nesting, each leaf {"precision": [41], "recall": [41], "thresholds": [T]} (for "aos" the
    "precision" entry holds the orientation-similarity curve); entry i belongs to threshold i.
    num_gt / num_dt: rows of the current class in the GT / the results; num_valid_gt: valid GT per
    difficulty (the recall denominators)."""
    ap40: dict
    ap11: dict
    curves: dict
    num_gt: int
    num_dt: int
    num_frames: int
    current_class: str = "Car"
    protocol: str = "python"
    min_overlaps: dict = field(default_factory=dict)
    num_valid_gt: dict = field(default_factory=dict)
    aos_evaluated: bool = True

    def to_json(self) -> dict:
        """IoU-0.7 set at top level ("AP40", "AP11"), the 0.5 set under "iou_0.5"; NaN -> None."""
        def clean(d):
            return {m: {k: (None if v is None or math.isnan(v) else float(v)) for k, v in dd.items()}
                    for m, dd in d.items()}
        return {
            "AP40": clean(self.ap40["iou_0.7"]), "AP11": clean(self.ap11["iou_0.7"]),
            "iou_0.5": {"AP40": clean(self.ap40["iou_0.5"]), "AP11": clean(self.ap11["iou_0.5"])},
            "num_gt": int(self.num_gt), "num_dt": int(self.num_dt), "num_frames": int(self.num_frames),
            "num_valid_gt": {k: int(v) for k, v in self.num_valid_gt.items()},
            "current_class": self.current_class, "protocol": self.protocol,
            "min_overlaps": self.min_overlaps, "aos_evaluated": bool(self.aos_evaluated),
        }


# ------------------------------------------------------------------------------------------ kernels

@njit(cache=True)
def _image_overlap_blocks(a, off_a, b, off_b, criterion, out, out_off):
    """2D box overlaps per frame, the port's ``image_box_overlap(a, b, criterion)`` (a = detections).

    a [Na, 4], b [Nb, 4] (x1, y1, x2, y2); frame f's block [na_f, nb_f] lives at out[out_off[f]:]."""
    for f in range(off_a.shape[0] - 1):
        a0 = off_a[f]
        na = off_a[f + 1] - a0
        b0 = off_b[f]
        nb = off_b[f + 1] - b0
        base = out_off[f]
        for k in range(nb):
            q = b0 + k
            qarea = (b[q, 2] - b[q, 0]) * (b[q, 3] - b[q, 1])
            for n in range(na):
                p = a0 + n
                iw = min(a[p, 2], b[q, 2]) - max(a[p, 0], b[q, 0])
                if iw > 0:
                    ih = min(a[p, 3], b[q, 3]) - max(a[p, 1], b[q, 1])
                    if ih > 0:
                        if criterion == -1:
                            ua = (a[p, 2] - a[p, 0]) * (a[p, 3] - a[p, 1]) + qarea - iw * ih
                        elif criterion == 0:
                            ua = (a[p, 2] - a[p, 0]) * (a[p, 3] - a[p, 1])
                        elif criterion == 1:
                            ua = qarea
                        else:
                            ua = 1.0
                        out[base + n * nb + k] = iw * ih / ua


@njit(cache=True)
def _frame_stats(ov, ov0, dcov, dc0, ndc, g0, ng, d0, nd, ig_gt, ig_dt, score, dt_alpha, gt_alpha,
                 min_overlap, thresh, compute_fp, compute_aos, use_dc, assigned, ign_thr, delta,
                 scores_out, s0):
    """One frame of the port's ``compute_statistics_jit``.

    ov[ov0 + j * ng + i]: overlap of detection j with GT i; dcov[dc0 + j * ndc + k]: detection j with
    DontCare k (criterion 0). Writes TP scores to scores_out[s0:]. Returns (tp, fp, fn, similarity, n_tp)."""
    NO_DET = -10000000.0
    for j in range(nd):
        assigned[j] = False
        ign_thr[j] = compute_fp and score[d0 + j] < thresh
    tp = 0
    fp = 0
    fn = 0
    n_delta = 0
    for i in range(ng):
        igi = ig_gt[g0 + i]
        if igi == -1:
            continue
        det_idx = -1
        valid = NO_DET
        max_ov = 0.0
        assigned_ign = False
        for j in range(nd):
            igj = ig_dt[d0 + j]
            if igj == -1 or assigned[j] or ign_thr[j]:
                continue
            o = ov[ov0 + j * ng + i]
            s = score[d0 + j]
            if (not compute_fp) and o > min_overlap and s > valid:
                det_idx = j
                valid = s
            elif compute_fp and o > min_overlap and (o > max_ov or assigned_ign) and igj == 0:
                max_ov = o
                det_idx = j
                valid = 1.0
                assigned_ign = False
            elif compute_fp and o > min_overlap and valid == NO_DET and igj == 1:
                det_idx = j
                valid = 1.0
                assigned_ign = True
        if valid == NO_DET and igi == 0:
            fn += 1
        elif valid != NO_DET and (igi == 1 or ig_dt[d0 + det_idx] == 1):
            assigned[det_idx] = True
        elif valid != NO_DET:
            scores_out[s0 + tp] = score[d0 + det_idx]
            tp += 1
            if compute_aos:
                delta[n_delta] = gt_alpha[g0 + i] - dt_alpha[d0 + det_idx]
                n_delta += 1
            assigned[det_idx] = True
    similarity = 0.0
    if compute_fp:
        for j in range(nd):
            if not (assigned[j] or ig_dt[d0 + j] == -1 or ig_dt[d0 + j] == 1 or ign_thr[j]):
                fp += 1
        nstuff = 0
        if use_dc:
            for k in range(ndc):
                for j in range(nd):
                    if assigned[j]:
                        continue
                    if ig_dt[d0 + j] == -1 or ig_dt[d0 + j] == 1:
                        continue
                    if ign_thr[j]:
                        continue
                    if dcov[dc0 + j * ndc + k] > min_overlap:
                        assigned[j] = True
                        nstuff += 1
        fp -= nstuff
        if compute_aos:
            if tp > 0 or fp > 0:
                for k in range(n_delta):
                    similarity += (1.0 + math.cos(delta[k])) / 2.0
            else:
                similarity = -1.0
    return tp, fp, fn, similarity, tp


@njit(cache=True)
def _tp_scores(ov, ov_off, dcov, dc_off, dc_n, gt_off, dt_off, ig_gt, ig_dt, score, dt_alpha, gt_alpha,
               min_overlap):
    """First pass over all frames (compute_fp=False): the scores of all TPs, frame by frame."""
    nf = gt_off.shape[0] - 1
    max_nd = 1
    for f in range(nf):
        max_nd = max(max_nd, dt_off[f + 1] - dt_off[f])
    assigned = np.zeros(max_nd, np.bool_)
    ign_thr = np.zeros(max_nd, np.bool_)
    delta = np.zeros(max(gt_off[nf], 1))
    out = np.zeros(max(gt_off[nf], 1))
    n = 0
    for f in range(nf):
        tp, fp, fn, sim, ntp = _frame_stats(
            ov, ov_off[f], dcov, dc_off[f], dc_n[f], gt_off[f], gt_off[f + 1] - gt_off[f], dt_off[f],
            dt_off[f + 1] - dt_off[f], ig_gt, ig_dt, score, dt_alpha, gt_alpha, min_overlap, 0.0,
            False, False, False, assigned, ign_thr, delta, out, n)
        n += ntp
    return out[:n]


@njit(cache=True)
def _fused_stats(ov, ov_off, dcov, dc_off, dc_n, gt_off, dt_off, ig_gt, ig_dt, score, dt_alpha, gt_alpha,
                 min_overlap, thresholds, compute_aos, use_dc):
    """Second pass: pr[t] = (tp, fp, fn, similarity) summed over frames at every threshold t."""
    nf = gt_off.shape[0] - 1
    nt = thresholds.shape[0]
    pr = np.zeros((nt, 4))
    max_nd = 1
    max_ng = 1
    for f in range(nf):
        max_nd = max(max_nd, dt_off[f + 1] - dt_off[f])
        max_ng = max(max_ng, gt_off[f + 1] - gt_off[f])
    assigned = np.zeros(max_nd, np.bool_)
    ign_thr = np.zeros(max_nd, np.bool_)
    delta = np.zeros(max_ng)
    sbuf = np.zeros(max_ng)
    for f in range(nf):
        g0 = gt_off[f]
        ng = gt_off[f + 1] - g0
        d0 = dt_off[f]
        nd = dt_off[f + 1] - d0
        for t in range(nt):
            tp, fp, fn, sim, ntp = _frame_stats(
                ov, ov_off[f], dcov, dc_off[f], dc_n[f], g0, ng, d0, nd, ig_gt, ig_dt, score, dt_alpha,
                gt_alpha, min_overlap, thresholds[t], True, compute_aos, use_dc, assigned, ign_thr, delta,
                sbuf, 0)
            pr[t, 0] += tp
            pr[t, 1] += fp
            pr[t, 2] += fn
            if sim != -1.0:
                pr[t, 3] += sim
    return pr


@njit(cache=True)
def _get_thresholds(scores_desc, num_gt, num_sample_pts):
    """The port's ``get_thresholds``: scores sorted descending -> score thresholds (<= 41)."""
    n = scores_desc.shape[0]
    out = np.zeros(n)
    m = 0
    current_recall = 0.0
    for i in range(n):
        l_recall = (i + 1) / num_gt
        if i < n - 1:
            r_recall = (i + 2) / num_gt
        else:
            r_recall = l_recall
        if ((r_recall - current_recall) < (current_recall - l_recall)) and (i < n - 1):
            continue
        out[m] = scores_desc[i]
        m += 1
        current_recall += 1 / (num_sample_pts - 1.0)
    return out[:m]


# ------------------------------------------------------------------------------------------ driver

@dataclass
class _Flat:
    """All frames' rows concatenated; rows of frame f are off[f]:off[f+1]."""
    off: np.ndarray       # [F + 1] int64
    name: np.ndarray      # [N] str (as given)
    lower: np.ndarray     # [N] str lower-cased
    bbox: np.ndarray      # [N, 4]
    alpha: np.ndarray     # [N]
    score: np.ndarray     # [N]
    occluded: np.ndarray  # [N]
    truncated: np.ndarray  # [N]
    bev: np.ndarray       # [N, 5] (x, z, l, w, ry)
    box7: np.ndarray      # [N, 7] (x, y, z, h, w, l, ry)


def _check_labels(lab: Labels, fid: str, what: str) -> None:
    n = len(lab.type)
    shapes = {"truncated": (n,), "occluded": (n,), "alpha": (n,), "bbox": (n, 4), "dims": (n, 3),
              "loc": (n, 3), "ry": (n,), "score": (n,)}
    for k, shp in shapes.items():
        v = np.asarray(getattr(lab, k))
        if v.shape != shp:
            raise ValueError(f"{what} frame {fid}: field {k} has shape {v.shape}, expected {shp}")
        if k != "occluded" and not np.isfinite(v.astype(np.float64)).all():
            raise ValueError(f"{what} frame {fid}: field {k} has non-finite values")


def _flatten(frames: list[str], labels: dict, what: str) -> _Flat:
    parts = []
    for fid in frames:
        lab = labels.get(fid)
        if lab is None:
            lab = Labels()
        _check_labels(lab, fid, what)
        parts.append(lab)
    off = np.zeros(len(frames) + 1, np.int64)
    np.cumsum([len(p) for p in parts], out=off[1:])
    cat = Labels.concatenate(parts) if parts else Labels()
    name = np.asarray(cat.type).astype(str)
    return _Flat(off=off, name=name, lower=np.char.lower(name) if len(name) else name,
                 bbox=np.ascontiguousarray(cat.bbox, np.float64).reshape(-1, 4),
                 alpha=np.ascontiguousarray(cat.alpha, np.float64), score=np.ascontiguousarray(cat.score, np.float64),
                 occluded=np.asarray(cat.occluded, np.float64), truncated=np.asarray(cat.truncated, np.float64),
                 bev=bev_boxes_from_kitti(cat.loc, cat.dims, cat.ry), box7=boxes7_from_kitti(cat.loc, cat.dims, cat.ry))


def _ignore_masks(gt: _Flat, dt: _Flat, cls: str, difficulty: int, protocol: str):
    """The port's clean_data, vectorized: (ignored_gt [G] int64, ignored_dt [D] int64, num_valid_gt)."""
    neighbour = _NEIGHBOUR.get(cls)
    valid = np.where(gt.lower == cls, 1, np.where(gt.lower == neighbour, 0, -1)) if len(gt.lower) else np.zeros(0, int)
    height = gt.bbox[:, 3] - gt.bbox[:, 1]
    too_small = height < MIN_HEIGHT[difficulty] if protocol == "devkit" else height <= MIN_HEIGHT[difficulty]
    ignore = (gt.occluded > MAX_OCCLUSION[difficulty]) | (gt.truncated > MAX_TRUNCATION[difficulty]) | too_small
    ig_gt = np.where((valid == 1) & ~ignore, 0, np.where((valid == 0) | (ignore & (valid == 1)), 1, -1))
    dt_h = np.abs(dt.bbox[:, 3] - dt.bbox[:, 1])
    ig_dt = np.where(dt_h < MIN_HEIGHT[difficulty], 1, np.where(dt.lower == cls, 0, -1)) if len(dt.lower) \
        else np.zeros(0, int)
    return ig_gt.astype(np.int64), ig_dt.astype(np.int64), int((ig_gt == 0).sum())


def _precision_curves(pr: np.ndarray, compute_aos: bool):
    """pr [T, 4] -> (precision [41], recall [41], aos [41]) after the port's suffix-max filter."""
    n = N_SAMPLE_PTS
    nt = pr.shape[0]
    if nt > n:
        raise RuntimeError(f"get_thresholds returned {nt} > {n} thresholds")
    prec, rec, aos = np.zeros(n), np.zeros(n), np.zeros(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        rec[:nt] = pr[:, 0] / (pr[:, 0] + pr[:, 2])
        prec[:nt] = pr[:, 0] / (pr[:, 0] + pr[:, 1])
        if compute_aos:
            aos[:nt] = pr[:, 3] / (pr[:, 0] + pr[:, 1])
    for arr in (prec, rec, aos):
        # precision[i] = max(precision[i:]) (np.max semantics: NaN propagates)
        arr[:] = np.maximum.accumulate(arr[::-1])[::-1]
    return prec, rec, aos


def _ap11(p: np.ndarray) -> float:
    s = 0.0
    for i in range(0, p.shape[-1], 4):
        s = s + p[i]
    return float(s / 11 * 100)


def _ap40(p: np.ndarray) -> float:
    s = 0.0
    for i in range(1, p.shape[-1]):
        s = s + p[i]
    return float(s / 40 * 100)


def evaluate(gt: dict, dt: dict, current_class: str = "Car", protocol: str = "python") -> EvalResult:
    """Evaluate detections against ground truth.

    gt: {frame_id: Labels} (label_2 rows, DontCare kept); dt: {frame_id: Labels} with scores. The frames
    evaluated are gt's keys (sorted); a frame missing from dt has no detections; dt frames not in gt are
    ignored."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol {protocol!r} is not one of {PROTOCOLS}")
    cls = current_class.lower()
    overlaps = min_overlaps_for(current_class)
    frames = sorted(gt.keys())
    G = _flatten(frames, gt, "ground truth")
    D = _flatten(frames, dt, "results")

    if protocol == "python":
        dc_mask = G.name == "DontCare"
        n_dt = np.diff(D.off)
        first = int(np.argmax(n_dt > 0)) if (n_dt > 0).any() else -1
        compute_aos = True if first < 0 else bool(D.alpha[D.off[first]] != -10)
    else:
        dc_mask = G.lower == "dontcare"
        compute_aos = not bool((D.alpha == -10).any())
    dc_idx = np.flatnonzero(dc_mask)
    frame_of_gt = np.repeat(np.arange(len(frames)), np.diff(G.off))
    dc_n = np.bincount(frame_of_gt[dc_idx], minlength=len(frames)).astype(np.int64)
    dc_off = np.zeros(len(frames) + 1, np.int64)
    np.cumsum(dc_n, out=dc_off[1:])

    # overlaps detection x GT per frame, and detection x DontCare (criterion 0) per frame
    ov, dcov = {}, {}
    ov["bbox"] = _image_blocks(D.bbox, D.off, G.bbox, G.off, -1)
    dcov["bbox"] = _image_blocks(D.bbox, D.off, G.bbox[dc_idx], dc_off, 0)
    ov["bev"] = bev_overlap_blocks(D.bev, D.off, G.bev, G.off, -1)
    ov["3d"] = overlap_3d_blocks(D.box7, D.off, G.box7, G.off, -1)
    if protocol == "devkit":
        dcov["bev"] = bev_overlap_blocks(D.bev, D.off, G.bev[dc_idx], dc_off, 0)
        dcov["3d"] = overlap_3d_blocks(D.box7, D.off, G.box7[dc_idx], dc_off, 0)
    else:
        dcov["bev"] = dcov["3d"] = dcov["bbox"]  # unused: the port tests DontCare for bbox only

    ap40 = {g: {m: {} for m in METRICS + ("aos",)} for g in GROUPS}
    ap11 = {g: {m: {} for m in METRICS + ("aos",)} for g in GROUPS}
    curves = {g: {m: {} for m in METRICS + ("aos",)} for g in GROUPS}
    num_valid = {}
    cache = {}
    jobs = [(g, m, d) for d in range(3) for g in GROUPS for m in METRICS]
    masks = {d: _ignore_masks(G, D, cls, d, protocol) for d in range(3)}
    for g, m, d in tqdm(jobs, desc="KITTI eval", leave=False, disable=True if len(frames) < 500 else None):
        ig_gt, ig_dt, nvalid = masks[d]
        num_valid[DIFFICULTIES[d]] = nvalid
        mo = overlaps[g][m]
        key = (m, mo, d)
        if key not in cache:
            aos_here = compute_aos and m == "bbox"
            use_dc = protocol == "devkit" or m == "bbox"
            flat, off = ov[m]
            dflat, doff = dcov[m]
            scores = _tp_scores(flat, off, dflat, doff, dc_n, G.off, D.off, ig_gt, ig_dt, D.score, D.alpha,
                                G.alpha, float(mo))
            scores = np.sort(scores)[::-1].copy()
            thr = _get_thresholds(scores, max(nvalid, 1), N_SAMPLE_PTS) if len(scores) else np.zeros(0)
            pr = _fused_stats(flat, off, dflat, doff, dc_n, G.off, D.off, ig_gt, ig_dt, D.score, D.alpha,
                              G.alpha, float(mo), thr, aos_here, use_dc)
            cache[key] = (thr,) + _precision_curves(pr, aos_here)
        thr, prec, rec, aos = cache[key]
        dn = DIFFICULTIES[d]
        ap40[g][m][dn], ap11[g][m][dn] = _ap40(prec), _ap11(prec)
        curves[g][m][dn] = {"precision": prec, "recall": rec, "thresholds": thr}
        if m == "bbox":
            v40, v11 = (_ap40(aos), _ap11(aos)) if compute_aos else (float("nan"), float("nan"))
            ap40[g]["aos"][dn], ap11[g]["aos"][dn] = v40, v11
            curves[g]["aos"][dn] = {"precision": aos if compute_aos else np.full(N_SAMPLE_PTS, np.nan),
                                    "recall": rec, "thresholds": thr}
    return EvalResult(ap40=ap40, ap11=ap11, curves=curves, num_gt=int((G.lower == cls).sum()),
                      num_dt=int((D.lower == cls).sum()), num_frames=len(frames), current_class=current_class,
                      protocol=protocol, min_overlaps=overlaps, num_valid_gt=num_valid, aos_evaluated=compute_aos)


def _image_blocks(a, off_a, b, off_b, criterion):
    off_a = np.asarray(off_a, np.int64)
    off_b = np.asarray(off_b, np.int64)
    out_off = np.zeros(len(off_a), np.int64)
    np.cumsum(np.diff(off_a) * np.diff(off_b), out=out_off[1:])
    out = np.zeros(out_off[-1])
    _image_overlap_blocks(np.ascontiguousarray(a, np.float64).reshape(-1, 4), off_a,
                          np.ascontiguousarray(b, np.float64).reshape(-1, 4), off_b, int(criterion), out, out_off)
    return out, out_off


def _type_counts(labels: dict) -> str:
    from collections import Counter
    c = Counter(t for lab in labels.values() for t in np.asarray(lab.type).astype(str))
    return ", ".join(f"{t} {n}" for t, n in c.most_common()) or "none"


def evaluate_dirs(label_dir, result_dir, frame_ids: list[str] | None = None, current_class: str = "Car",
                  protocol: str = "python", max_missing_fraction: float = 0.5, log=None,
                  allow_empty: bool = True) -> EvalResult:
    """Evaluate KITTI result files ``result_dir/NNNNNN.txt`` (16 columns) against ``label_dir/NNNNNN.txt``.

    frame_ids=None evaluates every label file; an empty list is an error. If result_dir holds no .txt file
    but has a ``data/`` folder, that is used. A listed frame without a result file has no detections (one
    warning line with the count, through ``log`` if given, else ``warnings.warn``); more than
    ``max_missing_fraction`` of the frames without one is an error (the wrong folder, most likely). Labels
    without a single object of current_class, or result rows none of which is of it, are errors too: they
    would give an AP of 0 that looks like a figure; so are results without a single row when
    ``allow_empty`` is False (the CLI's default: an empty or wrong folder, not a detector's output). A result
    row whose h, w or l is not > 0 is an error naming file and line."""
    label_dir, result_dir = Path(label_dir), Path(result_dir)
    min_overlaps_for(current_class)  # an unknown class fails before any file is read
    if not label_dir.is_dir():
        raise KittiFormatError(f"{label_dir}: label directory not found")
    if not result_dir.is_dir():
        raise KittiFormatError(f"{result_dir}: result directory not found")
    if not any(result_dir.glob("*.txt")) and (result_dir / "data").is_dir():
        result_dir = result_dir / "data"
    if frame_ids is None:
        frame_ids = sorted(p.stem for p in label_dir.glob("*.txt"))
        if not frame_ids:
            raise KittiFormatError(f"{label_dir}: no label files (*.txt)")
    if not frame_ids:
        raise KittiFormatError(f"{label_dir}: no frames to evaluate (the split lists none)")
    gt, dt, missing = {}, {}, []
    for fid in tqdm(frame_ids, desc="reading labels", leave=False, disable=True if len(frame_ids) < 500 else None):
        gt[fid] = read_label(label_dir / f"{fid}.txt", result=False)
        rp = result_dir / f"{fid}.txt"
        if rp.exists():
            dt[fid] = read_label(rp, result=True, positive_dims=True)
        else:
            missing.append(fid)
    n = len(frame_ids)
    if len(missing) > max_missing_fraction * n:
        found = sorted({str(p.parent.relative_to(result_dir)) for p in result_dir.rglob("*.txt")} - {"."})
        hint = f"; result files are in the subfolders {', '.join(found[:4])}" if found else ""
        raise KittiFormatError(f"{result_dir}: {len(missing)} of {n} frames have no result file (e.g. {missing[0]}.txt)"
                               f"{hint}; if that is right, allow it (eval --allow-missing)")
    if missing:
        msg = (f"{result_dir}: {len(missing)} of {n} frames have no result file; "
               f"they count as frames without detections")
        log(f"warning: {msg}") if log is not None else warnings.warn(msg)
    cls = current_class.lower()
    if not any((np.char.lower(np.asarray(lab.type).astype(str)) == cls).any() for lab in gt.values() if len(lab)):
        raise KittiFormatError(f"{label_dir}: no {current_class} object in the {n} label files (types found: "
                               f"{_type_counts(gt)}); is --class right?")
    n_dt = sum(len(lab) for lab in dt.values())
    if n_dt == 0 and not allow_empty:
        got = (f"all {len(dt)} result files are empty" if dt else "no frame has a result file") + (
            f" ({len(missing)} of the {n} frames have none)" if missing and dt else "")
        raise KittiFormatError(f"{result_dir}: the results hold no object of class {current_class}: {got}; if "
                               f"empty results are meant, pass --allow-empty")
    if n_dt and not any((np.char.lower(np.asarray(lab.type).astype(str)) == cls).any() for lab in dt.values() if len(lab)):
        raise KittiFormatError(f"{result_dir}: {n_dt} result rows, none of class {current_class} (types found: "
                               f"{_type_counts(dt)}); is --class right?")
    return evaluate(gt, dt, current_class=current_class, protocol=protocol)


# ------------------------------------------------------------------------------------------ output

def quantisation_note(result: EvalResult) -> str:
    """One line when a difficulty has 40 or fewer valid GT (or none): its AP40 is then quantised, and the
    port's get_thresholds (at most one score threshold per true positive) keeps even the GT as results
    below 100. "" when every difficulty has more."""
    few = [f"{d} {result.num_valid_gt[d]}" for d in DIFFICULTIES if 0 < result.num_valid_gt.get(d, 0) <= N_SAMPLE_PTS - 1]
    none = [d for d in DIFFICULTIES if d in result.num_valid_gt and result.num_valid_gt[d] == 0]
    parts = []
    if few:
        parts.append(f"only {', '.join(few)} valid GT: AP40 there is quantised and cannot reach 100 even for "
                     f"perfect results (the port needs > {N_SAMPLE_PTS - 1} valid GT)")
    if none:
        parts.append(f"no valid GT for {', '.join(none)}: its AP is 0 by definition")
    return ("note: " + "; ".join(parts)) if parts else ""


def format_table(result: EvalResult) -> str:
    """Printable table of AP40 and AP11 for both overlap sets."""
    lines = [f"{result.current_class} ({result.protocol} protocol): {result.num_frames} frames, "
             f"{result.num_gt} GT, {result.num_dt} detections; valid GT E/M/H = "
             + "/".join(str(result.num_valid_gt.get(d, 0)) for d in DIFFICULTIES)]
    note = quantisation_note(result)
    if note:
        lines.append(note)
    for g in GROUPS:
        mo = result.min_overlaps.get(g, {})
        for name, table in (("AP40", result.ap40), ("AP11", result.ap11)):
            lines.append(f"{name} @ bbox {mo.get('bbox', 0):.2f}, bev {mo.get('bev', 0):.2f}, "
                         f"3d {mo.get('3d', 0):.2f}      Easy  Moderate     Hard")
            for m in METRICS + ("aos",):
                vals = table[g][m]
                lines.append(f"  {m:<5}" + " " * 30 + "".join(f"{vals[d]:9.4f}" for d in DIFFICULTIES))
    return "\n".join(lines)


def plot_pr_curves(result: EvalResult, path) -> list[Path]:
    """``path`` (PNG) and its SVG: precision (or orientation similarity) against recall step i/40, one panel
    per metric and overlap set (rows: iou_0.7, iou_0.5), Easy / Moderate / Hard with AP40 in the legend."""
    from neurocs import charts
    return charts.save(charts.pr_curves(result, METRICS + ("aos",), GROUPS, DIFFICULTIES), path)
