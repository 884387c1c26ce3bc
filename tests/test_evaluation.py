"""KITTI evaluator: hand-computed APs, ignore rules (Van, DontCare, heights), sub-splits, files, a slow
per-frame Python transcription of the port's algorithm that the fast path must match exactly, and the
official port's own AP values on an in-tree fixture (tests/fixtures/kitti_eval, scripts/kitti_port_fixture.py).

The devkit's constants are written here, not imported from the code under test: a changed threshold in
neurocs.data.difficulty / neurocs.evaluation fails the constant test and every comparison with the reference."""
import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from neurocs import evaluation as E
from neurocs.evaluation import EvalResult, evaluate, evaluate_dirs, format_table, min_overlaps_for, plot_pr_curves
from neurocs.geometry.iou import bev_boxes_from_kitti, bev_iou_reference, iou_3d_reference
from neurocs.data.kitti import Labels, read_label, write_label

# The KITTI devkit (kitti_object_eval_python/eval.py: clean_data and get_official_eval_result, as in
# second.pytorch / OpenPCDet / mmdetection3d; the C++ evaluate_object_3d_offline.cpp has the same values):
MIN_HEIGHT = (40, 25, 25)              # px: Easy, Moderate, Hard
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
CLASSES = ("car", "pedestrian", "cyclist", "van", "person_sitting", "truck")    # class_to_name 0..5
OVERLAP_0_7 = ((0.7, 0.5, 0.5, 0.7, 0.5, 0.7),           # rows: bbox, bev, 3d; columns: CLASSES
               (0.7, 0.5, 0.5, 0.7, 0.5, 0.7),
               (0.7, 0.5, 0.5, 0.7, 0.5, 0.7))
OVERLAP_0_5 = ((0.7, 0.5, 0.5, 0.7, 0.5, 0.5),
               (0.5, 0.25, 0.25, 0.5, 0.25, 0.5),
               (0.5, 0.25, 0.25, 0.5, 0.25, 0.5))
N_SAMPLE_PTS = 41
DIFFICULTIES = ("easy", "moderate", "hard")
METRICS = ("bbox", "bev", "3d")
ALL = METRICS + ("aos",)
FIXTURE = Path(__file__).resolve().parent / "fixtures" / "kitti_eval"


def _devkit_overlaps(cls: str) -> dict:
    c = CLASSES.index(cls.lower())
    return {g: {m: tab[k][c] for k, m in enumerate(METRICS)} for g, tab in (("iou_0.7", OVERLAP_0_7),
                                                                            ("iou_0.5", OVERLAP_0_5))}


def test_constants_are_the_devkits():
    from neurocs.data import difficulty
    for mod in (difficulty, E):
        assert tuple(mod.MIN_HEIGHT) == MIN_HEIGHT and tuple(mod.MAX_OCCLUSION) == MAX_OCCLUSION
        assert tuple(mod.MAX_TRUNCATION) == MAX_TRUNCATION
    assert E.N_SAMPLE_PTS == N_SAMPLE_PTS and E.DIFFICULTIES == DIFFICULTIES and E.METRICS == METRICS
    for cls in CLASSES:
        assert min_overlaps_for(cls) == _devkit_overlaps(cls), cls
    assert min_overlaps_for("Car") == {"iou_0.7": {"bbox": 0.7, "bev": 0.7, "3d": 0.7},
                                       "iou_0.5": {"bbox": 0.7, "bev": 0.5, "3d": 0.5}}


def _cars(rng, n, height_px=60.0, occ=0, trunc=0.0, types=None, x_spacing=6.0):
    """n cars side by side in one frame, each with a 2D box of the given pixel height."""
    x = (np.arange(n) - n / 2) * x_spacing
    z = rng.uniform(15, 30, n)
    ry = rng.uniform(-np.pi, np.pi, n)
    bbox = np.stack([100 + 150 * np.arange(n), np.full(n, 150.0), 100 + 150 * np.arange(n) + 80,
                     150.0 + np.broadcast_to(height_px, (n,))], 1)
    return Labels.from_arrays(types or ["Car"] * n, np.full(n, trunc), np.full(n, occ), ry - np.arctan2(x, z), bbox,
                              np.tile([1.5, 1.6, 3.9], (n, 1)), np.stack([x, np.full(n, 1.7), z], 1), ry)


def _with_scores(lab: Labels, scores) -> Labels:
    out = lab.subset(np.arange(len(lab)))
    out.score = np.asarray(scores, np.float64).reshape(len(lab))
    return out


def _easy_set(n_frames=20, per_frame=3, seed=0):
    rng = np.random.default_rng(seed)
    return {f"{i:06d}": _cars(rng, per_frame) for i in range(n_frames)}


