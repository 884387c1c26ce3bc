"""Stage 4 variants and error analysis: hand-computed cases."""
from __future__ import annotations

import numpy as np
import pytest

from neurocs import geometry as geo
from stage4_localize import analysis as A
from stage4_localize import calibration as C
from stage4_localize import localize as L
from stage4_localize import matching as M
from stage4_localize import variants as V

P2 = np.array([[7.070493e+02, 0.0, 6.040814e+02, 4.575831e+01],
               [0.0, 7.070493e+02, 1.805066e+02, -3.454157e-01],
               [0.0, 0.0, 1.0, 4.981016e-03]])
_, B = geo.split_p2(P2)


def _gt(centers, yaws, dims=(1.5, 1.6, 4.0), occ=None, matched=None):
    n = len(centers)
    return M.GTMatch(matched=np.ones(n, bool) if matched is None else np.asarray(matched),
                     center=np.asarray(centers, float), dims=np.tile(dims, (n, 1)).astype(float),
                     yaw=np.asarray(yaws, float), occluded=np.zeros(n, np.int64) if occ is None else np.asarray(occ),
                     row=np.arange(n))


def test_box_errors_hand_cases():
    gt = _gt([[1.0, 1.0, 10.0], [-2.0, 1.0, 30.0], [0.0, 1.0, 50.0]], [0.0, 0.5, 1.0], matched=[True, True, False])
    center = np.array([[1.0, 1.0, 11.0], [-1.5, 1.0, 30.0], [0.0, 1.0, 50.0]])
    dims = np.tile([1.5, 1.6, 4.0], (3, 1))
    yaw = np.array([0.0, 0.5 + np.pi, 1.0])
    e = M.box_errors(center, dims, yaw, gt)
    # row 0: 1 m too far at 10 m -> +0.1, no lateral error, same yaw; IoU of two 4 m long boxes shifted 1 m
    # along their width axis (z, width 1.6): overlap 0.6 / (2 * 1.6 - 0.6) = 0.6 / 2.6
    assert e["depth_rel"][0] == pytest.approx(0.1) and e["lateral"][0] == pytest.approx(0.0)
    assert e["yaw_err"][0] == pytest.approx(0.0, abs=1e-9)
    assert e["iou3d"][0] == pytest.approx(0.6 / 2.6, rel=1e-6)
    # row 1: 0.5 m lateral, a flip (180 deg), same footprint -> IoU 1
    assert e["lateral"][1] == pytest.approx(0.5) and e["yaw_err"][1] == pytest.approx(180.0)
    # row 2 unmatched: NaN everywhere
    assert all(np.isnan(e[k][2]) for k in e)
    s = A.summarize_errors(e, gt)
    assert s["all"]["n"] == 2 and s["all"]["flip_rate"] == pytest.approx(0.5)
    assert s["by_distance"]["0-20m"]["n"] == 1 and s["by_distance"]["20-40m"]["n"] == 1
    assert s["by_distance"][">40m"] == {"n": 0}


def test_truncation_and_box_height_tables_bin_by_the_kitti_edges():
    gt = _gt([[1.0, 1.0, 10.0], [-2.0, 1.0, 30.0], [0.0, 1.0, 50.0], [0.0, 1.0, 15.0]], [0.0, 0.5, 1.0, 0.0])
    gt.truncated[:] = [0.0, 0.2, 0.5, 0.3]            # 0.3 falls in >0.3 (the bins are [lo, hi))
    gt.box_height[:] = [60.0, 30.0, 12.0, 25.0]       # 25 px is the first of 25-40px
    e = M.box_errors(gt.center.copy(), gt.dims.copy(), gt.yaw.copy(), gt)
    s = A.summarize_errors(e, gt)
    assert {k: v["n"] for k, v in s["by_truncation"].items()} == {"0": 1, "0.01-0.3": 1, ">0.3": 2}
    assert {k: v["n"] for k, v in s["by_box_height"].items()} == {"0-25px": 1, "25-40px": 2, ">40px": 1}
    assert s["by_box_height"][">40px"]["iou3d_mean"] == pytest.approx(1.0)
    # unmatched detections (NaN) fall in no bin
    gt2 = _gt([[1.0, 1.0, 10.0]], [0.0], matched=[False])
    s2 = A.summarize_errors(M.box_errors(gt2.center.copy(), gt2.dims.copy(), gt2.yaw.copy(), gt2), gt2)
    assert all(v == {"n": 0} for v in s2["by_truncation"].values())


