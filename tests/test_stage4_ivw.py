"""The calibrated fusion (``pnp_fusion_ivw``, stage4_localize/variants.py) on a hand-made case: its boxes,
score, gate counts and mean weights from a known calibration, worked out by hand below (not by the code
under test), and its gate pinned between 2 and 4 combined standard deviations."""
from __future__ import annotations

import numpy as np
import pytest

from stage4_localize import calibration as C
from stage4_localize import localize as L
from stage4_localize import variants as V

B_OFF = np.array([0.06, 0.0, 0.0])    # camera-2 offset: tangents are ((x + 0.06) / z, y / z)


def _case():
    """Five detections. Base (detector) and PnP values, per-row variances; see the test for the outcome.

    row 0: everything fused; the yaw wraps through +-pi.
    row 1: depth 2.5 combined sigma apart (fused), yaw 3.5 sigma apart (gated).
    row 2: depth 3.5 sigma apart (gated), yaw 2.5 sigma apart (fused).
    row 3: no PnP solution (FEW_POINTS): the detector's row and score.
    row 4: not an evaluated class, given a PnP box anyway: fused like the others, counted nowhere."""
    base = V.Base(center=np.array([[1.94, 1.0, 20.0], [0.94, 1.0, 10.0], [0.94, 1.0, 10.0],
                                   [3.0, 1.5, 30.0], [-5.0, 1.0, 15.0]]),
                  dims=np.array([[1.5, 1.6, 4.0], [1.4, 1.7, 4.2], [1.5, 1.6, 3.9], [1.5, 1.6, 4.0], [1.7, 0.6, 0.8]]),
                  yaw=np.array([3.1, 0.3, -0.2, 0.5, 0.0]), score=np.array([0.9, 0.8, 0.7, 0.6, 0.5]),
                  depth=np.array([20.0, 10.0, 10.0, 30.0, 15.0]), b=np.tile(B_OFF, (5, 1)),
                  in_class=np.array([True, True, True, True, False]))
    # PnP centres: row 0 at z = 20.8 with tangents (0.104, 0.0505): x = 0.104 * 20.8 - 0.06 = 2.1032,
    # y = 0.0505 * 20.8 = 1.0504; rows 1 / 2 on the detector's viewing ray (tangents 0.1, 0.1) at z = 11 / 11.4
    pnp_center = np.array([[2.1032, 1.0504, 20.8], [1.04, 1.1, 11.0], [1.08, 1.14, 11.4],
                           [np.nan] * 3, [-4.0, 1.0, 15.0]])
    pnp_yaw = np.array([3.2 - 2 * np.pi, 1.0, 0.3, np.nan, 3.0])
    status = np.array([L.SOLVED, L.SOLVED, L.SOLVED, L.FEW_POINTS, L.SOLVED])
    sol = L.SolveOutput(yaw=pnp_yaw, center=pnp_center, cost=np.zeros(5), status=status,
                        num_points=np.full(5, 100), seconds=0.0)
    pnp = V.pnp_variant(base, sol, np.array([0.45, 0.6, 0.3, 0.0, 0.25]), "pnp")
    #                 row:  0      1       2       3      4
    var_det = {"depth_rel": np.array([4e-4, 4e-4, 4e-4, 4e-4, 4e-4]),
               "angle_x": np.full(5, 1e-4),
               "angle_y": np.full(5, 1e-4),
               "yaw": np.array([0.01, 0.03, 0.03, 0.03, 0.01])}
    var_pnp = {"depth_rel": np.array([1e-4, 1.2e-3, 1.2e-3, 1.2e-3, 1e-4]),
               "angle_x": np.full(5, 1e-4),
               "angle_y": np.full(5, 3e-4),
               "yaw": np.array([0.04, 0.01, 0.01, 0.01, 0.04])}
    return base, pnp, var_det, var_pnp