def _assert_all(res: EvalResult, value, metrics=ALL, groups=("iou_0.7", "iou_0.5"), tables=("ap40", "ap11")):
    for t in tables:
        for g in groups:
            for m in metrics:
                for d in DIFFICULTIES:
                    v = getattr(res, t)[g][m][d]
                    assert v == pytest.approx(value, abs=1e-9), (t, g, m, d, v)


# ------------------------------------------------------------------------------------------ basics

def test_gt_as_results_scores_100():
    # 60 easy cars (> 40 valid GT at every difficulty): get_thresholds picks 41 thresholds, precision 1
    gt = _easy_set()
    res = evaluate(gt, gt)
    _assert_all(res, 100.0)
    assert res.num_gt == 60 and res.num_dt == 60 and res.num_frames == 20
    assert res.num_valid_gt == {"easy": 60, "moderate": 60, "hard": 60}


def test_fewer_than_40_gt_caps_ap40_like_the_port():
    # 10 valid GT, all found with score 1: get_thresholds keeps all 10 TP scores (recall steps of 1/10 >
    # 1/40), so precision = 1 at entries 0..9 and 0 after. AP40 = (entries 1..9) 9/40 = 22.5;
    # AP11 = entries 0, 4, 8 -> 3/11 = 27.2727.
    gt = _easy_set(n_frames=5, per_frame=2)
    res = evaluate(gt, gt)
    _assert_all(res, 22.5, tables=("ap40",))
    _assert_all(res, 300 / 11, tables=("ap11",))


def test_hand_computed_interleaved_false_positives():
    # 40 frames, one valid car each. Detection k (frame k) has score 1 - k/100; even k is the GT copy (TP),
    # odd k is moved 8 m and 300 px away (FP, and its GT is a FN). TP scores: s_0, s_2, ..., s_38 (20).
    # get_thresholds (num_gt = 40, recall step 1/40 = 1/num_gt): every TP score becomes a threshold.
    # At threshold s_2m: m + 1 TP and m FP -> precision p_m = (m + 1) / (2m + 1), decreasing, so the
    # suffix max keeps it. AP40 = sum_{m=1..19} p_m / 40; AP11 = (p_0 + p_4 + p_8 + p_12 + p_16) / 11.
    rng = np.random.default_rng(1)
    gt, dt = {}, {}
    for k in range(40):
        g = _cars(rng, 1)
        d = _with_scores(g, [1 - k / 100])
        if k % 2:
            d.loc[:, 0] += 8.0
            d.bbox[:, [0, 2]] += 300.0
        gt[f"{k:06d}"], dt[f"{k:06d}"] = g, d
    p = [(m + 1) / (2 * m + 1) for m in range(20)]
    ap40 = sum(p[1:]) / 40 * 100          # = 25.5996
    ap11 = sum(p[0:20:4]) / 11 * 100      # = (1 + 5/9 + 9/17 + 13/25 + 17/33) / 11 = 28.3647
    res = evaluate(gt, dt)
    _assert_all(res, ap40, tables=("ap40",))
    _assert_all(res, ap11, tables=("ap11",))
    assert ap40 == pytest.approx(25.59959, abs=1e-4) and ap11 == pytest.approx(28.36472, abs=1e-4)


def test_single_tp_and_low_scored_fp():
    # 2 valid GT, one found (score 0.9), one FP elsewhere with score 0.8. TP scores [0.9] -> one threshold
    # 0.9; there the FP (0.8 < 0.9) is not counted: tp 1, fp 0, fn 1 -> precision[0] = 1, rest 0.
    # AP40 = 0 (entry 0 is not used), AP11 = 1/11 = 9.0909.
    rng = np.random.default_rng(2)
    g = _cars(rng, 2)
    d = _with_scores(g.subset([0, 1]), [0.9, 0.8])
    d.loc[1, 0] += 10.0
    d.bbox[1, [0, 2]] += 500.0
    res = evaluate({"000000": g}, {"000000": d})
    _assert_all(res, 0.0, tables=("ap40",))
    _assert_all(res, 100 / 11, tables=("ap11",))


def test_shifted_copy_scores_lower_in_3d_only():
    gt = _easy_set(seed=3)
    dt = {}
    for k, g in gt.items():
        d = _with_scores(g, np.linspace(0.9, 0.5, len(g)))
        d.loc[:, 2] += 0.6            # 60 cm further: 3D / BEV IoU = (3.9 - 0.6 ...) < 0.7 for most yaws
        dt[k] = d
    res = evaluate(gt, dt)
    _assert_all(res, 100.0, metrics=("bbox", "aos"))
    for d in DIFFICULTIES:
        assert res.ap40["iou_0.7"]["3d"][d] < 90
        assert res.ap40["iou_0.7"]["bev"][d] < 90
        assert res.ap40["iou_0.5"]["3d"][d] >= res.ap40["iou_0.7"]["3d"][d]