def test_detector_profile_and_expected_iou():
    depth = np.r_[np.full(10, 5.0), np.full(10, 30.0), [45.0]]
    iou = np.r_[np.full(10, 0.8), np.full(10, 0.4), [0.1]]
    prof = C.detector_iou_profile(depth, iou)
    # bins 0-20, 20-40, >40 (only one sample there: fewer than 5 -> the overall mean)
    overall = (8.0 + 4.0 + 0.1) / 21
    assert prof["mean_iou"] == pytest.approx([0.8, 0.4, overall]) and prof["n"] == [10, 10, 1]
    np.testing.assert_allclose(C.expected_detector_iou(prof, [1.0, 19.9, 20.0, 80.0]), [0.8, 0.8, 0.4, overall])


def _base(n=3):
    return V.Base(center=np.array([[0.0, 1.0, 10.0], [2.0, 1.0, 20.0], [-3.0, 1.0, 30.0]])[:n],
                  dims=np.tile([1.5, 1.6, 4.0], (n, 1)), yaw=np.zeros(n), score=np.array([0.9, 0.8, 0.7])[:n],
                  depth=np.array([10.0, 20.0, 30.0])[:n], b=np.tile(B, (n, 1)), in_class=np.ones(n, bool))


def _sol(center, yaw, status):
    n = len(status)
    return L.SolveOutput(yaw=np.asarray(yaw, float), center=np.asarray(center, float), cost=np.zeros(n),
                         status=np.asarray(status), num_points=np.full(n, 100), seconds=0.0)


def test_pnp_hybrid_and_counts():
    base = _base()
    sol = _sol([[0.1, 1.0, 11.0], [np.nan] * 3, [-3.1, 1.0, 28.0]], [0.2, np.nan, 0.3],
               [L.SOLVED, L.FEW_POINTS, L.SOLVED])
    pred_iou = np.array([0.7, 1.0, 0.2])
    pnp = V.pnp_variant(base, sol, pred_iou * base.score, "")
    np.testing.assert_allclose(pnp.score, [0.63, 0.8, 0.14])        # failed row keeps the detector's score
    np.testing.assert_allclose(pnp.center[1], base.center[1])
    assert V.counts(pnp, base.in_class) == {"detections": 3, "pnp": 2, "detector": 1,
                                            "detector_why": {"few_points": 1}}
    fused = V.fusion_variant(base, pnp, "")
    # k = (d + t_z) / (2 t_z) = (10 + 11) / 22 for row 0
    assert fused.extra["k"][0] == pytest.approx(21 / 22)
    np.testing.assert_allclose(fused.dims[0], base.dims[0] * 21 / 22)
    hyb = V.hybrid_variant(base, fused, pred_iou, np.array([0.5, 0.5, 0.5]), "train")
    assert hyb.own.tolist() == [True, False, False]             # row 2: predicted 0.2 < expected 0.5
    np.testing.assert_allclose(hyb.score, [0.7 * 0.9, 0.5 * 0.8, 0.5 * 0.7])
    np.testing.assert_allclose(hyb.center[2], base.center[2])
    assert V.counts(hyb, base.in_class)["detector_why"] == {"few_points": 1, "not_selected": 1}
    resc = V.base_rescored_variant(base, np.array([0.5, 0.5, 0.5]), "train")
    assert not resc.own.any() and np.allclose(resc.score, 0.5 * base.score) and np.allclose(resc.center, base.center)


def test_swap_true_depth_keeps_the_projection():
    base = _base(1)
    sol = _sol([[0.5, 1.2, 12.0]], [0.3], [L.SOLVED])
    pnp = V.pnp_variant(base, sol, base.score, "")
    fused = V.fusion_variant(base, pnp, "")
    gt = _gt([[0.4, 1.1, 15.0]], [0.25])
    sw = V.swap_variants(base, pnp, fused, gt, np.array([0.5]))
    c = sw["swap_true_depth"].center[0]
    assert c[2] == pytest.approx(15.0)
    # the centre's projection through P2 is unchanged by the move along the viewing ray
    uv0, _ = geo.project_rect_to_image(sol.center[:1], P2)
    uv1, _ = geo.project_rect_to_image(c[None], P2)
    np.testing.assert_allclose(uv1, uv0, atol=1e-9)
    assert sw["swap_true_yaw"].yaw[0] == pytest.approx(0.25) and sw["swap_true_score"].score[0] == 0.5
    assert all(v.oracle for v in sw.values())


