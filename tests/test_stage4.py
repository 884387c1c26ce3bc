"""Stage 4: correspondences, batched solve, scale fusion, result files, pictures, end to end (oracle)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from neurocs import geometry as geo
from neurocs.data import kitti
from neurocs import viz
from neurocs.geometry.pnp import reprojection_residual
from stage4_localize import driver as D
from stage4_localize import localize as L
from stage4_localize import sources as S

# KITTI's camera 2 (training frame 000000), as the synthetic world uses it
P2 = np.array([[7.070493e+02, 0.0, 6.040814e+02, 4.575831e+01],
               [0.0, 7.070493e+02, 1.805066e+02, -3.454157e-01],
               [0.0, 0.0, 1.0, 4.981016e-03]])
H_IMG, W_IMG = 375, 1242


def render_exact(boxes, shape=(H_IMG, W_IMG), P=P2):
    """Analytic exact NOCS of boxes (list of (dims_hwl, loc, ry)): per pixel centre (u, v) = (j, i) the
    ray from camera 2's centre hits the nearest box surface; returns (instance [H, W] (k = box k + 1),
    nocs [H, W, 3] float32)."""
    H, W = shape
    jj, ii = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    uv = np.stack([jj, ii], -1).reshape(-1, 2)
    origin, dirs = geo.pixel_rays_cam(uv, P)
    best = np.full(len(uv), np.inf)
    inst = np.zeros(len(uv), np.int32)
    nocs = np.zeros((len(uv), 3))
    for k, (dims, loc, ry) in enumerate(boxes):
        center = geo.bottom_center_to_center(np.asarray(loc, float), np.asarray(dims, float))
        R = geo.yaw_to_rotation(ry)
        o_obj = R.T @ (origin - center)
        d_obj = dirs @ R                       # rows: R^T d
        lhw = geo.dims_hwl_to_lhw(dims)
        t_near, _, hit = geo.ray_box_intersection_obj(o_obj[None], d_obj, lhw / 2)
        closer = hit & (t_near > 0) & (t_near < best)
        p = o_obj[None] + t_near[:, None] * d_obj
        best[closer] = t_near[closer]
        inst[closer] = k + 1
        nocs[closer] = (p[closer] / lhw)
    return inst.reshape(H, W), nocs.reshape(H, W, 3).astype(np.float32)


def box2d(dims, loc, ry):
    return geo.box2d_from_corners(geo.boxes_to_corners_cam(np.asarray(loc, float), np.asarray(dims, float), ry),
                                  P2, (W_IMG, H_IMG))


# a near car partly in front of a farther one (their 2D boxes overlap)
CAR_A = (np.array([1.52, 1.63, 3.88]), np.array([-1.2, 1.65, 11.0]), 0.4)
CAR_B = (np.array([1.45, 1.70, 4.20]), np.array([0.6, 1.70, 17.5]), -1.3)


@pytest.fixture(scope="module")
def hand_frame():
    inst, nocs = render_exact([CAR_A, CAR_B])
    return inst, nocs


def _solve(corrs, **kw):
    _, b = geo.split_p2(P2)
    args = dict(max_points=1024, num_proposals=64, points_per_proposal=16, num_iter=15, huber_delta=0.01, seed=0)
    args.update(kw)
    return L.solve_batched(corrs, np.tile(b, (len(corrs), 1)), **args)


def test_oracle_correspondences_recover_gt_pose(hand_frame):
    inst, nocs = hand_frame
    K, _ = geo.split_p2(P2)
    assert (inst == 1).sum() > 2000 and (inst == 2).sum() > 500   # both visible, B partly hidden by A
    corrs = []
    for k, (dims, loc, ry) in enumerate([CAR_A, CAR_B]):
        bb = box2d(dims, loc, ry)
        c = L.oracle_correspondences(bb, dims, inst, nocs, k + 1, K)
        # every point lies on its box surface and projects onto its pixel (exact correspondences)
        ctr = geo.bottom_center_to_center(loc, dims)
        uv, _ = geo.project_rect_to_image(geo.obj_to_cam(c.x_obj, ctr, ry), P2)
        assert np.abs(uv - c.uv).max() < 1e-3
        corrs.append(c)
    # a detection box smaller than the car keeps only the pixels inside it
    bb_small = box2d(*CAR_A) + np.array([30, 10, -30, -10])
    c_small = L.oracle_correspondences(bb_small, CAR_A[0], inst, nocs, 1, K)
    assert 0 < len(c_small) < len(corrs[0])
    assert (c_small.uv[:, 0] >= bb_small[0]).all() and (c_small.uv[:, 0] <= bb_small[2]).all()
    corrs.append(c_small)
    sol = _solve(corrs)
    assert (sol.status == L.SOLVED).all(), sol.status
    for n, (dims, loc, ry) in enumerate([CAR_A, CAR_B, CAR_A]):
        ctr = geo.bottom_center_to_center(loc, dims)
        err_t = np.abs(sol.center[n] - ctr).max()
        err_r = abs(float(geo.wrap_angle(sol.yaw[n] - ry)))
        # exact data: ~1e-8 m in practice; 1e-4 m is far below the 7 mm a half-pixel convention slip gives
        assert err_t < 1e-4 and err_r < 1e-5, (n, err_t, err_r)
    # A's pixels inside B's box, taken as B's: a wrong pose (the instance selection matters)
    wrong = L.oracle_correspondences(box2d(*CAR_B), CAR_B[0], inst, nocs, 1, K)
    sol_w = _solve([wrong])
    ctr_b = geo.bottom_center_to_center(CAR_B[1], CAR_B[0])
    assert np.abs(sol_w.center[0] - ctr_b).max() > 0.5


def test_oracle_frame_matching_and_no_match(hand_frame):
    inst, nocs = hand_frame

    class Ex:
        pass
    ex = Ex()
    ex.instance, ex.nocs = inst, nocs

    class Fr:
        pass
    fr = Fr()
    fr.frame_id, fr.exact = "000000", ex
    fr.calib = kitti.Calib(P2, P2, P2, P2, np.eye(3), np.zeros((3, 4)), np.zeros((3, 4)))
    gt_boxes = np.stack([box2d(*CAR_A), box2d(*CAR_B)])
    fr.labels = kitti.Labels.from_arrays(["Car", "Car"], [0, 0], [0, 1], [0, 0], gt_boxes,
                                         [CAR_A[0], CAR_B[0]], [CAR_A[1], CAR_B[1]], [CAR_A[2], CAR_B[2]])
    # detections: B first (shifted box), then a false positive far from both
    det_boxes = np.stack([gt_boxes[1] + 3.0, [1000, 50, 1100, 120]])
    det = kitti.Labels.from_arrays(["Car", "Car"], [0, 0], [0, 0], [0, 0], det_boxes, [CAR_B[0], CAR_A[0]],
                                   [CAR_B[1], [5, 1.6, 30]], [0.0, 0.0], [0.9, 0.3])
    corrs, pre = S.oracle_frame(fr, det, ("Car",))
    assert pre.tolist() == [L.SOLVED, L.NO_MATCH]
    assert len(corrs[0]) > 500 and len(corrs[1]) == 0


class FakeStudent:
    """Duck-typed stand-in for stage3_student.model.Student that "predicts" the exact NOCS: crops are
    S x S windows at native resolution (S = crop_size pixels), so crop pixel centres are image pixel
    centres and the exact maps are sampled without interpolation."""

    def __init__(self, inst, nocs, crop_size=400):
        self.inst, self.nocs, self.crop_size = inst, nocs, crop_size
        self.windows = None

    def make_crops(self, image, boxes2d):
        from neurocs.data.dataset import crop_array
        S = self.crop_size
        c = (boxes2d[:, :2] + boxes2d[:, 2:]) / 2
        x0 = np.floor(c - S / 2).astype(np.int64)
        self.windows = np.concatenate([x0, x0 + S], 1)
        crops = np.stack([crop_array(image, tuple(w)) for w in self.windows])
        return torch.from_numpy(crops).permute(0, 3, 1, 2).float() / 255.0, self.windows.copy()

    def predict(self, crops, tta_flip):
        from types import SimpleNamespace
        from neurocs.data.dataset import crop_array
        assert crops.shape[1:] == (3, self.crop_size, self.crop_size)
        ids = np.stack([crop_array(self.inst, tuple(w)) for w in self.windows[:len(crops)]])
        nocs = np.stack([crop_array(self.nocs, tuple(w)) for w in self.windows[:len(crops)]])
        # the car of each crop = the most frequent non-zero id at the crop centre row
        fg = np.zeros(ids.shape, np.float32)
        for k in range(len(ids)):
            vals, cnt = np.unique(ids[k][ids[k] > 0], return_counts=True)
            fg[k] = ids[k] == vals[np.argmax(cnt)]
        fg_t = torch.from_numpy(fg)
        return SimpleNamespace(fg_prob=fg_t, nocs=torch.from_numpy(nocs), weight=fg_t.clone(),
                               log_sigma=torch.zeros_like(fg_t), features=torch.zeros(len(ids), 1, 1, 1))


def test_student_crop_path_recovers_pose_with_exact_predictions(hand_frame):
    inst, nocs = hand_frame
    K, _ = geo.split_p2(P2)
    fake = FakeStudent(inst, nocs)
    bb = box2d(*CAR_A)[None]
    crops, windows = fake.make_crops(np.zeros((H_IMG, W_IMG, 3), np.uint8), bb)
    pred = fake.predict(crops, True)
    det = kitti.Labels.from_arrays(["Car"], [0], [0], [0], bb, [CAR_A[0]], [CAR_A[1]], [0.0], [0.9])
    corrs = S.student_correspondences(pred, windows, det, K, 0.5)
    assert len(corrs[0]) == (inst == 1).sum()
    sol = _solve(corrs)
    ctr = geo.bottom_center_to_center(CAR_A[1], CAR_A[0])
    assert sol.status[0] == L.SOLVED
    assert np.abs(sol.center[0] - ctr).max() < 1e-4 and abs(float(geo.wrap_angle(sol.yaw[0] - CAR_A[2]))) < 1e-5


def test_match_greedy_hand_case():
    gt = np.array([[0, 0, 10, 10], [20, 0, 30, 10]], float)
    det = np.array([[1, 0, 11, 10],      # IoU with gt0 = 90/110 = 0.818
                    [0, 0, 10, 10],      # IoU with gt0 = 1 -> takes gt0 first
                    [21, 0, 31, 10],     # gt1, 0.818
                    [50, 0, 60, 10]], float)
    assert L.match_greedy(det, gt).tolist() == [-1, 0, 1, -1]


def test_subsample_is_deterministic_spread_and_by_weight():
    w = np.ones(10000)
    idx = L.subsample_indices(w, 1000)
    assert len(idx) == 1000 and len(np.unique(idx)) == 1000
    assert np.array_equal(idx, L.subsample_indices(w, 1000))
    # ties spread over the whole range (not the first 1000 pixels): every tenth of the range is hit ~100 times
    hist = np.bincount(idx // 1000, minlength=10)
    assert hist.min() > 80 and hist.max() < 120, hist
    w2 = np.ones(5000)
    w2[:300] = 5.0
    idx2 = L.subsample_indices(w2, 1000)
    assert set(range(300)) <= set(idx2.tolist())       # the heaviest points are always kept
    assert np.array_equal(L.subsample_indices(w2, 6000), np.arange(5000))


def test_scale_fusion_hand_computed_and_reprojection_invariant():
    _, b = geo.split_p2(P2)
    dims = np.array([1.5, 1.6, 4.0])
    ctr = np.array([2.0, 1.0, 20.0])
    ry = 0.7
    # d = 22, t_z = 20 -> k = (22 + 20) / 40 = 1.05
    c2, d2, k = L.scale_fusion(ctr, dims, 22.0, b)
    assert k == pytest.approx(1.05, abs=1e-15)
    np.testing.assert_allclose(d2, 1.05 * dims, rtol=0, atol=1e-14)
    np.testing.assert_allclose(c2, 1.05 * (ctr + b) - b, rtol=0, atol=1e-12)
    # the projection of the scaled box equals that of the original box (to 1e-9 px)
    uv0, _ = geo.project_rect_to_image(geo.obj_to_cam(geo.box_corners_obj(dims), ctr, ry), P2)
    uv1, _ = geo.project_rect_to_image(geo.obj_to_cam(geo.box_corners_obj(d2), c2, ry), P2)
    assert np.abs(uv1 - uv0).max() < 1e-9
    # ... and so is the PnP residual of NOCS points (x = o * s)
    o = np.random.default_rng(0).uniform(-0.5, 0.5, (1, 50, 3))
    p = np.zeros((1, 50, 2))
    r0 = reprojection_residual(torch.tensor(o * geo.dims_hwl_to_lhw(dims)), torch.tensor([ry]), torch.tensor(ctr[None]),
                               torch.tensor(b), torch.tensor(p))
    r1 = reprojection_residual(torch.tensor(o * geo.dims_hwl_to_lhw(d2)), torch.tensor([ry]), torch.tensor(c2[None]),
                               torch.tensor(b), torch.tensor(p))
    assert float((r1 - r0).abs().max()) * P2[0, 0] < 1e-9
    # scaling about the rect origin (t' = k t) would move the projection by ~(k-1) b_x f / z: detectable
    uvn, _ = geo.project_rect_to_image(geo.obj_to_cam(geo.box_corners_obj(d2), 1.05 * ctr, ry), P2)
    assert np.abs(uvn - uv0).max() > 1e-2
    # d = t_z: identity
    c3, d3, k3 = L.scale_fusion(ctr, dims, 20.0, b)
    assert k3 == 1.0 and np.abs(c3 - ctr).max() < 1e-12 and np.array_equal(d3, dims)
    # batched: k per row
    cs, ds, ks = L.scale_fusion(np.stack([ctr, ctr * 2]), np.stack([dims, dims]), np.array([22.0, 40.0]), b)
    np.testing.assert_allclose(ks, [1.05, 1.0])


def test_result_files_columns_empty_frame_and_unsolved_keep_base(tmp_path):
    det_dir = tmp_path / "det" / "val"
    dets = kitti.Labels.from_arrays(["Car", "Car", "Car"], [0, 0, 0], [0, 0, 0], [0.1, 0.2, 0.3],
                                    [[100, 150, 200, 220], [300, 160, 380, 210], [600, 170, 640, 200]],
                                    [[1.5, 1.6, 4.0]] * 3, [[-3, 1.6, 12], [2, 1.6, 20], [5, 1.6, 40]],
                                    [0.1, 0.2, 0.3], [0.9, 0.8, 0.7])
    kitti.write_label(det_dir / "000000.txt", dets, with_score=True)
    kitti.write_label(det_dir / "000001.txt", kitti.Labels(), with_score=True)
    calibs = {f: P2 for f in ("000000", "000001", "000002")}
    with pytest.warns(UserWarning, match="1 of 3 frames have no result file"):
        sd = S.read_detections(det_dir, ["000000", "000001", "000002"], ("Car",), calibs)
    assert len(sd.frame_of) == 3
    status = np.array([L.SOLVED, L.FEW_POINTS, L.SOLVED])
    yaw = np.array([1.0, np.nan, -2.0])
    ctr = np.array([[-2.9, 0.9, 12.5], [np.nan] * 3, [5.1, 0.8, 39.0]])
    rows = D.variant_rows(sd, status, yaw, ctr, sd.dims, np.array([0.5, 0.8, 0.3]))   # row 1: the detector's score
    out = tmp_path / "res"
    D.write_variant(rows, out)
    assert sorted(p.name for p in out.iterdir()) == ["000000.txt", "000001.txt", "000002.txt"]
    assert (out / "000001.txt").read_text() == "" and (out / "000002.txt").read_text() == ""
    lines = (out / "000000.txt").read_text().splitlines()
    assert [len(s.split()) for s in lines] == [16, 16, 16]
    back = kitti.read_label(out / "000000.txt", result=True)
    # solved row 0: bottom centre = centre + h/2, ry, alpha = ry - atan2(x, z), new score; 2D box kept
    np.testing.assert_allclose(back.loc[0], [-2.9, 0.9 + 0.75, 12.5], atol=6e-3)
    assert back.ry[0] == pytest.approx(1.0) and back.score[0] == pytest.approx(0.5)
    assert back.alpha[0] == pytest.approx(float(geo.alpha_from_ry(1.0, -2.9, 12.5)), abs=6e-3)
    np.testing.assert_allclose(back.bbox, dets.bbox)
    # unsolved row 1 keeps the detector's row exactly
    assert lines[1] == kitti.format_label_rows(dets.subset([1]), True).strip()
    counts = L.status_counts(np.array([L.SOLVED, L.FEW_POINTS, L.SOLVED, L.OTHER_CLASS, L.NON_FINITE]))
    assert counts == {"solved": 2, "unsolved": 2, "no_match": 0, "few_points": 1, "non_finite": 1,
                      "behind_camera": 0, "beyond_range": 0}


def test_solve_batched_flags_unsolvable(hand_frame):
    inst, nocs = hand_frame
    K, _ = geo.split_p2(P2)
    good = L.oracle_correspondences(box2d(*CAR_A), CAR_A[0], inst, nocs, 1, K)
    few = L.Correspondences(good.x_obj[:5], good.p_norm[:5], good.weight[:5], good.uv[:5])
    # a tiny object 0.3 m in front of the camera: solved exactly, but t_z < MIN_DEPTH -> behind_camera
    _, b = geo.split_p2(P2)
    xo = np.random.default_rng(1).uniform(-0.05, 0.05, (200, 3))
    xc = geo.obj_to_cam(xo, np.array([0.02, 0.01, 0.3]), 0.2) + b
    behind = L.Correspondences(xo, xc[:, :2] / xc[:, 2:], np.ones(200), np.zeros((200, 2)))
    # a 100x larger object 300 m away: the same image, solved exactly, but t_z > MAX_DEPTH -> beyond_range
    xc_far = geo.obj_to_cam(xo * 1000.0, np.array([20.0, 10.0, 300.0]), 0.2) + b
    far = L.Correspondences(xo * 1000.0, xc_far[:, :2] / xc_far[:, 2:], np.ones(200), np.zeros((200, 2)))
    sol = _solve([good, few, L.Correspondences.empty(), behind, far], max_points=256)
    assert sol.status[0] == L.SOLVED and sol.status[1] == L.FEW_POINTS and sol.status[2] == L.FEW_POINTS
    assert sol.status[3] == L.BEHIND_CAMERA and abs(sol.center[3, 2] - 0.3) < 1e-3
    assert sol.status[4] == L.BEYOND_RANGE and abs(sol.center[4, 2] - 300.0) < 1e-3
    assert sol.num_points[0] == 256                       # subsampled to max_points
    sol2 = _solve([good], max_points=256)
    np.testing.assert_allclose(sol2.center[0], sol.center[0], atol=1e-9)   # deterministic, order-independent


def test_viz_primitives():
    img = np.zeros((H_IMG, W_IMG, 3), np.uint8)
    dims, loc, ry = CAR_A
    out = viz.draw_boxes_3d(img, loc[None], dims[None], [ry], P2, (255, 0, 0))
    assert img.sum() == 0                                   # input untouched
    corners = geo.boxes_to_corners_cam(loc, dims, ry)
    uv, _ = geo.project_rect_to_image(corners, P2)
    for u, v in np.round(uv).astype(int):                   # every projected corner is drawn in red
        assert out[v - 1:v + 2, u - 1:u + 2, 0].max() > 100 and out[v, u, 1] == 0
    bb = np.round(box2d(dims, loc, ry)).astype(int)
    ys, xs = np.nonzero(out[..., 0])
    assert xs.min() >= bb[0] - 3 and xs.max() <= bb[2] + 3 and ys.min() >= bb[1] - 3 and ys.max() <= bb[3] + 3
    # a box that crosses the camera plane still draws without error
    viz.draw_boxes_3d(img, [[0, 1.6, 0.5]], [dims], [0.3], P2)
    # bird's eye: a box at x = 0, z = 20 is centred at column W/2, row (zmax - 20) * ppm
    bev = viz.bev_image([((0, 255, 0), [[0.0, 1.6, 20.0]], [[1.5, 2.0, 4.0]], [0.0])],
                        x_range=(-10, 10), z_range=(0, 40), px_per_m=10)
    assert bev.shape == (400, 200, 3)
    # ry = 0: length along x -> footprint from x = -2 .. 2 (cols 80..120), z = 19 .. 21 (rows 190..210)
    g = (bev[..., 1] == 255) & (bev[..., 0] == 0)
    ys, xs = np.nonzero(g)
    assert abs(xs.min() - 80) <= 2 and abs(xs.max() - 120) <= 2 and abs(ys.min() - 190) <= 2 and abs(ys.max() - 210) <= 2
    # NOCS colours: -0.5 -> 0, 0 -> 128, 0.5 -> 255; zero NOCS is background by default
    rgb = viz.nocs_to_rgb(np.array([[[-0.5, 0.0, 0.5], [0, 0, 0]]]))
    assert rgb[0, 0].tolist() == [0, 128, 255] and rgb[0, 1].tolist() == [0, 0, 0]
    m = viz.mosaic([np.zeros((10, 20, 3), np.uint8), np.zeros((5, 8), np.uint8), np.zeros((7, 7, 3), np.uint8)],
                   cols=2, pad=2)
    assert m.shape == (2 + 10 + 2 + 7 + 2, 2 + 20 + 2 + 8 + 2, 3)


# ------------------------------------------------------------------------------------------ end to end

# tiny_world (tests/conftest.py): a 6-frame synthetic world, shared with tests/test_stage4_ivw.py


# A detection of a class stage 4 does not localize: top left of the image, away from every car (no 2D
# overlap, so no match), 120 px tall (not ignored by height: the Car evaluation does not look at it).
PEDESTRIAN = kitti.Labels.from_arrays(["Pedestrian"], [0.0], [0], [0.1], [[5.0, 5.0, 45.0, 125.0]], [[1.7, 0.6, 0.8]],
                                      [[-20.0, 1.6, 25.0]], [0.3], [0.77])


def _with_pedestrians(world: Path, out: Path) -> int:
    """A copy of the world's detections with PEDESTRIAN appended to every val frame; returns how many."""
    import shutil
    shutil.copytree(world / "detections", out)
    files = sorted((out / "val").glob("*.txt"))
    for f in files:
        kitti.write_label(f, kitti.Labels.concatenate([kitti.read_label(f, result=True), PEDESTRIAN]), with_score=True)
    return len(files)