def test_empty_results_score_zero():
    gt = _easy_set()
    res = evaluate(gt, {})
    _assert_all(res, 0.0)
    assert res.num_dt == 0
    res2 = evaluate(gt, {k: Labels() for k in gt})
    _assert_all(res2, 0.0)


def test_frames_without_any_ground_truth():
    # no GT row in any frame, detections in one: nothing is valid, every AP is 0, nothing fails
    rng = np.random.default_rng(13)
    dt = {"000000": _with_scores(_cars(rng, 2), [0.9, 0.4])}
    res = evaluate({"000000": Labels(), "000001": Labels()}, dt)
    _assert_all(res, 0.0)
    assert res.num_gt == 0 and res.num_dt == 2 and res.num_valid_gt == {"easy": 0, "moderate": 0, "hard": 0}


def test_a_detection_of_another_class_takes_no_ground_truth():
    # 10 frames, two cars each: one found by a Car detection (score 0.9), the other covered only by a
    # Pedestrian detection scored above it (0.95, so no threshold drops it; not looked at for Car): half
    # the cars are missed, so recall stops at 1/2
    rng = np.random.default_rng(14)
    gt, dt = {}, {}
    for k in range(10):
        g = _cars(rng, 2)
        d = _with_scores(g, [0.9, 0.95])
        d.type = np.array(["Car", "Pedestrian"], dtype="<U16")
        gt[f"{k:06d}"], dt[f"{k:06d}"] = g, d
    res = evaluate(gt, dt)
    for m in METRICS:
        rec = res.curves["iou_0.7"][m]["moderate"]["recall"]
        assert rec[0] == pytest.approx(0.5) and rec.max() == pytest.approx(0.5), (m, rec[:3])


def test_aos_penalizes_flipped_orientation():
    # all boxes exact but alpha off by pi: similarity (1 + cos pi) / 2 = 0 -> AOS 0, bbox 100
    gt = _easy_set(seed=4)
    dt = {k: _with_scores(g, np.ones(len(g))) for k, g in gt.items()}
    for d in dt.values():
        d.alpha = d.alpha + np.pi
    res = evaluate(gt, dt)
    _assert_all(res, 100.0, metrics=("bbox",))
    _assert_all(res, 0.0, metrics=("aos",))
    # alpha = -10 (not estimated): AOS is not evaluated
    for d in dt.values():
        d.alpha[:] = -10
    res = evaluate(gt, dt)
    assert not res.aos_evaluated and math.isnan(res.ap40["iou_0.7"]["aos"]["easy"])
    assert res.to_json()["AP40"]["aos"]["easy"] is None


def test_sub_split_ignores_other_frames():
    gt = _easy_set(n_frames=30, seed=5)
    rng = np.random.default_rng(6)
    dt = {k: _with_scores(g, rng.uniform(0.2, 1, len(g))) for k, g in gt.items()}
    for i in range(30, 40):   # results for frames outside the split: wildly wrong, must not count
        dt[f"{i:06d}"] = _with_scores(_cars(rng, 5), rng.uniform(0.5, 1, 5))
    full = evaluate(gt, dt)
    _assert_all(full, 100.0)
    sub_keys = sorted(gt)[:15]
    sub = evaluate({k: gt[k] for k in sub_keys}, dt)
    assert sub.num_frames == 15 and sub.num_gt == 45
    # 45 valid GT, all matched with distinct scores -> 41 thresholds, precision 1
    _assert_all(sub, 100.0)


# ------------------------------------------------------------------------------------------ ignore rules

def test_van_is_ignored_for_car():
    gt = _easy_set(seed=7)
    rng = np.random.default_rng(8)
    dt = {k: _with_scores(g, np.full(len(g), 0.9)) for k, g in gt.items()}
    gt_van, dt_van, gt_truck = {}, {}, {}
    for k in gt:
        van = _cars(rng, 1, types=["Van"])
        van.loc[:, 0] += 40.0
        van.bbox[:, [0, 2]] += 700.0
        gt_van[k] = Labels.concatenate([gt[k], van])
        truck = van.subset([0])
        truck.type = np.array(["Truck"], dtype="<U16")
        gt_truck[k] = Labels.concatenate([gt[k], truck])
        car_on_van = _with_scores(van, [0.95])
        car_on_van.type = np.array(["Car"], dtype="<U16")
        dt_van[k] = Labels.concatenate([dt[k], car_on_van])
    # a Car detection on a Van GT is matched to an ignored GT: neither TP nor FP -> still 100
    _assert_all(evaluate(gt_van, dt_van), 100.0)
    # on a Truck (not a neighbouring class) the same detection is a FP scored above every TP (0.95 > 0.9):
    # at the single threshold 0.9, 60 TP + 20 FP -> precision 0.75 at all 41 entries -> AP 75
    _assert_all(evaluate(gt_truck, dt_van), 75.0, metrics=METRICS)
    # a "Van" detection is not of the evaluated class: ignored entirely
    dt_vtype = {}
    for k in gt:
        v = dt_van[k].subset(np.arange(len(dt_van[k])))
        v.type = v.type.copy()
        v.type[-1] = "Van"
        dt_vtype[k] = v
    _assert_all(evaluate(gt_truck, dt_vtype), 100.0)