def test_nocs_record_shrinkage_edges_and_reliability():
    # a 20 x 20 image whose instance 1 covers rows/cols 4..15; exact NOCS varies linearly; the crop window
    # is the image itself sampled at 20 x 20 (pixel centres coincide with the image's)
    H = W = 20
    inst = np.zeros((H, W), np.int32)
    inst[4:16, 4:16] = 1
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    exact = np.stack([(jj - 9.5) / 24.0, (ii - 9.5) / 24.0, np.full((H, W), 0.2)], -1).astype(np.float32)
    pred = 0.5 * exact                                   # shrunk by half toward the centre
    fg = (inst == 1).astype(np.float64)
    log_sigma = np.full((H, W), np.log(0.05))
    dims = np.array([1.0, 1.0, 1.0])                     # h w l = 1 -> error in cm = 100 x NOCS error
    rec = A.nocs_error_record(pred, fg, log_sigma, (0, 0, W, H), exact, inst, 1, dims, 0.5)
    stats = A.summarize_nocs(rec[None], _gt([[0, 1, 10.0]], [0.0]), np.array([0]))
    a = stats["all"]
    assert a["n_pixels"] == 144 and a["shrinkage_xyz"] == pytest.approx([0.5, 0.5, 0.5], abs=1e-6)
    # edge pixels (within 2 px of the silhouette) are the outer 2 rings: 144 - 8 x 8 = 80
    assert a["edge_pixel_fraction"] == pytest.approx(80 / 144, abs=1e-3)
    err = np.linalg.norm(0.5 * exact[4:16, 4:16].astype(np.float64), axis=-1) * 100
    assert a["err_cm_mean"] == pytest.approx(err.mean(), rel=1e-3)
    assert a["err_cm_edge"] > a["err_cm_interior"]       # the error grows with |o|, largest at the rim
    rel = [r for r in stats["reliability"] if r["pixels"]]
    assert len(rel) == 1 and rel[0]["mean_sigma"] == pytest.approx(0.05)
    exp_abs = np.abs(0.5 * exact[4:16, 4:16].astype(np.float64)).mean(-1).mean()
    assert rel[0]["mean_abs_err"] == pytest.approx(exp_abs, rel=1e-3)


# ------------------------------------------------------------------ pnp_fusion_ivw and its calibration

def test_robust_mean_square_and_variance_profile():
    # hand case: e^2 = [1, 1, 1, 1, 1e4] -> median 1 -> 1 / median(chi2_1); the outlier does not count
    assert C.robust_mean_square([1.0, -1.0, 1.0, -1.0, 100.0]) == pytest.approx(1.0 / C.CHI2_1_MEDIAN)
    assert np.isnan(C.robust_mean_square([np.nan]))
    # a Gaussian sample with a bias: the mean square (sigma^2 + bias^2), robustly
    rng = np.random.default_rng(0)
    e = 0.03 * rng.standard_normal(20000) + 0.01
    assert C.robust_mean_square(e) == pytest.approx(0.03 ** 2 + 0.01 ** 2, rel=0.05)
    depth = np.r_[np.full(12, 5.0), np.full(12, 30.0), np.full(3, 50.0)]
    err = np.r_[np.full(12, 0.01), np.full(12, 0.05), np.full(3, 0.2)]
    errors = {p: err for p in C.FUSION_PARAMS}
    prof = C.error_variance_profile(depth, errors)
    pooled = C.robust_mean_square(err)
    assert prof["n"] == [12, 12, 3]
    np.testing.assert_allclose(prof["variance"]["yaw"], [0.01 ** 2 / C.CHI2_1_MEDIAN, 0.05 ** 2 / C.CHI2_1_MEDIAN,
                                                         pooled])                     # 3 < MIN_BIN: pooled
    v = C.variance_at(prof, [1.0, 25.0, 80.0])
    np.testing.assert_allclose(v["depth_rel"], prof["variance"]["depth_rel"])


def test_fusion_errors_hand_case():
    gt = _gt([[1.0, 1.0, 10.0], [0.0, 1.0, 20.0]], [0.1, 3.0], matched=[True, False])
    center = np.array([[1.0, 1.0, 11.0], [0.0, 1.0, 20.0]])
    e = C.fusion_errors(center, np.array([0.1 - 0.2, 3.0]), np.tile(B, (2, 1)), gt)
    assert e["depth_rel"][0] == pytest.approx(0.1) and e["yaw"][0] == pytest.approx(-0.2)
    c = center[0] + B
    g = gt.center[0] + B
    assert e["angle_x"][0] == pytest.approx(c[0] / c[2] - g[0] / g[2])
    assert e["angle_y"][0] == pytest.approx(c[1] / c[2] - g[1] / g[2])
    assert all(np.isnan(e[k][1]) for k in e)