def test_end_to_end_oracle_beats_base(tiny_world, tmp_path, capsys):
    """The oracle source end to end, on the world's detections plus one Pedestrian detection per val frame:
    the Pedestrian rows pass through every variant untouched and no count includes them."""
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import DataSource, StageContext
    cfg = load_config(None, [f"run.runs_dir={tmp_path / 'runs'}", "run.device=cpu", "run.progress=false",
                             "stage4.nocs_source=oracle", "stage4.pictures=1"])
    det_dir = tmp_path / "detections"
    n_ped = _with_pedestrians(tiny_world, det_dir)
    data = DataSource(root=tiny_world, detections=det_dir, identity="tiny", synthetic=True)
    work = tmp_path / "work"
    work.mkdir()
    ctx = StageContext(cfg=cfg, section=cfg.stage4, data=data, inputs={}, work_dir=work, key="k",
                       device="cpu", progress=False)
    assert D.STAGE.inputs(cfg) == ()
    m = D.run(ctx)
    ev = json.loads((work / "eval.json").read_text())["val"]
    assert set(ev) == {"base", "pnp", "pnp_fusion", "base_pnp_yaw", "swap_true_depth", "swap_true_yaw",
                       "swap_true_score", "swap_base_true_depth"}
    assert [ev[n]["oracle"] for n in ("base", "pnp", "swap_true_yaw")] == [False, False, True]
    base3d = ev["base"]["AP40"]["3d"]["moderate"]
    pnp3d = ev["pnp"]["AP40"]["3d"]["moderate"]
    fus3d = ev["pnp_fusion"]["AP40"]["3d"]["moderate"]
    with capsys.disabled():
        print(f"\n[stage4 tiny world] AP40 3D moderate: base {base3d:.2f}, oracle PnP {pnp3d:.2f}, "
              f"oracle PnP + fusion {fus3d:.2f}; solve {m['val']['solve']}")
    assert pnp3d > base3d
    ids = kitti.read_split(tiny_world / "ImageSets" / "val.txt")
    res = sorted(p.stem for p in (work / "results" / "val" / "data").glob("*.txt"))
    assert res == sorted(ids)
    s = m["val"]["solve"]
    assert s["solved"] > 0
    # counts: the rows whose box differs from the detector's, read back from the files, are the PnP boxes
    # (the Pedestrian rows are kept and counted nowhere: not in the counts, not in the solve's statuses)
    changed, kept = _changed_rows(det_dir / "val", work / "variants/pnp/val/data", ids)
    c = ev["pnp"]["counts"]
    assert (c["pnp"], c["detector"]) == (changed, kept - n_ped) == (s["solved"], s["unsolved"])
    assert sum(c["detector_why"].values()) == c["detector"]
    b = ev["base"]["counts"]
    assert (b["pnp"], b["detector"]) == (0, c["detections"])
    n_car = sum(int((kitti.read_label(det_dir / "val" / f"{fid}.txt", result=True).type == "Car").sum()) for fid in ids)
    assert n_ped == len(ids) and n_car > 0
    for name, r in ev.items():
        assert r["counts"]["detections"] == n_car == r["counts"]["pnp"] + r["counts"]["detector"], name
        for fid in ids:                          # the Pedestrian row (the last) is the detector's, in every variant
            row = kitti.read_label(work / "variants" / name / "val/data" / f"{fid}.txt", result=True).subset([-1])
            assert kitti.format_label_rows(row, True) == kitti.format_label_rows(PEDESTRIAN, True), (name, fid)
    # the GT-yaw swap carries the GT yaw on every matched, solved detection
    an = json.loads((work / "analysis.json").read_text())["val"]
    assert an["matched"] > 0 and an["variants"]["pnp"]["all"]["n"] > 0
    assert an["variants"]["pnp"]["all"]["yaw_err_deg_median"] < an["variants"]["base"]["all"]["yaw_err_deg_median"]
    _assert_gt_yaw(tiny_world, work / "variants/swap_true_yaw/val/data", ids)
    assert ev["swap_true_score"]["AP40"]["3d"]["moderate"] >= ev["pnp_fusion"]["AP40"]["3d"]["moderate"] - 1e-6
    assert (work / "pr_val.png").exists() and len(list((work / "pictures").glob("*.png"))) == 1
    assert {p.name for p in (work / "analysis").glob("*.png")} >= {"val_depth_rel.png", "val_iou3d.png"}
    # the primary results are the fused variant, byte for byte
    for fid in ids:
        assert (work / "results/val/data" / f"{fid}.txt").read_text() == \
            (work / "variants/pnp_fusion/val/data" / f"{fid}.txt").read_text()
    # the base variant reproduces the detector's rows: every column (type, truncation, occlusion, alpha,
    # 2D box, size, location, yaw, score), read back from both files
    n_rows = 0
    for fid in ids:
        a = kitti.read_label(det_dir / "val" / f"{fid}.txt", result=True)
        b = kitti.read_label(work / "variants/base/val/data" / f"{fid}.txt", result=True)
        assert len(a) == len(b) and a.type.tolist() == b.type.tolist(), fid
        for col in ("truncated", "occluded", "alpha", "bbox", "dims", "loc", "ry", "score"):
            np.testing.assert_array_equal(getattr(b, col), getattr(a, col), err_msg=f"{fid} {col}")
        n_rows += len(a)
    assert n_rows == ev["base"]["counts"]["detections"] + n_ped > n_ped