def test_dontcare_absorbs_2d_false_positives_only():
    gt = _easy_set(seed=9)
    rng = np.random.default_rng(10)
    gt_dc, dt_dc = {}, {}
    for k, g in gt.items():
        dc = Labels.from_arrays(["DontCare"], [-1], [-1], [-10], [[900, 100, 1100, 260]], [[-1, -1, -1]],
                                [[-1000, -1000, -1000]], [-10])
        gt_dc[k] = Labels.concatenate([g, dc])
        fp = _with_scores(_cars(rng, 1), [2.0])     # highest score, 2D box inside the DontCare region
        fp.bbox[:] = [950, 120, 1050, 230]
        fp.loc[:, 0] += 30.0
        dt_dc[k] = Labels.concatenate([_with_scores(g, np.ones(len(g))), fp])
    for protocol in ("python", "devkit"):
        res = evaluate(gt_dc, dt_dc, protocol=protocol)
        _assert_all(res, 100.0, metrics=("bbox", "aos"))        # DontCare: not a FP in 2D
        # but a FP in BEV / 3D (port; devkit: the DontCare 3D box sits at -1000): one threshold (score 1),
        # 60 TP + 20 FP -> precision 0.75 everywhere -> AP 75
        _assert_all(res, 75.0, metrics=("bev", "3d"))
    # without the DontCare rows the detection is a top-ranked FP in 2D as well
    _assert_all(evaluate(gt, dt_dc), 75.0, metrics=("bbox", "aos"))
    # the port matches the name "DontCare" exactly, the devkit case-insensitively
    gt_lc = {k: g.subset(np.arange(len(g))) for k, g in gt_dc.items()}
    for g in gt_lc.values():
        g.type = np.where(g.type == "DontCare", "dontcare", g.type).astype("<U16")
    assert evaluate(gt_lc, dt_dc, protocol="python").ap40["iou_0.7"]["bbox"]["easy"] == pytest.approx(75.0)
    assert evaluate(gt_lc, dt_dc, protocol="devkit").ap40["iou_0.7"]["bbox"]["easy"] == pytest.approx(100.0)


def test_height_boundary_port_vs_devkit():
    # A GT exactly 40 px tall: the port ignores it for Easy (height <= 40), the devkit keeps it (< 40).
    rng = np.random.default_rng(11)
    gt = {"000000": _cars(rng, 3, height_px=40.0), "000001": _cars(rng, 3, height_px=40.5)}
    assert evaluate(gt, gt, protocol="python").num_valid_gt["easy"] == 3
    assert evaluate(gt, gt, protocol="devkit").num_valid_gt["easy"] == 6
    # moderate / hard (min 25 px) keep both
    assert evaluate(gt, gt, protocol="python").num_valid_gt["moderate"] == 6


def test_difficulty_masks_occlusion_truncation():
    rng = np.random.default_rng(12)
    gt = {"000000": Labels.concatenate([_cars(rng, 2, occ=0, trunc=0.1), _cars(rng, 2, occ=1, trunc=0.1),
                                        _cars(rng, 2, occ=2, trunc=0.4), _cars(rng, 2, occ=0, trunc=0.6),
                                        _cars(rng, 2, height_px=30.0), _cars(rng, 2, occ=3)])}
    # easy: occ <= 0, trunc <= 0.15, h > 40 -> 2 (+ 2 of the last group? occ 3 > 2: no) = 2 + 0
    # moderate: occ <= 1, trunc <= 0.3, h > 25 -> 2 + 2 + 2 (h 30) = 6; hard: occ <= 2, trunc <= 0.5 -> 8
    assert evaluate(gt, gt).num_valid_gt == {"easy": 2, "moderate": 6, "hard": 8}


# ------------------------------------------------------------------------------------------ reference

_CLASSES = {"car": "van", "pedestrian": "person_sitting"}


