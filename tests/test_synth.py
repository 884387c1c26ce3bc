"""Tests of the synthetic KITTI-format world (neurocs.synth) on a tiny 4-frame world at full resolution."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from neurocs import geometry as G
from neurocs.data import kitti as K
from neurocs.data.kins import read_kins_masks
from neurocs.configs.synth import DetectorNoiseConfig, SynthConfig
from neurocs.synth import (OCCLUSION_THRESHOLDS, detect_frame, detector_identity, generate_world, is_complete, read_exact, world_identity,
                           write_preview)
from neurocs.synth import meshes as M
from neurocs.synth.calib import IMAGE_H, IMAGE_W, kitti_calib, lidar_pose

CFG = SynthConfig(frames=4, seed=3, val_fraction=0.5, workers=1)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "world"
    generate_world(CFG, root, progress=False)
    return root


def _ids(root):
    return K.read_split(root / "ImageSets" / "train.txt") + K.read_split(root / "ImageSets" / "val.txt")


def test_layout_and_splits(world):
    ids = sorted(_ids(world))
    assert ids == [f"{i:06d}" for i in range(CFG.frames)]
    tr = world / "training"
    for fid in ids:
        for sub, ext in (("image_2", "png"), ("label_2", "txt"), ("calib", "txt"), ("velodyne", "bin"),
                         ("depth_dense", "png"), ("instance_2", "png")):
            assert (tr / sub / f"{fid}.{ext}").is_file(), f"{sub}/{fid}.{ext} missing"
        assert (world / "exact" / f"{fid}.npz").is_file()
        img = K.read_image(tr / "image_2" / f"{fid}.png")
        assert img.shape == (IMAGE_H, IMAGE_W, 3) and img.dtype == np.uint8
    for split in ("train", "val"):
        for fid in K.read_split(world / "ImageSets" / f"{split}.txt"):
            assert (world / "detections" / split / f"{fid}.txt").is_file()
    meta = json.loads((world / "world.json").read_text())
    assert meta["identity"] == world_identity(CFG)
    assert meta["counts"]["frames"] == CFG.frames


def test_same_seed_byte_identical(world, tmp_path):
    """A second run (with two worker processes) writes exactly the same bytes."""
    other = tmp_path / "again"
    generate_world(dataclasses.replace(CFG, workers=2), other, progress=False)
    a = sorted(p.relative_to(world) for p in world.rglob("*") if p.is_file())
    b = sorted(p.relative_to(other) for p in other.rglob("*") if p.is_file())
    assert a == b
    diff = [str(p) for p in a if (world / p).read_bytes() != (other / p).read_bytes()]
    assert not diff, f"files differ between runs: {diff[:5]}"


def test_identity():
    """The world's identity ignores the workers and the detector; the detections' identity follows both the
    detector and the world."""
    other_det = dataclasses.replace(CFG, detector=dataclasses.replace(CFG.detector, yaw_std=0.2))
    assert world_identity(CFG) == world_identity(dataclasses.replace(CFG, workers=7))
    assert world_identity(CFG) != world_identity(dataclasses.replace(CFG, seed=4))
    assert world_identity(CFG) == world_identity(other_det)
    assert detector_identity(CFG) != detector_identity(other_det)
    assert detector_identity(CFG) != detector_identity(dataclasses.replace(CFG, seed=4))
    assert detector_identity(CFG) == detector_identity(dataclasses.replace(CFG, workers=7))


def test_bad_config_names_the_field(tmp_path):
    with pytest.raises(ValueError, match="cars_min"):
        generate_world(dataclasses.replace(CFG, cars_min=5, cars_max=2), tmp_path / "w", progress=False)
    with pytest.raises(ValueError, match="val_fraction"):
        generate_world(dataclasses.replace(CFG, val_fraction=1.5), tmp_path / "w", progress=False)
    with pytest.raises(K.KittiFormatError, match="000099"):
        read_exact(tmp_path, "000099")


def test_calib_is_kittis(kitti_fixture):
    real = K.read_calib(kitti_fixture / "training" / "calib" / "000000.txt")   # conftest: NEUROCS_KITTI_FIXTURE
    ours = kitti_calib()
    for k in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        np.testing.assert_array_equal(getattr(ours, k), getattr(real, k), err_msg=k)
    # Lidar ~1.71 m above the road (camera at 1.65 m, Lidar 6 cm above it), facing forward
    pose = lidar_pose(ours)
    assert abs(CFG.camera_height - pose.origin_rect[1] - 1.71) < 0.01
    np.testing.assert_allclose(pose.R_velo_to_rect @ [1, 0, 0], [0, 0, 1], atol=0.02)


def test_labels_parse_and_are_consistent(world):
    P2 = kitti_calib().P2
    n_cars = 0
    for fid in _ids(world):
        lab = K.read_label(world / "training" / "label_2" / f"{fid}.txt")
        assert set(lab.type) <= {"Car", "Pedestrian", "Misc"}
        assert np.all((lab.occluded >= 0) & (lab.occluded <= 2)) and np.all((lab.truncated >= 0) & (lab.truncated <= 1))
        np.testing.assert_allclose(G.wrap_angle(lab.alpha - G.alpha_from_ry(lab.ry, lab.loc[:, 0], lab.loc[:, 2]) + 1),
                                   1, atol=0.011)
        # each 2D box is the clipped box of the projected 3D box (labels keep 2 decimals)
        corners = G.boxes_to_corners_cam(lab.loc, lab.dims, lab.ry)
        assert corners[..., 2].min() > 0.29
        np.testing.assert_allclose(lab.bbox, G.box2d_from_corners(corners, P2, (IMAGE_W, IMAGE_H)), atol=0.006)
        cars = lab.type == "Car"
        n_cars += cars.sum()
        assert np.allclose(lab.loc[cars, 1], CFG.camera_height)  # cars stand on the road
    assert n_cars >= 2 * CFG.frames


def test_masks_nocs_kins_agree(world):
    kins = world / "training" / "kins" / "instances.json"
    for fid in _ids(world):
        lab = K.read_label(world / "training" / "label_2" / f"{fid}.txt")
        inst = K.read_instance_png(world / "training" / "instance_2" / f"{fid}.png")
        ex = read_exact(world, fid)
        np.testing.assert_array_equal(inst, ex.instance)
        assert ex.amodal.shape == (len(lab), IMAGE_H, IMAGE_W)
        assert inst.max() == len(lab)
        vis, amo, layer = read_kins_masks(kins, int(fid), lab, (IMAGE_H, IMAGE_W))
        assert (layer >= 0).all(), f"{fid}: a label row has no KINS annotation"
        car_px = np.isin(inst, np.flatnonzero(lab.type == "Car") + 1)
        has_nocs = np.abs(ex.nocs).sum(-1) > 0
        assert not has_nocs[~car_px].any(), "NOCS outside car pixels"
        assert has_nocs[car_px].mean() > 0.999
        assert np.abs(ex.nocs).max() <= 0.5 + 1e-5
        assert (ex.depth[inst > 0] > 0).all()
        for r in range(len(lab)):
            v = inst == r + 1
            assert v.sum() > 0, f"{fid} row {r}: labelled but invisible"
            np.testing.assert_array_equal(vis[r], v)
            np.testing.assert_array_equal(amo[r], ex.amodal[r])
            assert not (v & ~ex.amodal[r]).any(), "visible pixels outside the amodal mask"
            ys, xs = np.nonzero(ex.amodal[r])
            x1, y1, x2, y2 = lab.bbox[r]
            assert xs.min() >= x1 - 1 and xs.max() <= x2 + 1 and ys.min() >= y1 - 1 and ys.max() <= y2 + 1
            frac = v.sum() / ex.amodal[r].sum()
            want = 0 if frac >= OCCLUSION_THRESHOLDS[0] else (1 if frac >= OCCLUSION_THRESHOLDS[1] else 2)
            assert lab.occluded[r] == want


def test_exact_depth_backprojects_to_nocs(world):
    """Back-projecting the exact depth along the pixel ray lands on NOCS x size in the label's box (< 1 mm)."""
    P2 = kitti_calib().P2
    rng = np.random.default_rng(0)
    worst, n = 0.0, 0
    for fid in _ids(world):
        lab = K.read_label(world / "training" / "label_2" / f"{fid}.txt")
        ex = read_exact(world, fid)
        for r in np.flatnonzero(lab.type == "Car"):
            ys, xs = np.nonzero(ex.instance == r + 1)
            pick = rng.choice(len(ys), min(200, len(ys)), replace=False)
            ys, xs = ys[pick], xs[pick]
            o, d = G.pixel_rays_cam(np.stack([xs, ys], -1).astype(np.float64), P2)
            t = (ex.depth[ys, xs] - o[2]) / d[:, 2]
            x_cam = o + t[:, None] * d
            centre = G.bottom_center_to_center(lab.loc[r], lab.dims[r])
            x_obj = G.cam_to_obj(x_cam, centre, lab.ry[r])
            err = np.abs(x_obj - G.nocs_to_obj(ex.nocs[ys, xs], lab.dims[r])).max()
            worst = max(worst, err)
            n += len(ys)
    assert n > 500
    assert worst < 1e-3, f"largest back-projection error {worst * 1000:.3f} mm"