def test_ivw_hand_case_boxes_score_gate_counts_and_weights():
    base, pnp, var_det, var_pnp = _case()
    v = V.ivw_fusion_variant(base, pnp, var_det, var_pnp, "held-out frames (PnP) and train (detector)")
    # row 0. depth: w_pnp = 4e-4 / (4e-4 + 1e-4) = 0.8, relative difference 0.04 (1.79 combined sigma,
    #   sigma = sqrt(5e-4) = 0.0224): z = 20 (1 + 0.8 * 0.04) = 20.64.
    #   tangent x: w = 0.5, 0.1 -> 0.104: 0.102; tangent y: w = 1e-4 / 4e-4 = 0.25, 0.05 -> 0.0505: 0.050125.
    #   centre: x = 0.102 * 20.64 - 0.06 = 2.04528, y = 0.050125 * 20.64 = 1.03458.
    #   yaw: w = 0.01 / 0.05 = 0.2; detector 3.1, PnP 3.2 - 2 pi: the wrapped difference is 0.1
    #   (0.45 sigma): 3.1 + 0.02 = 3.12.
    np.testing.assert_allclose(v.center[0], [2.04528, 1.03458, 20.64], rtol=0, atol=1e-12)
    assert v.yaw[0] == pytest.approx(3.12, abs=1e-12)
    # row 1. depth: w = 4e-4 / 1.6e-3 = 0.25, combined sigma 0.04, difference 0.1 = 2.5 sigma (fused):
    #   z = 10 (1 + 0.25 * 0.1) = 10.25, on the unchanged ray (tangents 0.1, 0.1): x = 1.025 - 0.06 = 0.965,
    #   y = 1.025. yaw: sigma = sqrt(0.04) = 0.2, difference 0.7 = 3.5 sigma: gated, the detector's 0.3.
    np.testing.assert_allclose(v.center[1], [0.965, 1.025, 10.25], rtol=0, atol=1e-12)
    assert v.yaw[1] == pytest.approx(0.3, abs=1e-12)
    # row 2. depth: difference 0.14 = 3.5 sigma: gated, the detector's box 0.94 1.0 10.0;
    #   yaw: difference 0.5 = 2.5 sigma, w = 0.03 / 0.04 = 0.75: -0.2 + 0.375 = 0.175.
    np.testing.assert_allclose(v.center[2], [0.94, 1.0, 10.0], rtol=0, atol=1e-12)
    assert v.yaw[2] == pytest.approx(0.175, abs=1e-12)
    # row 3 (no PnP solution): the detector's row
    np.testing.assert_array_equal(v.center[3], base.center[3])
    assert v.yaw[3] == base.yaw[3]
    # size: the detector's, every row; score: the PnP variant's (detector's where unsolved)
    np.testing.assert_array_equal(v.dims, base.dims)
    np.testing.assert_allclose(v.score, [0.45, 0.6, 0.3, 0.6, 0.25], rtol=0, atol=0)
    assert v.own.tolist() == [True, True, True, False, True]
    # the counts over the evaluated classes (row 4 is not one): 4 detections, 3 fused boxes, 1 kept
    assert V.counts(v, base.in_class) == {"detections": 4, "pnp": 3, "detector": 1, "detector_why": {"few_points": 1}}
    # gate counts and mean PnP weights over the evaluated rows with a PnP box (0, 1, 2); row 4's yaw is
    # 3 rad from the detector's (> 3 sigma = 0.67) and gated, but not counted:
    #   depth (0.8 + 0.25 + 0 gated) / 3 = 0.35; tangent x 0.5; tangent y 0.25; yaw (0.2 + 0 + 0.75) / 3
    s = v.extra["summary"]
    assert s["gated"] == {"depth_rel": 1, "angle_x": 0, "angle_y": 0, "yaw": 1}
    assert s["mean_pnp_weight"] == {"depth_rel": 0.35, "angle_x": 0.5, "angle_y": 0.25, "yaw": round(0.95 / 3, 4)}
    assert s["gate_sigma"] == 3.0 and s["calibration"] == "held-out frames (PnP) and train (detector)"
    assert "held-out frames (PnP) and train (detector)" in v.description and "3-sigma gate" in v.description