def _ref_image_overlap(dt_boxes, gt_boxes, criterion):
    out = np.zeros((len(dt_boxes), len(gt_boxes)))
    for n, a in enumerate(dt_boxes):
        for k, b in enumerate(gt_boxes):
            iw = min(a[2], b[2]) - max(a[0], b[0])
            ih = min(a[3], b[3]) - max(a[1], b[1])
            if iw > 0 and ih > 0:
                area_a = (a[2] - a[0]) * (a[3] - a[1])
                area_b = (b[2] - b[0]) * (b[3] - b[1])
                ua = {-1: area_a + area_b - iw * ih, 0: area_a, 1: area_b}[criterion]
                out[n, k] = iw * ih / ua
    return out


def _ref_clean(g: Labels, d: Labels, cls, diff, devkit):
    ig_gt, ig_dt, n_valid = [], [], 0
    for i in range(len(g)):
        name = g.type[i].lower()
        valid = 1 if name == cls else (0 if name == _CLASSES.get(cls) else -1)
        h = g.bbox[i, 3] - g.bbox[i, 1]
        small = h < MIN_HEIGHT[diff] if devkit else h <= MIN_HEIGHT[diff]
        ignore = g.occluded[i] > MAX_OCCLUSION[diff] or g.truncated[i] > MAX_TRUNCATION[diff] or small
        if valid == 1 and not ignore:
            ig_gt.append(0)
            n_valid += 1
        elif valid == 0 or (ignore and valid == 1):
            ig_gt.append(1)
        else:
            ig_gt.append(-1)
    for j in range(len(d)):
        if abs(d.bbox[j, 3] - d.bbox[j, 1]) < MIN_HEIGHT[diff]:
            ig_dt.append(1)
        else:
            ig_dt.append(0 if d.type[j].lower() == cls else -1)
    return ig_gt, ig_dt, n_valid


def _ref_stats(ov, dc_ov, g, d, ig_gt, ig_dt, min_ov, thresh, compute_fp, compute_aos, use_dc):
    nd = len(d)
    assigned = [False] * nd
    below = [compute_fp and d.score[j] < thresh for j in range(nd)]
    tp = fp = fn = 0
    scores, deltas = [], []
    for i in range(len(g)):
        if ig_gt[i] == -1:
            continue
        best, found, max_ov, took_ignored = -1, None, 0.0, False
        for j in range(nd):
            if ig_dt[j] == -1 or assigned[j] or below[j]:
                continue
            o = ov[j, i]
            if o <= min_ov:
                continue
            if not compute_fp:
                if found is None or d.score[j] > found:
                    best, found = j, d.score[j]
            elif ig_dt[j] == 0 and (o > max_ov or took_ignored):
                best, found, max_ov, took_ignored = j, 1.0, o, False
            elif found is None and ig_dt[j] == 1:
                best, found, took_ignored = j, 1.0, True
        if found is None:
            fn += ig_gt[i] == 0
        elif ig_gt[i] == 1 or ig_dt[best] == 1:
            assigned[best] = True
        else:
            tp += 1
            scores.append(d.score[best])
            deltas.append(g.alpha[i] - d.alpha[best])
            assigned[best] = True
    sim = -1.0
    if compute_fp:
        fp = sum(1 for j in range(nd) if not (assigned[j] or ig_dt[j] != 0 or below[j]))
        if use_dc:
            for k in range(dc_ov.shape[1]):
                for j in range(nd):
                    if not (assigned[j] or ig_dt[j] != 0 or below[j]) and dc_ov[j, k] > min_ov:
                        assigned[j] = True
                        fp -= 1
        if compute_aos and (tp > 0 or fp > 0):
            sim = sum((1 + math.cos(x)) / 2 for x in deltas)
    return tp, fp, fn, sim, scores


def _ref_thresholds(scores, n_gt):
    scores = sorted(scores, reverse=True)
    out, cur = [], 0.0
    for i, s in enumerate(scores):
        l_rec = (i + 1) / n_gt
        r_rec = (i + 2) / n_gt if i < len(scores) - 1 else l_rec
        if (r_rec - cur) < (cur - l_rec) and i < len(scores) - 1:
            continue
        out.append(s)
        cur += 1 / 40.0
    return out


