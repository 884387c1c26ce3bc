import json
import warnings

import numpy as np
import pytest

from neurocs import geometry as g
from neurocs.data import kins, kitti
from neurocs.data.dataset import KittiDataset, crop_pixel_centres, crop_resize, crop_window, kitti_difficulty

LINE = "Car 0.00 0 -1.67 657.39 190.13 700.07 223.39 1.41 1.58 4.36 3.18 2.27 34.38 -1.58"


def test_label_round_trip(tmp_path):
    p = tmp_path / "l.txt"
    p.write_text(LINE + "\nDontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10\n")
    L = kitti.read_label(p)
    assert len(L) == 2 and L.type[0] == "Car" and np.allclose(L.dims[0], [1.41, 1.58, 4.36]) and L.occluded[1] == -1
    kitti.write_label(tmp_path / "r.txt", L, with_score=True)
    R = kitti.read_label(tmp_path / "r.txt", result=True)
    assert np.allclose(R.loc, L.loc) and (R.score == 1).all()
    assert (tmp_path / "r.txt").read_text().split("\n")[0].count(" ") == 15  # 16 fields, one space between
    kitti.write_label(tmp_path / "e.txt", kitti.Labels(), with_score=True)
    assert (tmp_path / "e.txt").read_text() == "" and len(kitti.read_label(tmp_path / "e.txt", result=True)) == 0


@pytest.mark.parametrize("text,match", [
    (" ".join(LINE.split()[:14]), r"l.txt:1: expected 15 fields, got 14"),
    (LINE.replace("34.38", "3x.38"), r"l.txt:1: field 14 \(z\) is not a number"),
    ("\n" + LINE.replace("1.41", "nan"), r"l.txt:2: field 9 \(h\) is not finite"),
])
def test_label_errors_name_file_line_field(tmp_path, text, match):
    p = tmp_path / "l.txt"
    p.write_text(text + "\n")
    with pytest.raises(kitti.KittiFormatError, match=match):
        kitti.read_label(p)