@pytest.mark.parametrize("k,fused", [(1.0, True), (2.0, True), (2.9, True), (3.1, False), (4.0, False), (6.0, False)])
@pytest.mark.parametrize("param", C.FUSION_PARAMS)
def test_ivw_gate_sits_between_2_and_4_combined_sigma(param, k, fused):
    """One parameter k combined standard deviations from the detector's (the others equal): fused for
    k <= 2.9, the detector's value for k >= 3.1 -- at two variance scales, so a gate on the variance
    (``gate * (v_det + v_pnp)``) instead of the standard deviation fails at one of them."""
    for scale in (1e-4, 0.04):                 # combined sigma 0.02 and 0.4 (6 sigma = 2.4 rad: no yaw wrap)
        vd, vp = 3.0 * scale, 1.0 * scale      # w_pnp = 0.75, combined sigma = 2 sqrt(scale)
        sigma = 2.0 * np.sqrt(scale)
        z, tx, ty, yaw = 20.0, 0.1, 0.05, 0.4
        d = {"depth_rel": 0.0, "angle_x": 0.0, "angle_y": 0.0, "yaw": 0.0}
        d[param] = k * sigma
        zp = z * (1 + d["depth_rel"])
        c_det = np.array([[tx * z - B_OFF[0], ty * z, z]])
        c_pnp = np.array([[(tx + d["angle_x"]) * zp - B_OFF[0], (ty + d["angle_y"]) * zp, zp]])
        base = V.Base(center=c_det, dims=np.array([[1.5, 1.6, 4.0]]), yaw=np.array([yaw]), score=np.array([0.9]),
                      depth=np.array([z]), b=B_OFF[None], in_class=np.array([True]))
        sol = L.SolveOutput(yaw=np.array([yaw + d["yaw"]]), center=c_pnp, cost=np.zeros(1),
                            status=np.array([L.SOLVED]), num_points=np.array([100]), seconds=0.0)
        pnp = V.pnp_variant(base, sol, np.array([0.5]), "")
        var = lambda v: {p: np.array([v]) for p in C.FUSION_PARAMS}
        out = V.ivw_fusion_variant(base, pnp, var(vd), var(vp), "test")
        got = {"depth_rel": out.center[0, 2] / z - 1.0, "yaw": out.yaw[0] - yaw,
               "angle_x": C.viewing_angles(out.center, B_OFF[None])[0, 0] - tx,
               "angle_y": C.viewing_angles(out.center, B_OFF[None])[0, 1] - ty}
        want = 0.75 * d[param] if fused else 0.0
        assert got[param] == pytest.approx(want, abs=1e-9 + 1e-9 * abs(d[param])), (param, k, scale, got)
        assert out.extra["summary"]["gated"][param] == (0 if fused else 1), (param, k, scale)
        assert out.extra["summary"]["mean_pnp_weight"][param] == (0.75 if fused else 0.0)


# ------------------------------------------------- where the calibration comes from (stage 4's driver)