def _changed_rows(det_dir, res_dir, ids) -> tuple[int, int]:
    """(rows whose 3D box differs from the detector's, rows equal to it) over the frames' result files."""
    changed = kept = 0
    for fid in ids:
        a = kitti.read_label(det_dir / f"{fid}.txt", result=True)
        b = kitti.read_label(res_dir / f"{fid}.txt", result=True)
        assert len(a) == len(b)
        same = (np.abs(a.loc - b.loc).max(1, initial=0) < 1e-6) & (np.abs(a.ry - b.ry) < 1e-6) if len(a) else []
        kept += int(np.sum(same))
        changed += len(a) - int(np.sum(same))
    return changed, kept


def _assert_gt_yaw(world, res_dir, ids):
    n = 0
    for fid in ids:
        gt = kitti.read_label(world / "training/label_2" / f"{fid}.txt")
        res = kitti.read_label(res_dir / f"{fid}.txt", result=True)
        car = np.flatnonzero(gt.type == "Car")
        match = L.match_greedy(res.bbox, gt.bbox[car])
        for r in np.flatnonzero(match >= 0):
            assert abs(geo.wrap_angle(res.ry[r] - gt.ry[car[match[r]]])) < 1e-3
            n += 1
    assert n > 0


def test_oracle_source_refused_on_real_data(tmp_path):
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import DataSource, PipelineError, StageContext
    cfg = load_config(None, ["stage4.nocs_source=oracle"])
    ctx = StageContext(cfg=cfg, section=cfg.stage4, data=DataSource(tmp_path, tmp_path, "x", False), inputs={},
                       work_dir=tmp_path, key="k", device="cpu", progress=False)
    with pytest.raises(PipelineError, match="synthetic world"):
        D.run(ctx)


