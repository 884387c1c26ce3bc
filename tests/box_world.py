"""A tiny analytic world of box-shaped cars (exactly symmetric under z -> -z), for the stage-3 tests and bench.

Everything is exact: a pixel's NOCS is the entry point of its ray into the car's NOCS cube (ray casting
with neurocs.geometry.ray_box_intersection_obj), so label files built from it are exact pseudo labels
and stage 3 can be tested without stage 2. Writes a KITTI layout (image_2, label_2, calib, ImageSets).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neurocs import geometry as geo
from neurocs.data import kitti
from neurocs.data.dataset import crop_pixel_centres, crop_window
from neurocs.data.labels_h5 import create_label_file, mark_complete


@dataclass
class BoxCar:
    dims: np.ndarray   # [3] h w l
    loc: np.ndarray    # [3] bottom centre
    ry: float
    colour: np.ndarray  # [3] base RGB in [0, 1]


def p2_for(width: int, height: int, f: float) -> np.ndarray:
    """KITTI-like camera 2: principal point off the image centre, b = (0.06, 0, 0.0027) m."""
    cx, cy = 0.49 * width, 0.46 * height
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    return np.concatenate([K, (K @ np.array([0.06, 0.0003, 0.0027]))[:, None]], 1)


def render_uv(uv: np.ndarray, P2: np.ndarray, cars: list[BoxCar]):
    """Cast the rays through image points uv [..., 2]. -> (nocs [..., 3] float32, ids [...] int32 (0 = none,
    k = car k-1), shade [...] float32 (face brightness))."""
    origin, dirs = geo.pixel_rays_cam(uv, P2)
    shp = uv.shape[:-1]
    best = np.full(shp, np.inf)
    nocs = np.zeros(shp + (3,))
    ids = np.zeros(shp, np.int32)
    for k, c in enumerate(cars):
        center = geo.bottom_center_to_center(c.loc, c.dims)
        lhw = geo.dims_hwl_to_lhw(c.dims)
        R = geo.yaw_to_rotation(c.ry)
        o = (R.T @ (origin - center)) / lhw                   # scaled object frame: the NOCS cube
        d = (dirs @ R) / lhw                                   # R^T d per ray
        tn, tf, hit = geo.ray_box_intersection_obj(o, d, 0.5)
        tn = np.where(hit, np.maximum(tn, 0.0), np.inf)
        closer = tn < best
        best = np.where(closer, tn, best)
        ids = np.where(closer, k + 1, ids)
        nocs = np.where(closer[..., None], np.clip(o + tn[..., None] * d, -0.5, 0.5), nocs)
    ax = np.abs(nocs).argmax(-1)
    shade = np.choose(ax, [0.7, 1.0, 0.85]).astype(np.float32)
    # a dark band at the front (asymmetric in x: the heading is visible) and wheels low on the sides
    shade = np.where((nocs[..., 0] > 0.3) & (nocs[..., 1] < 0.0), shade * 0.45, shade)
    shade = np.where((nocs[..., 1] > 0.3) & (np.abs(np.abs(nocs[..., 0]) - 0.3) < 0.1), 0.15, shade)
    return nocs.astype(np.float32), ids, shade


def render_image(P2, cars, width, height, rng):
    """-> (image [H, W, 3] uint8, nocs [H, W, 3], ids [H, W])."""
    uv = np.stack(np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)), -1)
    nocs, ids, shade = render_uv(uv, P2, cars)
    bg = 0.35 + 0.15 * rng.random((height // 8 + 1, width // 8 + 1, 1))
    bg = np.repeat(np.repeat(bg, 8, 0), 8, 1)[:height, :width]
    img = np.broadcast_to(bg, (height, width, 3)).copy()
    for k, c in enumerate(cars):
        m = ids == k + 1
        img[m] = c.colour[None] * shade[m][:, None]
    img = img + rng.normal(0, 0.01, img.shape)
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8), nocs, ids


def random_cars(rng, P2, width, height, n) -> list[BoxCar]:
    cars: list[BoxCar] = []
    tries = 0
    while len(cars) < n and tries < 200:
        tries += 1
        z = rng.uniform(6.0, 22.0)
        x = rng.uniform(-0.35, 0.35) * z
        dims = np.array([rng.uniform(1.4, 1.7), rng.uniform(1.55, 1.85), rng.uniform(3.6, 4.6)])
        loc = np.array([x, 1.65, z])
        if any(np.hypot(*(loc - c.loc)[[0, 2]]) < 5.5 for c in cars):
            continue
        corners = geo.boxes_to_corners_cam(loc, dims, 0.0)
        uv, _ = geo.project_rect_to_image(corners, P2)
        if uv[:, 0].min() < 2 or uv[:, 0].max() > width - 3 or uv[:, 1].min() < 2 or uv[:, 1].max() > height - 3:
            continue
        cars.append(BoxCar(dims, loc, float(rng.uniform(-np.pi, np.pi)), rng.uniform(0.3, 1.0, 3)))
    return cars


def write_world(root: Path, n_frames: int, cars_per_frame: int = 3, width: int = 320, height: int = 128,
                f: float = 220.0, seed: int = 0, val_frames: int = 0):
    """Write the KITTI layout; returns {fid: (cars, P2)}. Frames 0..n-1-val are train, the rest val."""
    rng = np.random.default_rng(seed)
    P2 = p2_for(width, height, f)
    tr = root / "training"
    world = {}
    ids_all = []
    calib = kitti.Calib(P0=P2, P1=P2, P2=P2, P3=P2, R0_rect=np.eye(3), Tr_velo_to_cam=np.hstack([np.eye(3), np.zeros((3, 1))]),
                        Tr_imu_to_velo=np.hstack([np.eye(3), np.zeros((3, 1))]))
    for n in range(n_frames):
        fid = f"{n:06d}"
        cars = random_cars(rng, P2, width, height, cars_per_frame)
        img, _, ids = render_image(P2, cars, width, height, rng)
        boxes = []
        keep = []
        for k, c in enumerate(cars):
            vv, uu = np.nonzero(ids == k + 1)
            if len(uu) < 30:
                continue
            keep.append(c)
            boxes.append([uu.min(), vv.min(), uu.max(), vv.max()])
        cars = keep
        kitti.write_png(tr / "image_2" / f"{fid}.png", img)
        (tr / "calib").mkdir(parents=True, exist_ok=True)
        kitti.write_calib(tr / "calib" / f"{fid}.txt", calib)
        L = kitti.Labels.from_arrays(
            type=np.array(["Car"] * len(cars)), truncated=np.zeros(len(cars)), occluded=np.zeros(len(cars), np.int64),
            alpha=np.array([geo.alpha_from_ry(c.ry, c.loc[0], c.loc[2]) for c in cars]).reshape(-1),
            bbox=np.array(boxes, np.float64).reshape(-1, 4), dims=np.array([c.dims for c in cars]).reshape(-1, 3),
            loc=np.array([c.loc for c in cars]).reshape(-1, 3), ry=np.array([c.ry for c in cars]))
        (tr / "label_2").mkdir(parents=True, exist_ok=True)
        kitti.write_label(tr / "label_2" / f"{fid}.txt", L)
        world[fid] = (cars, P2)
        ids_all.append(fid)
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    ntr = n_frames - val_frames
    kitti.write_split(root / "ImageSets" / "train.txt", ids_all[:ntr])
    kitti.write_split(root / "ImageSets" / "val.txt", ids_all[ntr:])
    return world


def write_label_h5(path: Path, root: Path, world: dict, fids, split: str, map_size: int = 64, enlarge: float = 1.1):
    """Exact label file: maps rendered analytically at the pixel centres of each instance's window."""
    items = []
    for fid in fids:
        cars, P2 = world[fid]
        L = kitti.read_label(root / "training" / "label_2" / f"{fid}.txt")
        img = kitti.read_image(root / "training" / "image_2" / f"{fid}.png")
        for r in range(len(L)):
            items.append((fid, r, L, cars, P2, img))
    f = create_label_file(path, len(items), map_size, split, "exact", "exact: analytic box world")
    from neurocs.data.dataset import crop_resize
    for i, (fid, r, L, cars, P2, img) in enumerate(items):
        win = crop_window(L.bbox[r], enlarge)
        nocs, ids, _ = render_uv(crop_pixel_centres(win, (map_size, map_size)), P2, cars)
        m = ids == r + 1
        f["frame_id"][i] = fid.encode()
        f["row"][i] = r
        f["window"][i] = win
        f["box"][i] = np.concatenate([L.dims[r], L.loc[r], [L.ry[r]]])
        f["bbox"][i] = L.bbox[r]
        f["truncated"][i] = 0
        f["occluded"][i] = 0
        f["difficulty"][i] = 0
        f["P2"][i] = P2
        f["nocs"][i] = np.where(m[..., None], nocs, 0).astype(np.float16)
        f["occupancy"][i] = m.astype(np.float16)
        f["mask"][i] = m.astype(np.uint8)
        f["rgb"][i] = crop_resize(img, win, (map_size, map_size))
        f["done"][i] = True
    mark_complete(f)
    f.close()
    return len(items)


