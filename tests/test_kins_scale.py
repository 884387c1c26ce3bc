"""KINS at KITTI's size: a generated KINS-format root (both generations) read through KittiDataset.

:func:`make_kins_root` is also what ``bench/bench_dataset.py`` uses at full size (7,481 images, ~60 k
polygon annotations); the tests here use a small version so they run in seconds. The generated file
behaves like the real ones in the ways that broke before: ``images[].id`` are not frame numbers, a few
frames are not in the file, several categories share a frame, and some car rows have no annotation.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from neurocs.data import kins, kitti
from neurocs.configs.run import DatasetConfig
from neurocs.data.dataset import KittiDataset

IMAGE_H, IMAGE_W = 375, 1242
P2 = np.array([[721.5377, 0, 609.5593, 44.85728], [0, 721.5377, 172.854, 0.2163791], [0, 0, 1, 0.002745884]])
# KITTI types of generated annotations and their frequencies (cars dominate, as in KINS)
TYPES = ["Car", "Car", "Car", "Car", "Car", "Pedestrian", "Van", "Cyclist", "Truck", "Misc"]


def _polygon(box, n, rng, shrink=1.0):
    """A closed star-convex polygon of n vertices inside box (x1 y1 x2 y2), 2 decimals, flat list."""
    x1, y1, x2, y2 = box
    cx, cy, rx, ry = (x1 + x2) / 2, (y1 + y2) / 2, (x2 - x1) / 2 * shrink, (y2 - y1) / 2 * shrink
    t = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = rng.uniform(0.85, 1.0, n)
    xy = np.stack([cx + rx * r * np.cos(t), cy + ry * r * np.sin(t)], 1)
    return [round(float(v), 2) for v in xy.ravel()]


def make_kins_root(root: Path, n_images: int, per_image: int = 8, generation: str = "2020", seed: int = 0,
                   vertices: int = 32, drop_frames: int = 6, extra_every: int = 10) -> dict:
    """Write a KITTI-layout root with ``training/kins/instances.json`` of KINS format ``generation``
    ("2019": ``segmentation`` polygons + ``inmodal_seg`` RLE; "2020": ``a_segm`` / ``i_segm`` polygons).

    Every frame has ``per_image`` annotations (at least one car) and a label row per annotation; the
    last ``drop_frames`` frames are missing from the json (as KINS leaves 6 of 7,481 out); every
    ``extra_every``-th frame gets one more car row with no car annotation, whose box is exactly a
    pedestrian annotation's box (it must stay without a mask). Images and calibrations are links to one
    file. Returns the truth: {"rows", "with_mask", "no_frame", "low_iou", "annotations", "bytes"}."""
    rng = np.random.default_rng(seed)
    tr = root / "training"
    for d in ("image_2", "label_2", "calib", "kins"):
        (tr / d).mkdir(parents=True, exist_ok=True)
    src = root / "_src"
    src.mkdir(exist_ok=True)
    img = (np.add.outer(np.arange(IMAGE_H), np.arange(IMAGE_W)) % 251).astype(np.uint8)
    kitti.write_png(src / "image.png", np.stack([img] * 3, -1))
    kitti.write_calib(src / "calib.txt", kitti.Calib(P2, P2, P2, P2, np.eye(3), np.hstack([np.eye(3), np.zeros((3, 1))]),
                                                     np.hstack([np.eye(3), np.zeros((3, 1))])))
    fids = [f"{i:06d}" for i in range(n_images)]
    ids = rng.permutation(n_images) + 1000          # image ids are not frame numbers
    images, anns = [], []
    truth = {"rows": 0, "with_mask": 0, "no_frame": 0, "low_iou": 0, "no_category": 0}
    aid = 1
    for k, fid in enumerate(fids):
        (tr / "image_2" / f"{fid}.png").symlink_to(src / "image.png")
        (tr / "calib" / f"{fid}.txt").symlink_to(src / "calib.txt")
        in_json = k < n_images - drop_frames
        if in_json:
            images.append({"id": int(ids[k]), "file_name": f"{fid}.png", "height": IMAGE_H, "width": IMAGE_W})
        types = ["Car"] + [TYPES[i] for i in rng.integers(0, len(TYPES), per_image - 1)]
        # non-overlapping boxes: one per column slot of the image
        slot = IMAGE_W / (per_image + 1)
        rows = []
        for j, t in enumerate(types + (["Pedestrian*"] if k % extra_every == 0 else [])):
            w = rng.uniform(0.5, 0.95) * slot
            h = rng.uniform(40, 150)
            x1 = j * slot + rng.uniform(0, slot - w)
            y1 = rng.uniform(100, IMAGE_H - h)
            box = [x1, y1, x1 + w, y1 + h]
            if t == "Pedestrian*":              # annotation of a pedestrian, label row of a car: no mask
                t_ann, t_row = "Pedestrian", "Car"
            else:
                t_ann, t_row = t, t
            if in_json:
                a_poly = _polygon(box, vertices, rng)
                v_poly = _polygon([box[0], box[1], (box[0] + box[2]) / 2 + 5, box[3]], vertices, rng)
                a = {"id": aid, "image_id": int(ids[k]), "category_id": kins.KITTI_TO_KINS_ID[t_ann], "iscrowd": 0}
                abox = [round(box[0], 2), round(box[1], 2), round(w, 2), round(h, 2)]
                ibox = [abox[0], abox[1], round(w / 2 + 5, 2), abox[3]]
                if generation == "2020":
                    a.update({"a_segm": [a_poly], "i_segm": [v_poly], "a_bbox": abox, "i_bbox": ibox,
                              "a_area": round(w * h, 1), "i_area": round(w * h / 2, 1),
                              "oco_id": int(k), "ico_id": int(j)})
                else:
                    rle = kins._to_rle([v_poly], IMAGE_H, IMAGE_W)
                    a.update({"segmentation": [a_poly], "bbox": abox, "inmodal_seg": {
                        "size": [IMAGE_H, IMAGE_W], "counts": rle["counts"].decode()}, "inmodal_bbox": ibox,
                        "area": round(w * h, 1), "layer_order": int(j)})
                anns.append(a)
                aid += 1
            jit = rng.uniform(-0.8, 0.8, 4)
            z = rng.uniform(8, 45)
            rows.append((t_row, [b + d for b, d in zip(box, jit)], z))
            if t_row == "Car":
                truth["rows"] += 1
                if not in_json:
                    truth["no_frame"] += 1
                elif t == "Pedestrian*":
                    truth["low_iou"] += 1
                else:
                    truth["with_mask"] += 1
        # a 3D box roughly behind each 2D box: bottom centre under the box centre at depth z, height from the box
        f, cu, cv = P2[0, 0], P2[0, 2], P2[1, 2]
        bb = np.array([r[1] for r in rows]).reshape(-1, 4)
        zz = np.array([r[2] for r in rows])
        loc = np.stack([((bb[:, 0] + bb[:, 2]) / 2 - cu) * zz / f, (bb[:, 3] - cv) * zz / f, zz], 1)
        dims = np.stack([(bb[:, 3] - bb[:, 1]) * zz / f, np.full(len(rows), 1.6), (bb[:, 2] - bb[:, 0]) * zz / f], 1)
        L = kitti.Labels.from_arrays([r[0] for r in rows], [0.0] * len(rows), [0] * len(rows), [0.0] * len(rows),
                                     bb, dims, loc, [0.0] * len(rows))
        kitti.write_label(tr / "label_2" / f"{fid}.txt", L)
    cats = [{"id": i, "name": n, "supercategory": ""} for i, n in kins.KINS_CATEGORIES.items()]
    path = tr / "kins" / "instances.json"
    path.write_text(json.dumps({"images": images, "annotations": anns, "categories": cats}, separators=(",", ":")))
    (root / "ImageSets").mkdir(exist_ok=True)
    kitti.write_split(root / "ImageSets" / "train.txt", fids[0::2])
    kitti.write_split(root / "ImageSets" / "val.txt", fids[1::2])
    kitti.write_split(root / "ImageSets" / "all.txt", fids)
    truth.update(annotations=len(anns), bytes=path.stat().st_size)
    return truth


def _cfg(**kw) -> DatasetConfig:
    return DatasetConfig(kind="kitti", instance_format="kins", depth_dir="", **kw)


@pytest.mark.parametrize("generation", ["2019", "2020"])
def test_scale_counts_exact_and_parsed_once(tmp_path, generation, monkeypatch, kins_parses):
    truth = make_kins_root(tmp_path, n_images=90, generation=generation, vertices=12)
    kins.clear_cache()
    parsed = kins_parses
    ds = KittiDataset(tmp_path, "all", _cfg(), load_lidar=False)
    with pytest.warns(UserWarning, match=r"in frames the json does not list \(6 frames\)"):
        c = ds.check_masks()
    assert c["generation"] == f"kins{generation}"
    for k in ("rows", "with_mask", "no_frame", "low_iou", "no_category"):
        assert c[k] == truth[k], (k, c[k], truth[k])
    assert c["frames"] == 90 and c["frames_in_json"] == 84
    # the other splits and every frame read reuse the parsed file: json is never parsed again
    import neurocs.data.kins as K
    monkeypatch.setattr(K.json, "load", lambda *a, **k: pytest.fail("KINS json parsed a second time"))
    got = 0
    for split in ("train", "val"):
        d = KittiDataset(tmp_path, split, _cfg(), load_lidar=False)
        with pytest.warns(UserWarning):
            d.check_masks()
        for fid in d.frame_ids[:6]:
            f = d.frame(fid)
            for v in d.frame_instances(f):
                if v.visible.any():
                    got += 1
                    # the visible mask lies in the left half of its box (as generated), inside the window
                    x1, y1, x2, y2 = v.bbox
                    ys, xs = np.nonzero(v.visible)
                    assert xs.min() + v.window[0] >= x1 - 2 and xs.max() + v.window[0] <= (x1 + x2) / 2 + 7
    assert got > 20
    assert len(parsed) == 1


@pytest.mark.filterwarnings("ignore:.*have a KINS mask")
def test_scale_pedestrian_box_never_gives_a_car_mask(tmp_path):
    make_kins_root(tmp_path, n_images=12, drop_frames=0, extra_every=1, vertices=8)
    kins.clear_cache()
    ds = KittiDataset(tmp_path, "all", _cfg(), load_lidar=False)
    L = ds.labels("000000")
    f = ds.frame("000000")
    extra = len(L) - 1                          # the car row whose box is a pedestrian annotation's box
    assert L.type[extra] == "Car"
    assert not (f.instance_ids == extra + 1).any()
    ped = [r for r in range(len(L)) if L.type[r] == "Pedestrian"]
    assert all((f.instance_ids == r + 1).any() for r in ped)


def test_scale_wrong_frame_link_stops_with_the_file_named(tmp_path):
    make_kins_root(tmp_path, n_images=20, drop_frames=0, vertices=8)
    p = tmp_path / "training" / "kins" / "instances.json"
    d = json.loads(p.read_text())
    for im in d["images"]:                      # frames renumbered: the json now names other frames
        im["file_name"] = f"{int(im['file_name'][:6]) + 5000:06d}.png"
    p.write_text(json.dumps(d))
    kins.clear_cache()
    ds = KittiDataset(tmp_path, "all", _cfg(), load_lidar=False)
    with pytest.raises(kitti.KittiFormatError, match=r"instances.json: only 0 of \d+ Car rows .* images\[\]\.file_name"):
        ds.frame("000000")


def test_stage1_metrics_hold_the_mask_counts(tmp_path):
    """A tiny stage-1 run on a generated KINS root writes the train split's mask counts into its metrics."""
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import DataSource, StageContext
    from stage1_shape.driver import run
    make_kins_root(tmp_path / "k", n_images=16, drop_frames=2, vertices=8)
    kins.clear_cache()
    tiny = ["stage1.levels=[4, 8]", "stage1.num_bases=2", "stage1.hidden=16", "stage1.encoder_width=8",
            "stage1.crop_size=16", "stage1.ray_max_side=16", "stage1.n_samples=8", "stage1.rays_per_instance=16",
            "stage1.instances_per_batch=3", "stage1.prior_points=32", "stage1.steps=2", "stage1.log_every=1",
            "stage1.checkpoint_every=2", "stage1.preview_instances=1", "stage1.mesh_instances=1",
            "stage1.mesh_resolution=8", "stage1.mesh_threshold=0.5", "stage1.variant=M", "run.progress=false",
            "dataset.kind=kitti", "dataset.instance_format=kins", "dataset.depth_dir=''"]
    cfg = load_config(None, tiny)
    ds = KittiDataset(tmp_path / "k", "train", cfg.dataset)
    with pytest.warns(UserWarning, match="have a KINS mask"):
        want = dict(ds.check_masks())
    ctx = StageContext(cfg=cfg, section=cfg.stage1, data=DataSource(tmp_path / "k", tmp_path / "k" / "det", "t", False),
                       inputs={}, work_dir=tmp_path / "work", key="test", device="cpu", progress=False)
    with pytest.warns(UserWarning, match="have a KINS mask"):
        metrics = run(ctx)
    got = metrics["masks"]
    assert got["rows"] == want["rows"] > got["with_mask"] == want["with_mask"] > 0
    assert got["no_frame"] == want["no_frame"] > 0 and got["low_iou"] == want["low_iou"] > 0
    assert metrics["instances"] <= got["with_mask"]