def test_end_to_end_student_source_plumbing(tiny_world, tmp_path):
    """The student source with an untrained (random) student: every variant is written and evaluated,
    counts add up, scores are IoU x detector score (pnp) or the detector score (no_score variant), and
    the oracle reference rides along. Checks the plumbing, not accuracy."""
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import DataSource, StageContext
    from stage3_student.model import Student
    torch.manual_seed(0)
    art = tmp_path / "student"
    art.mkdir()
    torch.save(Student(backbone="resnet18", crop_size=32, bf16=False).checkpoint(), art / "model.pt")
    held = kitti.read_split(tiny_world / "ImageSets" / "train.txt")[:1]      # "held out of training"
    (art / "holdout_frames.txt").write_text("".join(f"{f}\n" for f in held))
    cfg = load_config(None, ["run.device=cpu", "run.progress=false", "stage4.pictures=1", "stage4.fg_threshold=0.3",
                             "dataset.max_frames=2"])
    assert D.STAGE.inputs(cfg) == ("stage3_student",)
    data = DataSource(root=tiny_world, detections=tiny_world / "detections", identity="tiny", synthetic=True)
    work = tmp_path / "work"
    work.mkdir()
    ctx = StageContext(cfg=cfg, section=cfg.stage4, data=data, inputs={"stage3_student": art}, work_dir=work,
                       key="k", device="cpu", progress=False)
    m = D.run(ctx)
    ev = json.loads((work / "eval.json").read_text())["val"]
    assert set(ev) == {"base", "pnp", "pnp_fusion", "oracle_pnp", "oracle_pnp_fusion", "pnp_fusion_no_tta",
                       "pnp_fusion_no_score", "hybrid_iou", "base_rescored", "base_pnp_yaw", "swap_true_depth", "swap_true_yaw",
                       "swap_true_score", "swap_base_true_depth", "pnp_fusion_ivw", "base_student_score"}
    # pnp_fusion_ivw: calibrated on the held-out train frame (PnP) and the train split (detector), same counts
    # as pnp, its weights and gate counts recorded beside its AP
    cal = m["pnp_calibration"]
    assert cal["frames"] == 1 and set(cal["variance"]) == {"depth_rel", "angle_x", "angle_y", "yaw"}
    assert set(ev["pnp_fusion_ivw"]["fusion"]["mean_pnp_weight"]) == set(cal["variance"])
    s = m["val"]["solve"]
    # its counts against the solver's statuses (not against pnp's counts, which it is built from)
    ci = ev["pnp_fusion_ivw"]["counts"]
    assert (ci["pnp"], ci["detector"]) == (s["solved"], s["unsolved"])
    assert ci["detector_why"] == {k: s[k] for k in ("no_match", "few_points", "non_finite", "behind_camera",
                                                    "beyond_range") if s[k]}
    c = ev["pnp"]["counts"]
    assert (c["pnp"], c["detector"]) == (s["solved"], s["unsolved"])
    # hybrid: a selection among the fused boxes (never more PnP boxes than pnp_fusion), counted as such
    h = ev["hybrid_iou"]["counts"]
    assert h["pnp"] <= ev["pnp_fusion"]["counts"]["pnp"] and h["pnp"] + h["detector"] == c["detections"]
    assert h["detector_why"].get("not_selected", 0) == ev["pnp_fusion"]["counts"]["pnp"] - h["pnp"]
    rec = m["val"]["detector_calibration"]        # cross-fitted: each half of val calibrated on the other
    assert rec["mode"] == "crossfit" and sum(rec["frames"]) == 2 and "detector_calibration" not in m
    for prof in rec["halves"]:
        assert len(prof["mean_iou"]) == len(prof["edges"]) - 1 and prof["detections"] > 0
    assert set(ev["pnp_fusion_ivw"]["halves"]) == {"0", "1"}
    assert m["val"]["oracle_solve"]["solved"] > 0
    ids = kitti.read_split(tiny_world / "ImageSets" / "val.txt")[:2]
    assert sorted(p.stem for p in (work / "results/val/data").glob("*.txt")) == sorted(ids)
    for fid in ids:
        det = kitti.read_label(tiny_world / "detections/val" / f"{fid}.txt", result=True)
        pnp = kitti.read_label(work / "variants/pnp/val/data" / f"{fid}.txt", result=True)
        nos = kitti.read_label(work / "variants/pnp_fusion_no_score/val/data" / f"{fid}.txt", result=True)
        assert len(pnp) == len(nos) == len(det)
        np.testing.assert_allclose(nos.score, det.score, atol=1e-4)
        assert (pnp.score <= det.score + 1e-4).all() and (pnp.score >= 0).all()