def write_exact_label_h5_from_world(path: Path, root: Path, split: str, dataset_cfg=None, map_size: int = 64,
                                    enlarge: float = 1.1, progress: bool = False) -> int:
    """Label file of a generated synthetic world (neurocs.synth) from its *exact* NOCS / visible masks:
    per instance, KittiDataset.frame_instances gives the native-resolution exact maps over the window,
    resized (nearest) to map_size x map_size. Stands in for stage 2 when testing stage 3."""
    from tqdm import tqdm
    from neurocs.data.dataset import KittiDataset, crop_resize
    ds = KittiDataset(root, split, dataset_cfg, load_lidar=False, load_depth=False, synthetic=True)
    views = []
    for fid in tqdm(ds.frame_ids, desc=f"exact labels {split}", disable=not progress):
        fr = ds.frame(fid)
        for v in ds.frame_instances(fr, enlarge):
            views.append(v)
    f = create_label_file(path, len(views), map_size, split, "exact", "exact: synthetic world")
    S = (map_size, map_size)
    for i, v in enumerate(views):
        x0, y0, x1, y1 = v.window
        full = (0, 0, x1 - x0, y1 - y0)
        m = crop_resize(v.exact_mask.astype(np.uint8), full, S, nearest=True).astype(bool)
        nocs = crop_resize(v.exact_nocs, full, S, nearest=True)
        f["frame_id"][i] = v.frame_id.encode()
        f["row"][i] = v.row
        f["window"][i] = v.window
        f["box"][i] = np.concatenate([v.dims, v.loc, [v.ry]])
        f["bbox"][i] = v.bbox
        f["truncated"][i] = v.truncated
        f["occluded"][i] = v.occluded
        f["difficulty"][i] = v.difficulty
        f["P2"][i] = v.P2
        f["nocs"][i] = np.where(m[..., None], nocs, 0).astype(np.float16)
        f["occupancy"][i] = m.astype(np.float16)
        f["mask"][i] = m.astype(np.uint8)
        f["rgb"][i] = crop_resize(v.image, full, S)
        f["done"][i] = True
    mark_complete(f)
    f.close()
    return len(views)
