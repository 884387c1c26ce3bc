"""Stage 2: label rendering -> HDF5 round trip, resuming, bad files, quality metrics, inspect PLY, rays.

The data is a tiny analytic KITTI-layout world written here: cars are boxes, so the instance masks, the
exact NOCS, the depth completion and the Lidar points are all exact ray-box intersections."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from neurocs import geometry as geo
from neurocs.data import kitti as K
from neurocs.data import labels_h5
from neurocs.run.config import load_config
from neurocs.data.dataset import KittiDataset, crop_pixel_centres, crop_resize, instance_view
from neurocs.run.pipeline import DataSource, StageContext
from stage1_shape.checkpoint import save_shape_model
from stage1_shape.model import ShapeModel
from stage1_shape.render import rays_for_crop, render_instances, render_rays_reference
from stage2_labels import quality as Q
from stage2_labels.driver import STAGE, run
from stage2_labels.inspect import instance_cloud, inspect_cmd
from stage2_labels.render_labels import (LabelJob, partial_path, render_label_maps, render_views,
                                         write_label_file)

W, H = 160, 64
F = 100.0
P2 = np.array([[F, 0, 80.0, 6.0], [0, F, 30.0, 0.0], [0, 0, 1, 0.0]])   # b = (0.06, 0, 0)
TR = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]], np.float64)  # velo x forward -> camera z
CARS = {  # frame -> [(h, w, l, x, y_bottom, z, ry)]
    "000000": [(1.5, 1.7, 4.0, -2.5, 1.65, 9.0, 0.3), (1.4, 1.8, 4.2, 2.0, 1.65, 14.0, -1.2)],
    "000001": [(1.6, 1.7, 3.8, 0.5, 1.65, 8.0, 1.57), (1.5, 1.6, 4.1, 1.5, 1.65, 12.0, 0.0),
               (1.5, 1.8, 4.4, -3.0, 1.65, 16.0, 2.5)],
    "000002": [(1.5, 1.7, 4.0, 0.0, 1.65, 10.0, -0.6)],
}


def _render_frame(cars):
    """Nearest box hit per pixel: instance ids (row + 1), exact NOCS, camera z, amodal masks."""
    v, u = np.mgrid[0:H, 0:W]
    uv = np.stack([u, v], -1).reshape(-1, 2).astype(np.float64)
    o_cam, d = geo.pixel_rays_cam(uv, P2)
    best = np.full(len(uv), np.inf)
    inst = np.zeros(len(uv), np.int32)
    nocs = np.zeros((len(uv), 3))
    amodal = []
    for r, (h, w, l, x, y, z, ry) in enumerate(cars):
        dims = np.array([h, w, l])
        c = geo.bottom_center_to_center(np.array([x, y, z]), dims)
        oo = geo.cam_to_obj(o_cam[None], c, ry)[0]
        dd = d @ geo.yaw_to_rotation(ry)
        lhw = geo.dims_hwl_to_lhw(dims)
        tn, _, hit = geo.ray_box_intersection_obj(oo[None], dd, lhw / 2)
        amodal.append(hit.reshape(H, W))
        near = hit & (tn < best)
        best[near] = tn[near]
        inst[near] = r + 1
        nocs[near] = (oo + tn[near, None] * dd[near]) / lhw
    hit = np.isfinite(best)
    depth = np.zeros(len(uv))
    depth[hit] = (o_cam + best[hit, None] * d[hit])[:, 2]
    return inst.reshape(H, W), nocs.reshape(H, W, 3).astype(np.float32), depth.reshape(H, W), amodal


def make_world(root: Path) -> Path:
    tr = root / "training"
    calib = K.Calib(P2, P2, P2, P2, np.eye(3), TR, np.hstack([np.eye(3), np.zeros((3, 1))]))
    rng = np.random.default_rng(0)
    for fid, cars in CARS.items():
        inst, nocs, depth, amodal = _render_frame(cars)
        img = np.full((H, W, 3), 90, np.uint8)
        img[..., 2] = np.linspace(60, 200, W).astype(np.uint8)[None]
        for r in range(len(cars)):
            m = inst == r + 1
            img[m] = np.clip((nocs[m] + 0.5) * 160 + 40 * r, 0, 255).astype(np.uint8)
        rows = dict(type=[], truncated=[], occluded=[], alpha=[], bbox=[], dims=[], loc=[], ry=[])
        for r, (h, w, l, x, y, z, ry) in enumerate(cars):
            dims, loc = np.array([h, w, l]), np.array([x, y, z])
            box = geo.box2d_from_corners(geo.boxes_to_corners_cam(loc, dims, ry), P2, (W, H))
            frac = (inst == r + 1).sum() / max(amodal[r].sum(), 1)
            for k, val in (("type", "Car"), ("truncated", 0.0), ("occluded", 0 if frac >= 0.8 else (1 if frac >= 0.4 else 2)),
                           ("alpha", float(geo.alpha_from_ry(ry, x, z))), ("bbox", box), ("dims", dims),
                           ("loc", loc), ("ry", ry)):
                rows[k].append(val)
        K.write_png(tr / "image_2" / f"{fid}.png", img)
        K.write_label(tr / "label_2" / f"{fid}.txt", K.Labels.from_arrays(**rows))
        K.write_calib(tr / "calib" / f"{fid}.txt", calib)
        K.write_instance_png(tr / "instance_2" / f"{fid}.png", inst)
        K.write_depth_png(tr / "depth_dense" / f"{fid}.png", depth)
        # Lidar: the exact surface points of every 2nd pixel row and column (camera-visible points)
        o_cam, d = geo.pixel_rays_cam(np.stack(np.meshgrid(np.arange(0, W, 2), np.arange(0, H, 2)), -1)
                                      .reshape(-1, 2).astype(np.float64), P2)
        sub = depth[::2, ::2].reshape(-1)
        pts = (o_cam + d * (sub / d[:, 2])[:, None])[sub > 0]
        velo = geo.rect_to_velo(pts, np.eye(3), TR)
        K.write_velodyne(tr / "velodyne" / f"{fid}.bin", np.c_[velo, rng.random(len(velo))].astype(np.float32))
        (root / "exact").mkdir(parents=True, exist_ok=True)
        np.savez_compressed(root / "exact" / f"{fid}.npz", shape=np.array([H, W]), nocs=nocs, instance=inst,
                            depth=depth.astype(np.float32),
                            amodal_bits=np.packbits(np.array(amodal).reshape(len(amodal), -1), axis=1))
    K.write_split(root / "ImageSets" / "train.txt", ["000000", "000001"])
    K.write_split(root / "ImageSets" / "val.txt", ["000002"])
    return root


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return make_world(tmp_path_factory.mktemp("world"))


def _model(seed=0):
    torch.manual_seed(seed)
    m = ShapeModel(levels=(4, 8), feat_dim=2, num_bases=4, hidden=16, crop_size=16, encoder_width=8,
                   grid_init_std=0.5).eval()
    with torch.no_grad():   # a blob of density in the middle of the cube so that occupancy varies
        m.density_mlp[-1].bias.fill_(1.0)
    return m


@pytest.fixture(scope="module")
def stage1_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("s1")
    save_shape_model(d / "model.pt", _model(), {"crop_size": 16, "box_enlarge": 1.1, "n_samples": 8})
    (d / "manifest.json").write_text(json.dumps({"key": "s1key"}))
    return d


def _write(world, path, model, *, on_progress=None, B=2, S=12, split="train"):
    ds = KittiDataset(world, split, load_lidar=False, load_depth=False, synthetic=False)
    job = LabelJob(map_size=S, box_enlarge=1.1, encoder_enlarge=1.1, crop_size=16, n_samples=8, batch_instances=B)
    return write_label_file(path, ds, model, job, split=split, stage1_key="s1key",
                            config_yaml="stage2: test\n", progress=False, on_progress=on_progress)


# ---------------------------------------------------------------------------------------------- rays
def test_label_rays_are_stage1_crop_rays_through_the_map_pixel_centres():
    win, S = (37, 11, 61, 29), 6
    center, ry, dims = np.array([0.5, 0.8, 9.0]), 0.4, np.array([1.5, 1.7, 4.0])
    r = rays_for_crop(P2, win, (S, S), center, ry, dims)
    assert np.allclose(r.pix_uv, crop_pixel_centres(win, (S, S)).reshape(-1, 2), atol=1e-4)
    # every ray point, taken back to the camera frame, projects onto its pixel centre
    lhw = geo.dims_hwl_to_lhw(dims)
    for t in (3.0, 9.0):
        x_cam = geo.obj_to_cam((r.origins_nocs + t * r.dirs_nocs) * lhw, center, ry)
        uv, _ = geo.project_rect_to_image(x_cam, P2)
        assert np.abs(uv - r.pix_uv).max() < 1e-3


def test_batched_render_equals_single_and_reference(world):
    model = _model()
    ds = KittiDataset(world, "train", load_lidar=False, load_depth=False, synthetic=False)
    fr = ds.frame("000001")
    views = ds.frame_instances(fr, 1.1)
    S = 6
    maps = render_views(model, views, views, S, 16, 8, max_points=150)   # small chunks on purpose
    assert maps.nocs.shape == (3, S, S, 3) and maps.occupancy.shape == (3, S, S)
    assert 0.05 < maps.occupancy.max() and maps.occupancy.min() < 0.95     # the test model is not trivial
    for k in range(3):
        one = render_views(model, views[k:k + 1], views[k:k + 1], S, 16, 8)
        assert np.allclose(one.nocs[0], maps.nocs[k], atol=1e-5) and np.allclose(one.occupancy[0], maps.occupancy[k], atol=1e-6)
    # packing only the rays that hit the box changes nothing: stage 1's renderer over all rays
    from stage1_shape.encoder_input import encoder_input
    rays = [rays_for_crop(v.P2, v.window, (S, S), v.center, v.ry, v.dims) for v in views]
    assert not all(geo.ray_box_intersection_obj(r.origins_nocs, r.dirs_nocs, 0.5)[2].all() for r in rays)   # some miss
    lat_all = model.encode(torch.from_numpy(np.stack([encoder_input(v, 16) for v in views])), sample=False)
    with torch.no_grad():
        out = render_instances(model, lat_all, torch.from_numpy(np.stack([r.origins_nocs for r in rays])),
                               torch.from_numpy(np.stack([r.dirs_nocs for r in rays])), n_samples=8, stratified=False)
    assert np.allclose(out.occupancy.numpy().reshape(3, S, S), maps.occupancy, atol=1e-6)
    assert np.allclose(out.nocs.numpy().reshape(3, S, S, 3), maps.nocs, atol=1e-5)
    assert np.allclose(out.rgb.numpy().reshape(3, S, S, 3), maps.rgb, atol=1e-6)
    # against the slow per-ray reference renderer of stage 1, for the posterior-mean latents
    v = views[0]
    lat = model.encode(torch.from_numpy(encoder_input(v, 16)[None]), sample=False)
    r = rays_for_crop(v.P2, v.window, (S, S), v.center, v.ry, v.dims)
    ref = render_rays_reference(lambda p: tuple(t[0] for t in model.query(p[None], lat)),
                                torch.from_numpy(r.origins_nocs), torch.from_numpy(r.dirs_nocs), 8)
    assert np.allclose(ref.occupancy.numpy().reshape(S, S), maps.occupancy[0], atol=1e-4)
    ok = ref.occupancy.numpy().reshape(S, S) > 1e-3
    assert np.allclose(ref.nocs.numpy().reshape(S, S, 3)[ok], maps.nocs[0][ok], atol=1e-3)


# ---------------------------------------------------------------------------- round trip, resume
def test_round_trip_render_h5_read(world, tmp_path):
    model = _model()
    st = _write(world, tmp_path / "labels_train.h5", model)
    assert st.num_instances == 5 and st.rendered == 5 and st.batches == 3 and not st.resumed
    assert not partial_path(tmp_path / "labels_train.h5").exists()
    ds = KittiDataset(world, "train", load_lidar=False, load_depth=False, synthetic=False)
    with labels_h5.open_label_file(tmp_path / "labels_train.h5") as f:
        assert f.attrs["stage1_key"] == "s1key" and int(f.attrs["map_size"]) == 12 and f.attrs["split"] == "train"
        idx = labels_h5.read_index(f)
        assert [(a, int(b)) for a, b in zip(idx["frame_id"], idx["row"])] == ds.instance_refs()
        for i in (0, 3):
            inst = labels_h5.read_instance(f, i)
            fr = ds.frame(inst.frame_id)
            v = instance_view(fr, inst.row, 1.1)
            assert tuple(inst.window) == v.window
            assert np.allclose(inst.box, np.r_[v.dims, v.loc, v.ry]) and np.allclose(inst.P2, P2)
            assert np.array_equal(inst.mask, crop_resize(v.visible, (0, 0, *v.visible.shape[::-1]), (12, 12), nearest=True))
            maps = render_views(model, [v], [v], 12, 16, 8)
            assert np.allclose(inst.nocs, maps.nocs[0], atol=2e-3)              # float16 storage
            assert np.allclose(inst.occupancy, maps.occupancy[0], atol=1e-3)
            assert np.abs(inst.rgb.astype(int) - np.round(maps.rgb[0] * 255)).max() <= 1
            assert inst.difficulty == v.difficulty and inst.occluded == v.occluded


def test_resume_after_interruption_is_identical(world, tmp_path):
    model = _model()
    full = tmp_path / "full" / "labels_train.h5"
    full.parent.mkdir()
    _write(world, full, model)

    class Kill(Exception):
        pass

    def kill_after(k):
        if k == 2:
            raise Kill

    part = tmp_path / "labels_train.h5"
    with pytest.raises(Kill):
        _write(world, part, model, on_progress=kill_after)
    assert not part.exists() and partial_path(part).exists()
    with h5py.File(partial_path(part), "r") as f:
        assert f["done"][...].tolist() == [True, True, True, True, False] and not f.attrs["complete"]
    calls = []
    st = _write(world, part, model, on_progress=calls.append)
    assert st.resumed and st.rendered == 1 and calls == [1]
    with labels_h5.open_label_file(full) as a, labels_h5.open_label_file(part) as b:
        for k in labels_h5.DATASETS:
            assert np.array_equal(a[k][...], b[k][...]), k


def test_bad_partial_files_are_refused_with_their_name(world, tmp_path):
    model = _model()
    part = partial_path(tmp_path / "labels_train.h5")

    def stop(k):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _write(world, tmp_path / "labels_train.h5", model, on_progress=stop)
    with h5py.File(part, "a") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(labels_h5.LabelFileError, match=r"labels_train\.h5\.partial: schema version 99"):
        _write(world, tmp_path / "labels_train.h5", model)
    data = part.read_bytes()
    part.write_bytes(data[: len(data) // 3])
    with pytest.raises(labels_h5.LabelFileError, match=r"labels_train\.h5\.partial: not a readable HDF5 file"):
        _write(world, tmp_path / "labels_train.h5", model)
    part.unlink()
    with pytest.raises(KeyboardInterrupt):
        _write(world, tmp_path / "labels_train.h5", model, on_progress=stop)
    with pytest.raises(labels_h5.LabelFileError, match=r"labels_train\.h5\.partial: partial label file of another job"):
        _write(world, tmp_path / "labels_train.h5", model, S=10)


# --------------------------------------------------------------------------------------- quality
def test_quality_hand_cases():
    S = 4
    rng = np.random.default_rng(1)
    exact = rng.uniform(-0.5, 0.5, (S, S, 3))
    mask = np.zeros((S, S), bool)
    mask[1:3, :] = True                                                       # 8 GT pixels
    lhw = np.array([4.0, 1.5, 1.8])
    # exact NOCS fed as the rendered label: 0 cm, coverage 1
    q = Q.instance_quality(exact, np.ones((S, S)), mask, exact, mask, lhw)
    assert q.mask_pixels == 8 and q.labelled["rendered"] == 8 and np.all(q.err["rendered"] == 0)
    # offset (0.01, 0.01, 0.01) in NOCS -> |(4, 1.5, 1.8)| cm = sqrt(16 + 2.25 + 3.24) = 4.6357 cm
    occ = np.ones((S, S))
    occ[1, 0] = 0.4                                                           # one GT pixel not labelled
    q = Q.instance_quality(exact + 0.01, occ, mask, exact, mask, lhw)
    assert q.labelled["rendered"] == 7 and np.allclose(q.err["rendered"], 4.635730, atol=1e-5)
    # Lidar: two points on GT pixel (1, 1) (one exact, one 0.05 off in x -> 20 cm), one off the mask
    ii, jj = np.array([1, 1, 0]), np.array([1, 1, 3])
    pts = np.stack([exact[1, 1], exact[1, 1] + [0.05, 0, 0], exact[0, 3] + 0.2])
    lid = Q.LidarSample(ii, jj, pts, exact[ii, jj], mask[ii, jj])
    dn = exact.copy()
    dn[2, 2] += [0, 0.1, 0]                                                    # 0.1 * 1.5 m = 15 cm
    dv = mask.copy()
    dv[1, :] = False                                                           # 4 of 8 GT pixels valid
    q = Q.instance_quality(exact, occ, mask, exact, mask, lhw, lid, (dn, dv))
    assert np.allclose(np.sort(q.err["lidar"]), [0.0, 20.0]) and q.labelled["lidar"] == 1
    assert q.labelled["depth"] == 4 and np.allclose(np.sort(q.err["depth"]), [0, 0, 0, 15.0])
    acc = Q.QualityAccumulator()
    acc.add(q, 25.0, 1)
    res = acc.result()
    assert list(res) == ["all", "20-40m", "occ1"]
    d = res["all"].sources["depth"]
    assert d.coverage == 0.5 and d.median_cm == 0.0 and np.isclose(d.p90_cm, np.percentile([0, 0, 0, 15.0], 90))
    assert np.isclose(res["occ1"].sources["rendered"].coverage, 7 / 8)


def test_map_pixel_of_uv_inverts_pixel_centres():
    win, S = (10, 20, 40, 35), 6
    c = crop_pixel_centres(win, (S, S)).reshape(-1, 2)
    i, j, inside = Q.map_pixel_of_uv(c + 0.49 * np.array([30 / S, 15 / S]), win, S)
    assert inside.all() and np.array_equal(i * S + j, np.arange(S * S))
    _, _, inside = Q.map_pixel_of_uv(np.array([[9.4, 25.0], [10.0 - 0.5, 25.0], [39.6, 25.0]]), win, S)
    assert inside.tolist() == [False, True, False]


def test_quality_of_exact_labels_on_the_world(world, tmp_path):
    """A label file holding the exact NOCS (occupancy 1 on the mask) scores 0 cm; the Lidar / depth
    alternatives of the analytic world are exact up to map resampling and PNG depth quantization."""
    model = _model()
    path = tmp_path / "labels_train.h5"
    _write(world, path, model, S=16)
    ds = KittiDataset(world, "train")
    with h5py.File(path, "r+") as f:
        for i in range(len(f["row"])):
            fid, row = f["frame_id"][i].decode(), int(f["row"][i])
            v = instance_view(ds.frame(fid), row, window=tuple(f["window"][i]))
            win = (0, 0, *v.visible.shape[::-1])
            f["nocs"][i] = crop_resize(v.exact_nocs, win, (16, 16), nearest=True).astype(np.float16)
            f["occupancy"][i] = f["mask"][i].astype(np.float16)
    r = Q.evaluate_label_file(path, ds, progress=False, panel_count=2)
    a = r.buckets["all"]
    assert a.instances == 5 and a.sources["rendered"].coverage == 1.0
    assert a.sources["rendered"].p90_cm < 0.2                               # float16 rounding only
    assert a.sources["depth"].median_cm < 1.0 and 0.3 < a.sources["depth"].coverage <= 1.0
    assert a.sources["lidar"].p90_cm < 0.01 and 0.0 < a.sources["lidar"].coverage < 0.6   # sparse, exact points
    assert set(r.buckets) >= {"all", "0-20m", "occ0"}
    assert "rendered" in Q.format_table([r])
    Q.write_panel(tmp_path / "panel.png", r.panel_items)
    assert K.read_image(tmp_path / "panel.png").shape[0] > 2 * 16


# ------------------------------------------------------------------------------------- driver
def test_driver_run_writes_labels_and_quality(world, stage1_dir, tmp_path):
    cfg = load_config(None, ["stage2.map_size=8", "stage2.n_samples=8", "stage2.batch_instances=4", "stage2.panels=2",
                           "stage2.splits=[train, val]"])
    data = DataSource(root=world, detections=world / "detections", identity="testworld", synthetic=True)
    ctx = StageContext(cfg=cfg, section=cfg.stage2, data=data, inputs={"stage1_shape": stage1_dir},
                       work_dir=tmp_path / "work", key="k2", device="cpu", progress=False)
    assert STAGE.name == "stage2_labels" and STAGE.inputs(cfg) == ("stage1_shape",)
    m = run(ctx)
    assert m["splits"]["train"]["instances"] == 5 and m["splits"]["val"]["instances"] == 1
    for s in ("train", "val"):
        with labels_h5.open_label_file(tmp_path / "work" / f"labels_{s}.h5") as f:
            assert f.attrs["stage1_key"] == "s1key" and f.attrs["imageset"] == s and f["nocs"].shape[1] == 8
    qj = json.loads((tmp_path / "work" / "quality.json").read_text())
    assert set(qj) == {"train", "val"} and "rendered" in qj["train"]["buckets"]["all"]["sources"]
    assert (tmp_path / "work" / "quality_train.png").exists()


# ------------------------------------------------------------------------------------- inspect
def test_inspect_ply(world, tmp_path):
    import open3d as o3d
    path = tmp_path / "labels_train.h5"
    _write(world, path, _model(), S=16)
    with labels_h5.open_label_file(path) as f:
        inst = labels_h5.read_instance(f, 1)
    sel = (inst.occupancy > 0.5) & inst.mask
    assert sel.sum() > 10
    res = CliRunner().invoke(inspect_cmd, [str(path), "--instance", "1", "--out", str(tmp_path / "o"), "--show"],
                             env={"DISPLAY": ""})
    assert res.exit_code == 0, res.output
    assert "schema version  1" in res.output and "map size        16 x 16" in res.output
    assert "no display" in res.output
    pc = o3d.io.read_point_cloud(str(tmp_path / "o" / "labels_train_inst1.ply"))
    pts = np.asarray(pc.points)
    lhw = geo.dims_hwl_to_lhw(inst.box[:3])
    assert len(pts) == sel.sum()
    assert np.allclose(pts, inst.nocs[sel] * lhw, atol=1e-5)
    assert np.all(np.abs(pts) <= lhw / 2 + 1e-4)          # rendered NOCS lie in the cube -> inside the box
    assert np.allclose(np.asarray(pc.colors), np.clip(inst.nocs[sel] + 0.5, 0, 1), atol=0.5 / 255 + 1e-6)  # PLY colours are 8 bit
    ls = o3d.io.read_line_set(str(tmp_path / "o" / "labels_train_inst1_box.ply"))
    assert len(ls.lines) == 12 and np.allclose(np.abs(np.asarray(ls.points)), lhw / 2)
    # camera frame: the points lie inside the placed box
    cam = instance_cloud(inst, "rgb", "camera")
    c = geo.bottom_center_to_center(inst.box[3:6], inst.box[:3])
    back = geo.cam_to_obj(cam.points, c, inst.box[6])
    assert np.allclose(back, pts, atol=1e-6)
    res = CliRunner().invoke(inspect_cmd, [str(path), "--frame", "000001", "--out", str(tmp_path / "o"), "--colour", "rgb"])
    assert res.exit_code == 0, res.output
    n1 = sum(int(((labels_h5.read_instance(f, i).occupancy > 0.5) & labels_h5.read_instance(f, i).mask).sum())
             for f in [labels_h5.open_label_file(path)] for i in (2, 3, 4))
    assert len(np.asarray(o3d.io.read_point_cloud(str(tmp_path / "o" / "labels_train_frame000001.ply")).points)) == n1
    # a bad file: refused naming it
    (tmp_path / "bad.h5").write_bytes(b"not hdf5")
    res = CliRunner().invoke(inspect_cmd, [str(tmp_path / "bad.h5")])
    assert res.exit_code != 0 and "bad.h5: not a readable HDF5 file" in res.output


def test_inspect_registered_in_cli():
    from neurocs.run.cli import main
    res = CliRunner().invoke(main, ["inspect", "--help"])
    assert res.exit_code == 0 and "--frame-coords" in res.output


def test_resume_after_sigkill(world, tmp_path):
    """A real kill (SIGKILL right after the 2nd batch was flushed) leaves a partial file that resumes to the
    same arrays as an uninterrupted run."""
    import os
    import subprocess
    import sys
    script = (
        "import os, signal, sys\n"
        f"sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from pathlib import Path\n"
        "import test_stage2 as T\n"
        "kill = lambda k: os.kill(os.getpid(), signal.SIGKILL) if k == 2 else None\n"
        f"T._write(Path({str(world)!r}), Path({str(tmp_path / 'labels_train.h5')!r}), T._model(), on_progress=kill)\n")
    p = subprocess.run([sys.executable, "-c", script], cwd=Path(__file__).parents[1], capture_output=True)
    assert p.returncode == -9, p.stderr.decode()[-2000:]
    part = partial_path(tmp_path / "labels_train.h5")
    with h5py.File(part, "r") as f:
        assert f["done"][...].sum() == 4
    st = _write(world, tmp_path / "labels_train.h5", _model())
    assert st.resumed and st.rendered == 1
    _write(world, tmp_path / "full.h5", _model())
    with labels_h5.open_label_file(tmp_path / "full.h5") as a, labels_h5.open_label_file(tmp_path / "labels_train.h5") as b:
        for k in ("window", "box", "nocs", "occupancy", "mask", "rgb", "done"):
            assert np.array_equal(a[k][...], b[k][...]), k