def test_pnp_calibration_needs_held_out_frames_of_the_train_split(tiny_world, tmp_path):
    """The student's calibration frames come from stage 3's holdout_frames.txt: none listed -> the calibrated
    fusion is off with a warning (and a primary that needs it is an error naming what it needs); a frame that
    is not in the train split is an error naming the file."""
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import DataSource, PipelineError, StageContext
    from stage3_student.model import Student
    art = tmp_path / "student"
    art.mkdir()
    torch.manual_seed(0)
    torch.save(Student(backbone="resnet18", crop_size=32, bf16=False).checkpoint(), art / "model.pt")
    data = DataSource(root=tiny_world, detections=tiny_world / "detections", identity="tiny", synthetic=True)

    def ctx(*extra):
        cfg = load_config(None, ["run.device=cpu", "run.progress=false", "dataset.max_frames=2", *extra])
        work = tmp_path / f"work{len(list(tmp_path.iterdir()))}"
        work.mkdir()
        return StageContext(cfg=cfg, section=cfg.stage4, data=data, inputs={"stage3_student": art}, work_dir=work,
                            key="k", device="cpu", progress=False)
    (art / "holdout_frames.txt").write_text("")
    with pytest.warns(UserWarning, match="pnp_fusion_ivw disabled"):
        assert D.make_setup(ctx()).pnp_calibration is None
    with pytest.warns(UserWarning, match="pnp_fusion_ivw disabled"), \
            pytest.raises(PipelineError, match=r"pnp_fusion_ivw.*holdout_fraction"):
        D.run(ctx("stage4.primary=pnp_fusion_ivw"))
    (art / "holdout_frames.txt").write_text("999999\n")
    with pytest.raises(PipelineError, match=r"holdout_frames.txt: frames \['999999'\] are not in the train"):
        D.make_setup(ctx())