class ExactStudent:
    """A duck-typed stage-3 student for the synthetic world: on the frames in ``exact`` it predicts the
    world's exact NOCS of the car its detection overlaps (greedy 2D IoU with the GT, as the analysis
    matches), scaled by GT size / detector size per axis so that ``x = o * detector size`` are the car's
    exact object points; elsewhere that NOCS shrunk by half toward the cube centre (a PnP far too close:
    ~50 % depth error). Crops are S x S windows at native resolution, so crop pixel centres are image pixel
    centres and the exact maps are read without interpolation (the PnP of an exact frame is exact)."""

    S = 512

    def __init__(self, world, exact: set[str]):
        from neurocs.data import kitti
        from neurocs.synth import read_exact
        self.frames = {}
        for split in ("train", "val"):
            for fid in kitti.read_split(world / "ImageSets" / f"{split}.txt"):
                img = kitti.read_image(world / "training" / "image_2" / f"{fid}.png")
                ex = read_exact(world, fid)
                gt = kitti.read_label(world / "training" / "label_2" / f"{fid}.txt")
                det = kitti.read_label(world / "detections" / split / f"{fid}.txt", result=True)
                self.frames[img.tobytes()] = (fid, ex.instance, ex.nocs, gt, det)
        self.exact = set(exact)
        self.seen = []             # frame ids the student was asked about, in order

    def make_crops(self, image, boxes):
        import torch
        from neurocs import geometry as geo
        fid, inst, nocs, gt, det = self.frames[np.asarray(image).tobytes()]
        self.seen.append(fid)
        boxes = np.asarray(boxes, np.float64)
        row = [int(np.flatnonzero((det.bbox == b).all(1))[0]) for b in boxes]   # the detector's rows, in order
        cars = np.flatnonzero(gt.type == "Car")
        match = L.match_greedy(boxes, gt.bbox[cars])
        g = cars[np.maximum(match, 0)]
        self._ids = np.where(match >= 0, g + 1, -1)
        self._scale = geo.dims_hwl_to_lhw(gt.dims[g]) / geo.dims_hwl_to_lhw(det.dims[row])   # [B, 3]
        if fid not in self.exact:
            self._scale = 0.5 * self._scale
        c = np.round((boxes[:, :2] + boxes[:, 2:]) / 2).astype(np.int64)
        self._win = np.concatenate([c - self.S // 2, c + self.S // 2], 1)
        self._maps = (inst, nocs)
        return torch.zeros(len(boxes), 3, 1, 1), self._win.copy()

    def eval(self):
        return self

    def predict(self, crops, tta_flip):
        import torch
        from neurocs.data.dataset import crop_array
        from stage3_student.model import StudentPrediction
        inst, nocs = self._maps
        ids = np.stack([crop_array(inst, tuple(w)) for w in self._win[:len(crops)]])
        fg = (ids == self._ids[:len(crops), None, None]).astype(np.float32)
        nc = np.stack([crop_array(nocs, tuple(w)).astype(np.float64) * k for w, k in
                       zip(self._win[:len(crops)], self._scale[:len(crops)])]).astype(np.float32)
        fg_t = torch.from_numpy(fg)
        return StudentPrediction(fg_prob=fg_t, nocs=torch.from_numpy(nc), weight=fg_t.clone(),
                                 log_sigma=torch.zeros_like(fg_t), features=torch.zeros(len(fg), 1, 1, 1))


def _ctx(world, tmp_path, holdout: list[str], *extra):
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import DataSource, StageContext
    art = tmp_path / "student"
    art.mkdir(parents=True, exist_ok=True)
    (art / "holdout_frames.txt").write_text("".join(f"{f}\n" for f in holdout))
    cfg = load_config(None, ["run.device=cpu", "run.progress=false", "stage4.pictures=0", "stage4.tta_flip=false",
                             "stage4.use_score_head=false", *extra])
    work = tmp_path / "work"
    work.mkdir(exist_ok=True)
    data = DataSource(root=world, detections=world / "detections", identity="tiny", synthetic=True)
    return StageContext(cfg=cfg, section=cfg.stage4, data=data, inputs={"stage3_student": art}, work_dir=work,
                        key="k", device="cpu", progress=False)


def _matched(world, fids) -> int:
    """Detections of the frames that overlap a GT car (the calibration's sample), counted here."""
    from neurocs.data import kitti
    n = 0
    for fid in fids:
        det = kitti.read_label(world / "detections" / "train" / f"{fid}.txt", result=True)
        gt = kitti.read_label(world / "training" / "label_2" / f"{fid}.txt")
        n += int((L.match_greedy(det.bbox[det.type == "Car"], gt.bbox[gt.type == "Car"]) >= 0).sum())
    return n


def test_pnp_calibration_is_the_students_pnp_on_the_held_out_frames(tiny_world, tmp_path):
    """The student is exact on one train frame only. Listed as held out, that frame gives PnP variances
    ~0 (an exact PnP), far below the detector's (measured on the train split); the student is asked about
    that frame alone. A calibration from the detector's boxes would give the detector's variances, one
    from the evaluated (val) or the other train frames the shrunk student's ~0.25."""
    from neurocs.data import kitti
    from stage4_localize import driver as D
    train = kitti.read_split(tiny_world / "ImageSets" / "train.txt")
    held = [f for f in train if _matched(tiny_world, [f]) >= 3][0]
    student = ExactStudent(tiny_world, exact={held})
    ctx = _ctx(tiny_world, tmp_path, [held])
    from stage4_localize.sources import Setup
    setup, det_cal = Setup(classes=("Car",), student=student), D.split_calibration(ctx, "train")
    prof = D.pnp_calibration(ctx, setup)
    assert student.seen == [held]
    assert prof["frames"] == 1 and prof["split"] == "train frames held out of stage 3 (1)"
    assert prof["matched_solved"] == sum(prof["n"]) == _matched(tiny_world, [held])
    det = det_cal["fusion_profile"]
    for p in C.FUSION_PARAMS:
        # exact correspondences: errors ~1e-6 (float32 NOCS), variances ~1e-11; the detector's ~1e-6 .. 1e-2
        assert max(prof["variance"][p]) < 1e-8 < min(det["variance"][p]), (p, prof["variance"][p], det["variance"][p])
    # the same student calibrated on another train frame, where it is shrunk: depth errors ~ -50 %
    other = [f for f in train if f != held and _matched(tiny_world, [f]) >= 1][0]
    prof2 = D.pnp_calibration(_ctx(tiny_world, tmp_path / "other", [other]), setup)
    assert prof2["pooled"]["depth_rel"] > 0.05


def test_ivw_in_the_run_weighs_by_the_held_out_calibration(tiny_world, tmp_path, monkeypatch):
    """stage 4 end to end with a student exact everywhere: its held-out calibration says the PnP is ~exact,
    so pnp_fusion_ivw takes the PnP's values (mean weights ~1) and its boxes are the PnP's where not gated
    -- the run passes the PnP's calibration as the PnP's variance and the detector's as the detector's."""
    import json
    import stage3_student.model as SM
    from neurocs.data import kitti
    from stage4_localize import driver as D
    train = kitti.read_split(tiny_world / "ImageSets" / "train.txt")
    held = [f for f in train if _matched(tiny_world, [f]) >= 3][0]
    every = set(train) | set(kitti.read_split(tiny_world / "ImageSets" / "val.txt"))
    monkeypatch.setattr(SM, "load_student", lambda path, device="cpu": ExactStudent(tiny_world, exact=every))
    ctx = _ctx(tiny_world, tmp_path, [held], "stage4.oracle_reference=false", "stage4.analysis=false")
    m = D.run(ctx)
    assert m["pnp_calibration"]["frames"] == 1
    ev = json.loads((ctx.work_dir / "eval.json").read_text())["val"]
    f = ev["pnp_fusion_ivw"]["fusion"]
    c = ev["pnp_fusion_ivw"]["counts"]
    assert c["pnp"] == m["val"]["solve"]["solved"] and c["pnp"] + c["detector"] == c["detections"] > 0
    n = c["pnp"]
    for p in C.FUSION_PARAMS:
        # every fused parameter weighs the PnP ~1 (v_pnp ~1e-11 << v_det), every gated one 0: the mean weight
        # is the fraction not gated (swapped variances would give ~0 everywhere)
        assert f["gated"][p] < n / 2 and f["mean_pnp_weight"][p] == pytest.approx((n - f["gated"][p]) / n, abs=1e-3), (p, f)
    base, ivw, pnp = (ev[n]["AP40"]["3d"]["moderate"] for n in ("base", "pnp_fusion_ivw", "pnp"))
    print(f"\n[ivw, exact student] AP40 3D moderate: base {base:.2f}, pnp {pnp:.2f}, ivw {ivw:.2f}; {f}")
    assert ivw > base


def test_ivw_gate_at_exactly_3_sigma_fuses_and_no_pnp_box_gives_no_weights():
    """A difference of exactly 3 combined sigma is not "more than" 3: fused. Exact binary numbers: v_det +
    v_pnp = 3/16 + 1/16 = 0.25 (sigma 0.5, gate 1.5); depth 2 -> 5 (relative difference 1.5) and tangent
    x 0 -> 1.5 (b = 0). w_pnp = 0.75: z = 2 (1 + 0.75 * 1.5) = 4.25, tangent 1.125."""
    base = V.Base(center=np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 2.0]]), dims=np.ones((2, 3)), yaw=np.zeros(2),
                  score=np.array([0.9, 0.8]), depth=np.array([2.0, 2.0]), b=np.zeros((2, 3)),
                  in_class=np.array([True, True]))
    sol = L.SolveOutput(yaw=np.zeros(2), center=np.array([[0.0, 0.0, 5.0], [3.0, 0.0, 2.0]]), cost=np.zeros(2),
                        status=np.array([L.SOLVED, L.SOLVED]), num_points=np.full(2, 100), seconds=0.0)
    pnp = V.pnp_variant(base, sol, np.array([0.5, 0.5]), "")
    var = lambda v: {p: np.full(2, v) for p in C.FUSION_PARAMS}
    out = V.ivw_fusion_variant(base, pnp, var(3 / 16), var(1 / 16), "test")
    assert out.extra["summary"]["gated"] == {p: 0 for p in C.FUSION_PARAMS}
    assert out.center[0, 2] == 4.25 and out.center[1, 2] == 2.0
    assert C.viewing_angles(out.center, np.zeros((2, 3)))[1, 0] == pytest.approx(1.125, abs=1e-15)
    # no detection with a PnP box: the summary has no mean weights (None, not NaN), nothing gated
    sol_none = L.SolveOutput(yaw=np.full(2, np.nan), center=np.full((2, 3), np.nan), cost=np.zeros(2),
                             status=np.array([L.FEW_POINTS, L.FEW_POINTS]), num_points=np.zeros(2, int), seconds=0.0)
    none = V.ivw_fusion_variant(base, V.pnp_variant(base, sol_none, np.array([0.5, 0.5]), ""), var(3 / 16),
                                var(1 / 16), "test")
    assert none.extra["summary"]["mean_pnp_weight"] == {p: None for p in C.FUSION_PARAMS}
    assert none.extra["summary"]["gated"] == {p: 0 for p in C.FUSION_PARAMS}
    np.testing.assert_array_equal(none.center, base.center)