def test_lidar_hits_cars(world):
    """Lidar points that fall on a car's visible pixels at its exact depth lie in its NOCS cube."""
    calib = kitti_calib()
    near_cars, near_hit = 0, 0
    for fid in _ids(world):
        lab = K.read_label(world / "training" / "label_2" / f"{fid}.txt")
        ex = read_exact(world, fid)
        pts = K.read_velodyne(world / "training" / "velodyne" / f"{fid}.bin")
        assert pts.dtype == np.float32 and pts.shape[1] == 4 and len(pts) > 20000
        assert (pts[:, 3] >= 0).all() and (pts[:, 3] <= 1).all()
        assert pts[:, 0].min() > 0  # forward field of view only
        rect = G.velo_to_rect(pts[:, :3], calib.R0_rect, calib.Tr_velo_to_cam)
        # the road is at y = camera height: the lowest points are road returns
        assert abs(np.median(rect[rect[:, 1] > 1.4, 1]) - CFG.camera_height) < 0.05
        uv, _ = G.project_rect_to_image(rect, calib.P2)
        ok = (rect[:, 2] > 1) & (uv[:, 0] >= 0) & (uv[:, 0] < IMAGE_W - 0.5) & (uv[:, 1] >= 0) & (uv[:, 1] < IMAGE_H - 0.5)
        ui, vi = np.round(uv[ok]).astype(int).T
        row = ex.instance[vi, ui] - 1
        zd = ex.depth[vi, ui]
        for r in np.flatnonzero(lab.type == "Car"):
            on = (row == r) & (np.abs(rect[ok, 2] - zd) < 0.15)
            centre = G.bottom_center_to_center(lab.loc[r], lab.dims[r])
            nocs = G.obj_to_nocs(G.cam_to_obj(rect[ok][on], centre, lab.ry[r]), lab.dims[r])
            margin = 0.08 / lab.dims[r].min()  # 8 cm: range noise + Lidar / camera parallax
            assert (np.abs(nocs) <= 0.5 + margin).all(), f"{fid} row {r}: Lidar point outside the box"
            inside = (np.abs(G.obj_to_nocs(G.cam_to_obj(rect, centre, lab.ry[r]), lab.dims[r])) <= 0.5).all(1)
            vis = (ex.instance == r + 1).sum()
            if lab.loc[r, 2] < 30 and vis > 2000:
                near_cars += 1
                near_hit += inside.sum() >= 0.01 * vis  # at least one point per 100 visible pixels
    assert near_cars >= 1 and near_hit >= 0.8 * near_cars