def _reference_evaluate(gt, dt, cls="car", devkit=False):
    """Per-frame loops over the port's algorithm with the slow pure-Python IoU references."""
    frames = sorted(gt)
    dts = {k: dt.get(k, Labels()) for k in frames}
    first = next((dts[k] for k in frames if len(dts[k])), None)
    compute_aos = (not any((dts[k].alpha == -10).any() for k in frames)) if devkit else \
        (first is None or first.alpha[0] != -10)
    ov = {}
    for k in frames:
        g, d = gt[k], dts[k]
        is_dc = np.char.lower(g.type.astype(str)) == "dontcare" if devkit else g.type == "DontCare"
        bev_g = bev_boxes_from_kitti(g.loc, g.dims, g.ry)
        bev_d = bev_boxes_from_kitti(d.loc, d.dims, d.ry)
        ov[k] = {
            "bbox": (_ref_image_overlap(d.bbox, g.bbox, -1), _ref_image_overlap(d.bbox, g.bbox[is_dc], 0)),
            "bev": (bev_iou_reference(bev_d, bev_g), bev_iou_reference(bev_d, bev_g[is_dc], 0)),
            "3d": (iou_3d_reference(d.loc, d.dims, d.ry, g.loc, g.dims, g.ry),
                   iou_3d_reference(d.loc, d.dims, d.ry, g.loc[is_dc], g.dims[is_dc], g.ry[is_dc], 0)),
        }
    out = {}
    for group, mos in _devkit_overlaps(cls).items():
        for m in METRICS:
            for diff in range(3):
                cleaned = {k: _ref_clean(gt[k], dts[k], cls, diff, devkit) for k in frames}
                n_gt = sum(c[2] for c in cleaned.values())
                aos_here = compute_aos and m == "bbox"
                use_dc = devkit or m == "bbox"
                scores = []
                for k in frames:
                    scores += _ref_stats(ov[k][m][0], ov[k][m][1], gt[k], dts[k], cleaned[k][0], cleaned[k][1],
                                         mos[m], 0.0, False, False, use_dc)[4]
                thr = _ref_thresholds(scores, n_gt) if scores else []
                pr = np.zeros((len(thr), 4))
                for k in frames:
                    for t, th in enumerate(thr):
                        tp, fp, fn, sim, _ = _ref_stats(ov[k][m][0], ov[k][m][1], gt[k], dts[k], cleaned[k][0],
                                                        cleaned[k][1], mos[m], th, True, aos_here, use_dc)
                        pr[t] += [tp, fp, fn, sim if sim != -1 else 0.0]
                prec, aos = np.zeros(41), np.zeros(41)
                for t in range(len(thr)):
                    prec[t] = pr[t, 0] / (pr[t, 0] + pr[t, 1])
                    aos[t] = pr[t, 3] / (pr[t, 0] + pr[t, 1])
                prec = np.array([prec[i:].max() for i in range(41)])
                aos = np.array([aos[i:].max() for i in range(41)])
                dn = DIFFICULTIES[diff]
                out[("ap40", group, m, dn)] = prec[1:].sum() / 40 * 100
                out[("ap11", group, m, dn)] = prec[::4].sum() / 11 * 100
                if m == "bbox" and compute_aos:
                    out[("ap40", group, "aos", dn)] = aos[1:].sum() / 40 * 100
                    out[("ap11", group, "aos", dn)] = aos[::4].sum() / 11 * 100
    return out