def _var(n, v):
    return {p: np.full(n, v) for p in C.FUSION_PARAMS}


def test_ivw_fusion_weights_gate_and_limits():
    base = _base(3)
    # PnP: row 0 a little farther and turned, row 1 unsolved, row 2 flipped yaw
    sol = _sol([[0.2, 1.1, 10.4], [np.nan] * 3, [-3.0, 1.0, 30.3]], [0.04, np.nan, np.pi], [L.SOLVED, L.FEW_POINTS, L.SOLVED])
    pnp = V.pnp_variant(base, sol, np.array([0.5, 0.8, 0.4]), "")
    # equal variances: the midpoint of each parameter (depth: relative midpoint)
    eq = V.ivw_fusion_variant(base, pnp, _var(3, 0.01), _var(3, 0.01), "test")
    assert eq.center[0, 2] == pytest.approx(10.2) and eq.yaw[0] == pytest.approx(0.02)
    ad, ap = C.viewing_angles(base.center[:1], B[None]), C.viewing_angles(sol.center[:1], B[None])
    np.testing.assert_allclose(C.viewing_angles(eq.center[:1], B[None]), (ad + ap) / 2, atol=1e-12)
    # the flipped yaw (pi away, > 3 combined sigma = 0.42 rad) keeps the detector's yaw, and is counted
    assert eq.yaw[2] == pytest.approx(0.0) and eq.extra["summary"]["gated"]["yaw"] == 1
    # row 1 (no PnP): the detector's row; scores are the pnp variant's
    np.testing.assert_allclose(eq.center[1], base.center[1])
    np.testing.assert_allclose(eq.score, pnp.score)
    assert V.counts(eq, base.in_class) == V.counts(pnp, base.in_class)
    # a near-exact PnP (tiny variance) returns the PnP box; a useless one (huge variance) the detector's
    sharp = V.ivw_fusion_variant(base, pnp, _var(3, 1.0), _var(3, 1e-12), "test", gate=np.inf)
    np.testing.assert_allclose(sharp.center[[0, 2]], sol.center[[0, 2]], atol=1e-9)
    np.testing.assert_allclose(sharp.yaw[0], 0.04, atol=1e-9)
    blunt = V.ivw_fusion_variant(base, pnp, _var(3, 1e-12), _var(3, 1.0), "test")
    np.testing.assert_allclose(blunt.center, base.center, atol=1e-9)
    np.testing.assert_allclose(blunt.yaw, base.yaw, atol=1e-9)
    assert blunt.extra["summary"]["mean_pnp_weight"]["depth_rel"] == pytest.approx(0.0, abs=1e-9)
    s = V.base_student_score_variant(base, pnp)
    assert not s.own.any() and np.allclose(s.center, base.center) and np.allclose(s.score, pnp.score)