def test_depth_completion(world):
    for fid in _ids(world)[:2]:
        ex = read_exact(world, fid)
        dc = K.read_depth_png(world / "training" / "depth_dense" / f"{fid}.png", (IMAGE_H, IMAGE_W))
        np.testing.assert_array_equal(dc == 0, ex.depth == 0)  # 0 exactly on sky
        m = (ex.depth > 0) & (ex.depth < 80)
        rel = np.abs(dc[m] - ex.depth[m]) / ex.depth[m]
        assert np.median(rel) < 0.03 and np.median(rel) > 1e-4  # noisy but close
        near, far = m & (ex.depth < 10), m & (ex.depth > 30)
        assert np.abs(dc - ex.depth)[far].mean() > np.abs(dc - ex.depth)[near].mean()  # noise grows with depth


def test_gt_as_results_scores_100(world, tmp_path):
    """GT labels written as result files score AP 100. KITTI's get_thresholds adds at most one score
    threshold per true positive, so fewer than 40 moderate cars cannot reach 100: the 4 frames are
    evaluated three times over under distinct ids (the same files through evaluate_dirs, then in memory)."""
    from neurocs.evaluation import evaluate, evaluate_dirs
    ids = _ids(world)
    gt = {}
    for fid in ids:
        lab = K.read_label(world / "training" / "label_2" / f"{fid}.txt")
        K.write_label(tmp_path / f"{fid}.txt", lab, with_score=True)
        gt[fid] = lab
    res = evaluate_dirs(world / "training" / "label_2", tmp_path, ids).to_json()
    assert res["num_gt"] == res["num_dt"] > 0
    big = {f"{k}{fid}": K.read_label(tmp_path / f"{fid}.txt", result=True) for k in range(3) for fid in ids}
    big_gt = {f"{k}{fid}": gt[fid] for k in range(3) for fid in ids}
    res = evaluate(big_gt, big).to_json()
    assert res["num_valid_gt"]["moderate"] >= 40
    for metric in ("bbox", "bev", "3d"):
        assert res["AP40"][metric]["moderate"] == pytest.approx(100.0, abs=1e-6), metric