def _random_world(seed, n_frames=60):
    """Frames with Car / Van / Pedestrian / DontCare GT of all difficulties and noisy, partly wrong results."""
    rng = np.random.default_rng(seed)
    gt, dt = {}, {}
    for f in range(n_frames):
        n = int(rng.integers(0, 11))
        types = rng.choice(["Car", "Car", "Car", "Car", "Van", "Pedestrian", "DontCare"], n)
        x = rng.uniform(-12, 12, n)
        z = rng.uniform(5, 50, n)
        dims = np.c_[rng.uniform(1.3, 1.8, n), rng.uniform(1.5, 1.9, n), rng.uniform(3.4, 4.6, n)]
        ry = rng.uniform(-np.pi, np.pi, n)
        y = rng.uniform(1.5, 1.9, n)
        hpx = rng.choice([20.0, 25.0, 30.0, 40.0, 41.0, 60.0, 90.0], n)   # includes the boundaries
        u = rng.uniform(0, 1100, n)
        v = rng.uniform(100, 200, n)
        bbox = np.c_[u, v, u + hpx * 1.5, v + hpx]
        occ = rng.choice([0, 0, 1, 2, 3], n)
        trunc = rng.choice([0.0, 0.1, 0.15, 0.2, 0.3, 0.45, 0.7], n)
        loc = np.c_[x, y, z]
        dc = types == "DontCare"
        loc[dc], dims[dc], ry[dc], occ[dc], trunc[dc] = -1000, -1, -10, -1, -1
        alpha = np.where(dc, -10, ry - np.arctan2(x, z))
        gt[f"{f:06d}"] = Labels.from_arrays(types, trunc, occ, alpha, bbox, dims, loc, ry)
        # results: noisy copies of most non-DontCare GT, plus false positives (some in DontCare regions)
        keep = np.flatnonzero((~dc) & (rng.uniform(size=n) < 0.8))
        m = len(keep)
        d_loc = loc[keep] + rng.normal(0, 0.08, (m, 3)) * [1, 0.5, 2]
        d_dims = dims[keep] * rng.normal(1, 0.05, (m, 3))
        d_ry = ry[keep] + rng.normal(0, 0.08, m)
        d_bbox = bbox[keep] + rng.normal(0, 1.5, (m, 4))
        d_types = np.where(rng.uniform(size=m) < 0.9, "Car", "Pedestrian")
        k_fp = int(rng.integers(0, 4))
        fp_loc = np.c_[rng.uniform(-12, 12, k_fp), rng.uniform(1.5, 1.9, k_fp), rng.uniform(5, 50, k_fp)]
        fp_bbox = np.c_[rng.uniform(0, 1100, k_fp), rng.uniform(100, 200, k_fp)]
        fp_bbox = np.c_[fp_bbox, fp_bbox + rng.uniform(20, 80, (k_fp, 2))]
        dcs = np.flatnonzero(dc)
        if len(dcs) and k_fp:
            fp_bbox[0] = bbox[dcs[0]] + [2, 2, -2, -2]
        all_loc = np.r_[d_loc, fp_loc]
        all_ry = np.r_[d_ry, rng.uniform(-np.pi, np.pi, k_fp)]
        scores = np.round(rng.uniform(0, 1, m + k_fp), 2)                 # ties on purpose
        dt[f"{f:06d}"] = Labels.from_arrays(
            np.r_[d_types, ["Car"] * k_fp], np.zeros(m + k_fp), np.zeros(m + k_fp),
            all_ry - np.arctan2(all_loc[:, 0], all_loc[:, 2]), np.r_[d_bbox, fp_bbox],
            np.r_[d_dims, np.tile([1.5, 1.6, 3.9], (k_fp, 1))], all_loc, all_ry, scores)
    return gt, dt


@pytest.mark.parametrize("seed,protocol", [(20, "python"), (21, "devkit")])
def test_matches_slow_reference_transcription(seed, protocol):
    gt, dt = _random_world(seed)
    ref = _reference_evaluate(gt, dt, devkit=protocol == "devkit")
    res = evaluate(gt, dt, protocol=protocol)
    worst = 0.0
    for (table, g, m, d), v in ref.items():
        got = getattr(res, table)[g][m][d]
        worst = max(worst, abs(got - v))
        assert got == pytest.approx(v, abs=1e-9), (table, g, m, d, got, v)
    print(f"{protocol}: {len(ref)} AP values, max |fast - reference| = {worst:.2e}; "
          f"moderate 3D AP40 = {res.ap40['iou_0.7']['3d']['moderate']:.2f} / {res.ap40['iou_0.5']['3d']['moderate']:.2f}")
    for g in ("iou_0.7", "iou_0.5"):                          # a non-trivial case
        assert 5 < res.ap40[g]["3d"]["moderate"] < 95 and 5 < res.ap11[g]["bev"]["hard"] < 95


def _fixture_port() -> dict:
    return json.loads((FIXTURE / "official_port.json").read_text())