def test_base_pnp_yaw_and_every_swap_hand_case():
    """Four detections: 0 solved and matched, 1 unsolved (FEW_POINTS) and matched, 2 solved and unmatched,
    3 of another class. What each variant takes, row by row, and its counts."""
    base = V.Base(center=np.array([[0.0, 1.0, 10.0], [2.0, 1.0, 20.0], [-3.0, 1.0, 30.0], [5.0, 1.0, 12.0]]),
                  dims=np.tile([1.5, 1.6, 4.0], (4, 1)), yaw=np.array([0.1, 0.2, 0.3, 0.4]),
                  score=np.array([0.9, 0.8, 0.7, 0.6]), depth=np.array([10.0, 20.0, 30.0, 12.0]),
                  b=np.tile(B, (4, 1)), in_class=np.array([True, True, True, False]))
    sol = _sol([[0.1, 1.1, 11.0], [np.nan] * 3, [-3.2, 1.0, 28.0], [np.nan] * 3], [0.5, np.nan, -0.5, np.nan],
               [L.SOLVED, L.FEW_POINTS, L.SOLVED, L.OTHER_CLASS])
    y = V.base_pnp_yaw_variant(base, sol)
    assert y.own.tolist() == [True, False, True, False]
    np.testing.assert_array_equal(y.yaw, [0.5, 0.2, -0.5, 0.4])                 # the PnP's yaw where solved
    np.testing.assert_array_equal(y.center, base.center)                       # the detector's box otherwise
    np.testing.assert_array_equal(y.score, base.score)
    assert V.counts(y, base.in_class) == {"detections": 3, "pnp": 2, "detector": 1, "detector_why": {"few_points": 1}}
    pnp = V.pnp_variant(base, sol, np.array([0.45, 0.8, 0.35, 0.6]), "")
    fused = V.fusion_variant(base, pnp, "")
    gt = _gt([[0.2, 1.0, 12.0], [2.1, 1.0, 21.0], [np.nan] * 3, [np.nan] * 3], [0.15, 0.25, np.nan, np.nan],
             matched=[True, True, False, False])
    sw = V.swap_variants(base, pnp, fused, gt, np.array([0.6, 0.3, 0.0, 0.0]))
    assert set(sw) == {"swap_true_depth", "swap_true_yaw", "swap_true_score", "swap_base_true_depth"}
    assert all(v.oracle for v in sw.values())
    d = sw["swap_true_depth"]                     # row 0 at the GT depth 12 on its PnP viewing ray; row 2 its PnP box
    assert d.center[0, 2] == pytest.approx(12.0)
    np.testing.assert_allclose(C.viewing_angles(d.center[:1], B[None]), C.viewing_angles(sol.center[:1], B[None]), atol=1e-12)
    np.testing.assert_array_equal(d.center[2], sol.center[2])
    np.testing.assert_array_equal(d.center[[1, 3]], base.center[[1, 3]])
    np.testing.assert_array_equal(sw["swap_true_yaw"].yaw, [0.15, 0.2, -0.5, 0.4])
    # the true IoU on matched rows, 0 for the unmatched one, the detector's score for the other class
    np.testing.assert_array_equal(sw["swap_true_score"].score, [0.6, 0.3, 0.0, 0.6])
    np.testing.assert_array_equal(sw["swap_true_score"].center[0], fused.center[0])
    bd = sw["swap_base_true_depth"]               # the detector's boxes of matched rows at the GT depth
    assert bd.own.tolist() == [True, True, False, False]
    np.testing.assert_allclose(bd.center[:2, 2], [12.0, 21.0])
    np.testing.assert_allclose(C.viewing_angles(bd.center[:2], B[None].repeat(2, 0)),
                               C.viewing_angles(base.center[:2], B[None].repeat(2, 0)), atol=1e-12)
    np.testing.assert_array_equal(bd.yaw, base.yaw)
    assert V.counts(bd, base.in_class) == {"detections": 3, "pnp": 2, "detector": 1, "detector_why": {"no_match": 1}}
    assert bd.why[3] == L.OTHER_CLASS


def _fields(v: V.Variant, center, dims, yaw, score, own, why):
    """Every field of a variant against its expected values (float64 arrays, no object arrays)."""
    for name, want in (("center", center), ("dims", dims), ("yaw", yaw), ("score", score)):
        got = getattr(v, name)
        assert isinstance(got, np.ndarray) and got.dtype == np.float64, (name, type(got), getattr(got, "dtype", None))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12, err_msg=name)
    assert v.own.tolist() == list(own) and v.why.tolist() == [int(w) for w in why]
    assert isinstance(v.description, str) and len(v.description) >= 15, v.description