def test_detector_noise_free_is_exact_and_noise_grows_with_depth():
    P2 = kitti_calib().P2
    z = np.linspace(8, 55, 40)
    n = len(z)
    dims = np.tile([1.5, 1.6, 3.9], (n, 1))
    loc = np.stack([np.linspace(-4, 4, n), np.full(n, 1.65), z], -1)
    ry = np.linspace(-3, 3, n)
    box = G.box2d_from_corners(G.boxes_to_corners_cam(loc, dims, ry), P2, (IMAGE_W, IMAGE_H))
    gt = K.Labels.from_arrays(["Car"] * n, np.zeros(n), np.zeros(n), G.alpha_from_ry(ry, loc[:, 0], z), box, dims, loc, ry)
    zero = DetectorNoiseConfig(detect_prob=1.0, miss_depth_scale=1e12, box2d_jitter=0, size_rel_std_h=0, size_rel_std_w=0,
                               size_rel_std_l=0, depth_abs_std=0,
                               depth_rel_std=0, depth_quad_std=0, center_px_std=0, yaw_std=0, yaw_outlier_prob=0,
                               yaw_flip_prob=0, fp_per_frame=0)
    det = detect_frame(gt, P2, zero, np.random.default_rng(0))
    assert len(det) == n
    np.testing.assert_allclose(det.loc, loc, atol=1e-9)
    np.testing.assert_allclose(det.ry, ry, atol=1e-9)
    np.testing.assert_allclose(det.bbox, box, atol=1e-9)
    # default noise without misses / false positives: detections come in GT order, so errors pair up;
    # depth-error core std = 0.05 + 0.014 z (unoccluded, untruncated): 0.25 m at z = 14, 0.75 m at z = 50
    keep_all = dataclasses.replace(DetectorNoiseConfig(), detect_prob=1.0, miss_depth_scale=1e12, fp_per_frame=0)
    err = np.array([detect_frame(gt, P2, keep_all, np.random.default_rng(s)).loc[:, 2] - z for s in range(60)])
    near, far = np.abs(err[:, z < 20]), np.abs(err[:, z > 40])
    assert 1.8 < np.median(far) / np.median(near) < 6
    # with the defaults, cars are missed and false positives appear
    n_det = sum(len(detect_frame(gt, P2, DetectorNoiseConfig(), np.random.default_rng(s))) for s in range(60))
    fp_only = dataclasses.replace(DetectorNoiseConfig(), detect_prob=0.0)
    n_fp = sum(len(detect_frame(gt, P2, fp_only, np.random.default_rng(s))) for s in range(60))
    assert 0.7 * 60 * n < n_det - n_fp < 60 * n and 0.3 * 60 < n_fp < 1.0 * 60