def test_fixture_files_are_the_ones_the_port_read():
    """The fixture is what scripts/kitti_port_fixture.py writes (its seeded generator, byte for byte), so
    official_port.json belongs to these files."""
    import importlib.util
    import tempfile
    spec = importlib.util.spec_from_file_location("kitti_port_fixture", Path(__file__).resolve().parents[1] / "scripts"
                                                  / "kitti_port_fixture.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    with tempfile.TemporaryDirectory() as d:
        mod.write_fixture(Path(d))
        for sub in ("label_2", "results"):
            names = sorted(p.name for p in (FIXTURE / sub).glob("*.txt"))
            assert names == sorted(p.name for p in (Path(d) / sub).glob("*.txt")) and len(names) == mod.FRAMES
            for n in names:
                assert (FIXTURE / sub / n).read_bytes() == (Path(d) / sub / n).read_bytes(), f"{sub}/{n}"
    assert _fixture_port()["frames"] == mod.FRAMES and "OpenPCDet@" in _fixture_port()["port"]


def test_matches_the_official_port_on_the_in_tree_fixture():
    """AP11 / AP40 of every metric, difficulty and overlap set equal the official Python port's, run on the
    same files (scripts/kitti_port_fixture.py; its rotated IoU in numba's CUDA simulator). The figures are
    the port's output, not ours: the slow reference below reproduces them independently too."""
    port = _fixture_port()
    res = evaluate_dirs(FIXTURE / "label_2", FIXTURE / "results")
    gt = {p.stem: read_label(p) for p in sorted((FIXTURE / "label_2").glob("*.txt"))}
    # the valid GT per difficulty by the devkit's rule (Car, occlusion / truncation at most, taller than)
    valid = {d: sum(int(((g.type == "Car") & (g.occluded <= MAX_OCCLUSION[k]) & (g.truncated <= MAX_TRUNCATION[k])
                         & (g.bbox[:, 3] - g.bbox[:, 1] > MIN_HEIGHT[k])).sum()) for g in gt.values())
             for k, d in enumerate(DIFFICULTIES)}
    assert res.num_valid_gt == valid and 0 < valid["easy"] < valid["moderate"] < valid["hard"]
    dt = {p.stem: read_label(p, result=True) for p in sorted((FIXTURE / "results").glob("*.txt"))}
    ref = _reference_evaluate(gt, dt)
    n = 0
    for table, ours in (("AP11", res.ap11), ("AP40", res.ap40)):
        for g in ("iou_0.7", "iou_0.5"):
            for m in ALL:
                for d in DIFFICULTIES:
                    want = port[table][g][m][d]
                    assert ours[g][m][d] == pytest.approx(want, abs=1e-9), (table, g, m, d, ours[g][m][d], want)
                    assert ref[(table.lower(), g, m, d)] == pytest.approx(want, abs=1e-9), (table, g, m, d, "reference")
                    n += 1
    assert n == 48
    assert 5 < port["AP40"]["iou_0.7"]["3d"]["moderate"] < 95          # a non-trivial case
    assert len({round(port["AP40"]["iou_0.5"][m]["moderate"], 6) for m in ALL}) == 4


# ------------------------------------------------------------------------------------------ files, output

def test_evaluate_dirs_subsplit_missing_results_and_outputs(tmp_path):
    gt, dt = _random_world(30, n_frames=12)
    (tmp_path / "label_2").mkdir()
    (tmp_path / "res" / "data").mkdir(parents=True)
    for k, g in gt.items():
        write_label(tmp_path / "label_2" / f"{k}.txt", g)
    for k in sorted(dt)[:9]:                                # 3 frames without result files
        write_label(tmp_path / "res" / "data" / f"{k}.txt", dt[k], with_score=True)
    with pytest.warns(UserWarning, match="3 of 12 frames have no result file"):
        res = evaluate_dirs(tmp_path / "label_2", tmp_path / "res")
    # the files hold 2-decimal values: compare with the in-memory evaluation of what was written
    gt = {k: read_label(tmp_path / "label_2" / f"{k}.txt") for k in gt}
    dt = {k: read_label(tmp_path / "res" / "data" / f"{k}.txt", result=True) for k in sorted(dt)[:9]}
    want = evaluate(gt, dt)
    for g in ("iou_0.7", "iou_0.5"):
        for m in ALL:
            for d in DIFFICULTIES:
                assert res.ap40[g][m][d] == pytest.approx(want.ap40[g][m][d], abs=1e-12)
    sub = sorted(gt)[:5]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res_sub = evaluate_dirs(tmp_path / "label_2", tmp_path / "res" / "data", frame_ids=sub)
    assert res_sub.num_frames == 5
    want_sub = evaluate({k: gt[k] for k in sub}, dt)
    assert res_sub.ap40["iou_0.7"]["3d"]["moderate"] == pytest.approx(want_sub.ap40["iou_0.7"]["3d"]["moderate"], abs=1e-6)

    js = res.to_json()
    json.dumps(js)
    assert set(js["AP40"]) == set(ALL) and set(js["iou_0.5"]["AP11"]["3d"]) == set(DIFFICULTIES)
    table = format_table(res)
    assert "AP40" in table and "3d" in table and "Moderate" in table
    plot_pr_curves(res, tmp_path / "pr.png")
    import cv2
    img = cv2.imread(str(tmp_path / "pr.png"))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 1000
    assert (img < 250).any(axis=-1).mean() > 0.02          # something was drawn


def test_bad_input_raises(tmp_path):
    with pytest.raises(ValueError, match="protocol"):
        evaluate({}, {}, protocol="cpp")
    with pytest.raises(ValueError, match="current_class"):
        evaluate({}, {}, current_class="Tram")
    bad = Labels.from_arrays(["Car"], [0], [0], [0], [[0, 0, 10, 50]], [[1, 1, 1]], [[0, 1, 10]], [0])
    bad.bbox = np.zeros((1, 3))
    with pytest.raises(ValueError, match="frame 000007: field bbox"):
        evaluate({"000007": bad}, {})
    with pytest.raises(Exception, match="label directory not found"):
        evaluate_dirs(tmp_path / "nope", tmp_path)