def test_real_fixture_cars_get_masks_with_ids_not_frame_numbers(kitti_fixture, tmp_path):
    """The three real KITTI frames with a KINS-2020-format json whose image ids are not the frame numbers
    (5000 + frame) and whose masks are polygons of the projected 3D boxes: every real car gets its mask,
    inside its 2D box, and a pedestrian annotation with a car's exact box does not take the car row."""
    import cv2

    from neurocs import geometry as geo
    root = tmp_path / "k"
    (root / "ImageSets").mkdir(parents=True)
    (root / "training").mkdir()
    for d in ("image_2", "label_2", "calib"):
        (root / "training" / d).symlink_to(kitti_fixture / "training" / d)
    fids = sorted(p.stem for p in (kitti_fixture / "training" / "label_2").glob("*.txt"))
    kitti.write_split(root / "ImageSets" / "train.txt", fids)
    images, anns, cars = [], [], 0
    for fid in fids:
        L = kitti.read_label(root / "training" / "label_2" / f"{fid}.txt")
        C = kitti.read_calib(root / "training" / "calib" / f"{fid}.txt")
        iid = 5000 + int(fid)
        images.append({"id": iid, "file_name": f"{fid}.png", "height": IMAGE_H, "width": IMAGE_W})
        for r in np.flatnonzero(L.type != "DontCare"):
            uv, _ = geo.project_rect_to_image(geo.boxes_to_corners_cam(L.loc[r], L.dims[r], L.ry[r]).reshape(-1, 3), C.P2)
            uv = np.clip(uv, 0, [IMAGE_W, IMAGE_H])
            hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2)
            poly = [round(float(v), 2) for v in hull.ravel()]
            x1, y1 = hull.min(0)
            x2, y2 = hull.max(0)
            box = [float(x1), float(y1), float(x2 - x1), float(y2 - y1)]
            cat = kins.KITTI_TO_KINS_ID[L.type[r]]
            anns.append({"id": len(anns) + 1, "image_id": iid, "category_id": cat, "a_segm": [poly], "i_segm": [poly],
                         "a_bbox": box, "i_bbox": box, "oco_id": 0, "ico_id": 0})
            if L.type[r] == "Car":
                cars += 1
                anns.append({**anns[-1], "id": len(anns) + 1, "category_id": 2})   # a pedestrian on the car's box
    (root / "training" / "kins").mkdir()
    (root / "training" / "kins" / "instances.json").write_text(json.dumps(
        {"images": images, "annotations": anns, "categories": [{"id": k, "name": v} for k, v in kins.KINS_CATEGORIES.items()]}))
    kins.clear_cache()
    ds = KittiDataset(root, "train", _cfg(), load_lidar=False)
    c = ds.check_masks()
    assert c["rows"] == cars == 2 and c["with_mask"] == 2
    for fid, row in ds.instance_refs():
        f = ds.frame(fid)
        m = f.instance_ids == row + 1
        x1, y1, x2, y2 = f.labels.bbox[row]
        ys, xs = np.nonzero(m)
        assert m.sum() > 0.5 * (x2 - x1) * (y2 - y1)
        assert xs.min() >= x1 - 3 and xs.max() <= x2 + 3 and ys.min() >= y1 - 3 and ys.max() <= y2 + 3