def test_calib_round_trip_and_missing_matrix(tmp_path, kitti_fixture):
    c = kitti.read_calib(kitti_fixture / "training" / "calib" / "000000.txt")
    kitti.write_calib(tmp_path / "c.txt", c)
    c2 = kitti.read_calib(tmp_path / "c.txt")
    for k in ("P2", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        assert np.allclose(getattr(c, k), getattr(c2, k))
    text = "\n".join(l for l in (tmp_path / "c.txt").read_text().splitlines() if not l.startswith("R0_rect"))
    (tmp_path / "bad.txt").write_text(text)
    with pytest.raises(kitti.KittiFormatError, match=r"bad.txt: calibration is missing R0_rect"):
        kitti.read_calib(tmp_path / "bad.txt")


def test_velodyne_nan_dropped_with_warning(tmp_path):
    pts = np.arange(40, dtype=np.float32).reshape(10, 4)
    pts[3, 1] = np.nan
    pts[7, 0] = np.inf
    kitti.write_velodyne(tmp_path / "v.bin", pts)
    with pytest.warns(UserWarning, match=r"dropped 2 non-finite Lidar points of 10"):
        out = kitti.read_velodyne(tmp_path / "v.bin")
    assert out.shape == (8, 4)
    (tmp_path / "odd.bin").write_bytes(b"\0" * 10)
    with pytest.raises(kitti.KittiFormatError, match="multiple of 16"):
        kitti.read_velodyne(tmp_path / "odd.bin")


def test_truncated_png_is_named(tmp_path, kitti_fixture):
    data = (kitti_fixture / "training" / "image_2" / "000000.png").read_bytes()
    (tmp_path / "t.png").write_bytes(data[:2000])
    with pytest.raises(kitti.KittiFormatError, match=r"t.png: cannot decode image"):
        kitti.read_image(tmp_path / "t.png")


def test_depth_png_and_penet_crop(tmp_path):
    d = np.zeros((352, 1216), np.float32)
    d[10, 20] = 12.5
    kitti.write_depth_png(tmp_path / "d.png", d)
    full = kitti.read_depth_png(tmp_path / "d.png", (375, 1242))
    assert full.shape == (375, 1242) and full[375 - 352 + 10, 13 + 20] == 12.5 and full.sum() == 12.5
    with pytest.raises(kitti.KittiFormatError, match="does not match"):
        kitti.read_depth_png(tmp_path / "d.png", (300, 1000))


def test_rle_and_polygon_masks_and_kins_matching(tmp_path):
    H, W = 20, 30
    m = np.zeros((H, W), bool)
    m[3:9, 5:12] = True
    rle = kins.rle_encode(m)
    assert (kins.rle_decode(rle, H, W) == m).all()
    # compressed string form (pycocotools): counts [0, 4, 596] on a 20 x 30 image is "04db0"
    four = kins.rle_decode({"size": [H, W], "counts": "04db0"}, H, W)
    assert four[0:4, 0].all() and four.sum() == 4
    # polygons in pixel-edge coordinates: the 7 x 6 rectangle [5, 12] x [3, 9] covers exactly m's pixels
    # (pycocotools: a pixel is inside when its centre is; the old cv2.fillPoly of rounded vertices took 8 x 7)
    poly = kins.decode_segmentation([[5, 3, 12, 3, 12, 9, 5, 9]], H, W)
    assert (poly == m).all()
    labels = kitti.Labels.from_arrays(["Car", "Car"], [0, 0], [0, 1], [0, 0], [[20, 0, 29, 10], [5, 3, 12, 9]],
                                      [[1, 1, 1]] * 2, [[0, 0, 10]] * 2, [0, 0])
    m2 = np.zeros((H, W), bool)
    m2[0:10, 20:29] = True
    kins.write_kins_json(tmp_path / "k.json", [{"image_id": 7, "file_name": "000007.png", "height": H, "width": W,
                                                  "masks": [(1, [5, 3, 12, 9], m, m, 2), (0, [20, 0, 29, 10], m2, m2, 1)]}])
    vis, amo, layer = kins.read_kins_masks(tmp_path / "k.json", 7, labels, (H, W))
    assert (vis[1] == m).all() and (vis[0] == m2).all() and list(layer) == [1, 2]


def test_difficulty_rules():
    # heights 45/30/30/20 px, occlusion 0/1/2/0, truncation 0/0.2/0.4/0
    assert list(kitti_difficulty([45, 30, 30, 20], [0, 1, 2, 0], [0, 0.2, 0.4, 0])) == [0, 1, 2, -1]
    assert kitti_difficulty(40, 0, 0.15) == 0 and kitti_difficulty(39.9, 0, 0) == 1


def test_crop_resize_pixel_centres():
    img = np.arange(100, dtype=np.float32).reshape(10, 10)      # value = 10 v + u
    win = (2, 3, 6, 7)
    out = crop_resize(img, win, (4, 4))
    uv = crop_pixel_centres(win, (4, 4))
    assert np.allclose(out, 10 * uv[..., 1] + uv[..., 0], atol=0.35)  # cv2 samples on a 1/32 px lattice
    x0, y0, x1, y1 = crop_window([10, 20, 30, 60], 1.5)
    assert (x0, y0, x1, y1) == (5, 10, 35, 70)


# ------------------------------------------------------------------ the real KITTI frames

def _frames(kitti_fixture):
    tr = kitti_fixture / "training"
    ids = sorted(p.stem for p in (tr / "label_2").glob("*.txt"))
    return tr, ids


def test_fixture_projected_corners_reproduce_2d_boxes(kitti_fixture):
    tr, ids = _frames(kitti_fixture)
    worst = []
    for fid in ids:
        L = kitti.read_label(tr / "label_2" / f"{fid}.txt")
        C = kitti.read_calib(tr / "calib" / f"{fid}.txt")
        H, W = kitti.read_image(tr / "image_2" / f"{fid}.png").shape[:2]
        for i in np.flatnonzero(L.type == "Car"):
            box = g.box2d_from_corners(g.boxes_to_corners_cam(L.loc[i], L.dims[i], L.ry[i]), C.P2, (W, H))
            worst.append(np.abs(box - L.bbox[i]).max())
    print(f"\n[fixture] cars: {len(worst)}, largest 2D box error of projected corners: {max(worst):.2f} px")
    assert len(worst) >= 2 and max(worst) < 3.0


def test_fixture_lidar_inside_car_boxes(kitti_fixture):
    tr, ids = _frames(kitti_fixture)
    counts = []
    for fid in ids:
        vp = tr / "velodyne" / f"{fid}.bin"
        if not vp.exists():
            continue
        L = kitti.read_label(tr / "label_2" / f"{fid}.txt")
        C = kitti.read_calib(tr / "calib" / f"{fid}.txt")
        rect = g.velo_to_rect(kitti.read_velodyne(vp), C.R0_rect, C.Tr_velo_to_cam)
        for i in np.flatnonzero(L.type == "Car"):
            c = g.bottom_center_to_center(L.loc[i], L.dims[i])
            o = g.obj_to_nocs(g.cam_to_obj(rect, c, L.ry[i]), L.dims[i])
            inside = int((np.abs(o).max(1) <= 0.5).sum())
            # the same box shifted 3 box lengths sideways holds (almost) nothing: the transform is right
            o2 = g.obj_to_nocs(g.cam_to_obj(rect, c + [3 * L.dims[i, 2], 0, 0], L.ry[i]), L.dims[i])
            counts.append((fid, int(i), inside, int((np.abs(o2).max(1) <= 0.5).sum()), float(L.loc[i, 2])))
    print("\n[fixture] Lidar points inside car boxes (frame, row, inside, shifted box, z):", counts)
    assert counts and all(c[2] >= 5 for c in counts if c[4] < 40)
    assert all(c[2] > c[3] for c in counts)


def test_fixture_alpha_consistent(kitti_fixture):
    tr, ids = _frames(kitti_fixture)
    errs = []
    for fid in ids:
        L = kitti.read_label(tr / "label_2" / f"{fid}.txt")
        m = L.type != "DontCare"
        errs.extend(np.abs(g.wrap_angle(g.alpha_from_ry(L.ry[m], L.loc[m, 0], L.loc[m, 2]) - L.alpha[m])))
    print(f"\n[fixture] largest |alpha - (ry - atan2(x, z))|: {max(errs):.4f} rad")
    assert max(errs) <= 0.0125  # two-decimal rounding of alpha, ry, x and z


def test_fixture_dataset_frames_and_instances(kitti_fixture, tmp_path):
    # the fixture has no ImageSets: make a split in a copy-free way via a temporary root of symlinks
    root = tmp_path / "k"
    (root / "ImageSets").mkdir(parents=True)
    (root / "training").symlink_to(kitti_fixture / "training")
    _, ids = _frames(kitti_fixture)
    kitti.write_split(root / "ImageSets" / "train.txt", ids)
    ds = KittiDataset(root, "train")
    refs = ds.instance_refs()
    assert len(refs) >= 2
    f = ds.frame(refs[0][0])
    views = ds.frame_instances(f)
    v = views[0]
    assert v.image.shape[:2] == v.occupancy.shape and v.visible.sum() == 0  # no instance masks in the fixture
    assert len(v.lidar_nocs) > 0 and np.abs(v.lidar_nocs).max() <= 0.52
    # Lidar points inside the box project into (about) its 2D box
    u, vv = v.lidar_uv[:, 0], v.lidar_uv[:, 1]
    assert (u >= v.bbox[0] - 3).all() and (u <= v.bbox[2] + 3).all() and (vv >= v.bbox[1] - 3).all()


def test_resample_map_matches_direct_crop():
    from neurocs.data.dataset import resample_map
    yy, xx = np.mgrid[0:100, 0:120].astype(np.float32)
    img = np.stack([xx, yy], -1)                                 # value = image coordinates
    map_win = (20, 10, 84, 74)
    label_map = crop_resize(img, map_win, (32, 48))             # label map over map_win, stretched
    target = (30, 20, 62, 52)                                   # a jittered crop inside map_win
    direct = crop_resize(img, target, (16, 16))
    via_map = resample_map(label_map, map_win, target, (16, 16))
    # cv2.warpAffine quantizes sample positions to 1/32 px, so both paths agree to ~0.03 px
    assert np.abs(direct - via_map).max() < 0.05