def test_every_field_of_every_variant_hand_case():
    """Rows: 0 solved (PnP z 11 vs detector 10), 1 unsolved, 2 solved (z 28 vs 30), 3 another class. Each
    variant's centre, size, yaw, score, own / why and description, worked out by hand."""
    base = V.Base(center=np.array([[0.0, 1.0, 10.0], [2.0, 1.0, 20.0], [-3.0, 1.0, 30.0], [5.0, 1.0, 12.0]]),
                  dims=np.tile([1.5, 1.6, 4.0], (4, 1)), yaw=np.array([0.1, 0.2, 0.3, 0.4]),
                  score=np.array([0.9, 0.8, 0.7, 0.6]), depth=np.array([10.0, 20.0, 30.0, 12.0]),
                  b=np.tile(B, (4, 1)), in_class=np.array([True, True, True, False]))
    t = np.array([[0.1, 1.1, 11.0], [np.nan] * 3, [-3.2, 1.0, 28.0], [np.nan] * 3])
    sol = _sol(t, [0.5, np.nan, -0.5, np.nan], [L.SOLVED, L.FEW_POINTS, L.SOLVED, L.OTHER_CLASS])
    S, F, O = int(L.SOLVED), int(L.FEW_POINTS), int(L.OTHER_CLASS)
    bv = V.base_variant(base)
    _fields(bv, base.center, base.dims, base.yaw, base.score, [False] * 4, [S, S, S, O])
    assert bv.center is not base.center and bv.dims is not base.dims and not bv.oracle
    pnp = V.pnp_variant(base, sol, np.array([0.45, 0.7, 0.35, 0.55]), "pnp: PnP box wherever solved")
    c_pnp = np.where(sol.status[:, None] == L.SOLVED, t, base.center)
    _fields(pnp, c_pnp, base.dims, [0.5, 0.2, -0.5, 0.4], [0.45, 0.8, 0.35, 0.6], [True, False, True, False], [S, F, S, O])
    # scale fusion: k = (d + t_z) / (2 t_z): row 0 (10 + 11) / 22, row 2 (30 + 28) / 56; centre k (t + b) - b
    k = np.array([21 / 22, 1.0, 58 / 56, 1.0])
    c_f = np.where(pnp.own[:, None], k[:, None] * (c_pnp + B) - B, base.center)
    fu = V.fusion_variant(base, pnp, "pnp_fusion: pnp + scale fusion")
    _fields(fu, c_f, k[:, None] * base.dims, pnp.yaw, pnp.score, pnp.own, pnp.why)
    np.testing.assert_allclose(fu.extra["k"], [21 / 22, np.nan, 58 / 56, np.nan], rtol=0, atol=1e-12)
    assert not fu.oracle and fu.description == "pnp_fusion: pnp + scale fusion"
    oracle_pnp = V.Variant(pnp.center, pnp.dims, pnp.yaw, pnp.score, pnp.own, pnp.why, "x", oracle=True)
    assert V.fusion_variant(base, oracle_pnp, "oracle fusion of a measurement").oracle
    # hybrid: row 0 predicted 0.5 = expected 0.5 (a tie: not greater -> the detector's box), row 2 0.6 > 0.4
    pred, exp = np.array([0.5, 1.0, 0.6, 1.0]), np.array([0.5, 0.5, 0.4, 0.5])
    hy = V.hybrid_variant(base, fu, pred, exp, "train")
    _fields(hy, np.where([[False], [False], [True], [False]], c_f, base.center),
            np.where([[False], [False], [True], [False]], k[:, None] * base.dims, base.dims),
            [0.1, 0.2, -0.5, 0.4], [0.5 * 0.9, 0.5 * 0.8, 0.6 * 0.7, 0.5 * 0.6], [False, False, True, False],
            [S + 100, F, S, O])
    assert "train" in hy.description
    re = V.base_rescored_variant(base, exp, "train")
    _fields(re, base.center, base.dims, base.yaw, exp * base.score, [False] * 4, [S, S, S, O])
    assert "train" in re.description
    ss = V.base_student_score_variant(base, pnp)
    _fields(ss, base.center, base.dims, base.yaw, pnp.score, [False] * 4, [S, S, S, O])
    py = V.base_pnp_yaw_variant(base, sol)
    _fields(py, base.center, base.dims, [0.5, 0.2, -0.5, 0.4], base.score, [True, False, True, False], [S, F, S, O])
    gt = _gt([[0.2, 1.0, 12.0], [2.1, 1.0, 21.0], [np.nan] * 3, [np.nan] * 3], [0.15, 0.25, np.nan, np.nan],
             matched=[True, True, False, False])
    sw = V.swap_variants(base, pnp, fu, gt, np.array([0.6, 0.3, 0.0, 0.0]))
    ray = lambda c, z: (z + B[2]) / (c[2] + B[2]) * (c + B) - B          # along camera 2's ray to depth z
    _fields(sw["swap_true_depth"], [ray(c_pnp[0], 12.0), base.center[1], c_pnp[2], base.center[3]], base.dims,
            pnp.yaw, pnp.score, pnp.own, pnp.why)
    _fields(sw["swap_true_yaw"], c_pnp, base.dims, [0.15, 0.2, -0.5, 0.4], pnp.score, pnp.own, pnp.why)
    _fields(sw["swap_true_score"], c_f, fu.dims, fu.yaw, [0.6, 0.3, 0.0, 0.6], fu.own, fu.why)
    N = int(L.NO_MATCH)
    _fields(sw["swap_base_true_depth"], [ray(base.center[0], 12.0), ray(base.center[1], 21.0), base.center[2],
                                         base.center[3]], base.dims, base.yaw, base.score,
            [True, True, False, False], [S, S, N, O])
    assert all(v.oracle for v in sw.values()) and len({v.description for v in sw.values()}) == 4