def test_car_family():
    rng = np.random.default_rng(0)
    for t in range(len(M.BODY_TYPES)):
        base = M.sample_car_shape(rng)
        car = M.build_car(dataclasses.replace(base, body_type=t, profile=tuple(M._PROFILES[t])))
        v, tri = car.mesh.vertices, car.mesh.triangles[:car.n_body_tris]
        # closed, consistently oriented body: every directed edge has its reverse
        e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        fwd = set(map(tuple, e))
        assert all((b, a) in fwd for a, b in fwd), M.BODY_TYPES[t]
        a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
        assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() > 0  # outward
        # tight box, centred: dims = requested h, w, l
        np.testing.assert_allclose(v.min(0), -v.max(0), atol=1e-9)
        np.testing.assert_allclose(car.dims_hwl, [base.height, base.width, base.length], atol=1e-9)
        # left-right symmetric: mirroring z maps the vertex set onto itself
        from scipy.spatial import cKDTree
        dist, _ = cKDTree(v).query(v * [1, 1, -1])
        assert dist.max() < 1e-9, f"{M.BODY_TYPES[t]}: asymmetric by {dist.max()}"
    dims = np.array([M.build_car(M.sample_car_shape(rng)).dims_hwl for _ in range(400)])
    # KITTI cars: h, w, l = 1.53 +- 0.14, 1.63 +- 0.10, 3.88 +- 0.43
    mean, std = dims.mean(0), dims.std(0)
    assert (np.abs(mean - [1.53, 1.63, 3.88]) < [0.04, 0.03, 0.1]).all(), f"mean h w l {mean}"
    assert (np.abs(std / [0.14, 0.10, 0.43] - 1) < 0.45).all(), f"std h w l {std}"


def test_atomic_publish(tmp_path, monkeypatch):
    import neurocs.synth.detector as D
    out = tmp_path / "w"
    cfg = dataclasses.replace(CFG, frames=1)

    def boom(*a, **k):
        raise RuntimeError("killed")
    monkeypatch.setattr(D, "simulate_detections", boom)
    with pytest.raises(RuntimeError):
        generate_world(cfg, out, progress=False)
    assert not out.exists() and not is_complete(out)
    partial = tmp_path / ".w.partial"
    assert partial.is_dir() and not (partial / "world.json").exists() and not is_complete(partial)


def test_preview(world, tmp_path):
    out = tmp_path / "p.png"
    write_preview(world, out, _ids(world)[:2])
    img = K.read_image(out)
    assert img.shape[0] > 4 * IMAGE_H and img.shape[1] == IMAGE_W


def test_open3d_barycentric_convention():
    """Smooth shading assumes open3d's hit = (1 - u - v) v0 + u v1 + v v2 (float32 precision)."""
    from neurocs.synth import render as R
    from neurocs.synth.scene import sample_layout
    from neurocs.synth.world import _pixel_rays
    o, d = _pixel_rays()
    lay = sample_layout(CFG, np.random.default_rng([0, 2, 1]), kitti_calib().P2)
    scene, gmap = R.build_scene(lay.objects)
    hits = R.cast(scene, gmap, o, d)
    checked = 0
    for i, ob in enumerate(lay.objects):
        sel = np.flatnonzero(hits.obj == i)
        if ob.kind != "car" or not len(sel):
            continue
        p = o + hits.t[sel, None] * d[sel]
        tri = ob.triangles[hits.prim[sel]]
        uv = hits.bary[sel].astype(np.float64)
        q = (1 - uv[:, :1] - uv[:, 1:]) * ob.vertices[tri[:, 0]] + uv[:, :1] * ob.vertices[tri[:, 1]] \
            + uv[:, 1:] * ob.vertices[tri[:, 2]]
        assert np.abs(q - p).max() < 2e-4
        checked += len(sel)
    assert checked > 100
