"""The KITTI dataset layer: frames and per-instance views, for real KITTI and the synthetic world alike.

An *instance* is a label row whose type is in ``DatasetConfig.classes`` (Car by default). Its view holds
the crop window (the 2D box enlarged, integer pixels, possibly extending beyond the image), and over that
window: the image, the visible mask, the three-valued occupancy target of docs/DESIGN.md §1, the depth
completion back-projected to NOCS, the Lidar points inside the box in NOCS, and on the synthetic world
the exact NOCS.

Occupancy target (int8): 1 = foreground (this instance's visible mask); -1 = unknown: pixels outside the
image, pixels of another labelled object that is closer to the camera (object-level order by the
distance of the box centres; the instance masks only say who is visible, not who is in front), and
pixels inside DontCare boxes; 0 = background otherwise.

KITTI difficulty (devkit rules): Easy/Moderate/Hard need 2D height >= 40/25/25 px, occlusion <= 0/1/2
and truncation <= 0.15/0.30/0.50; the easiest level met is returned (0, 1, 2; -1 = none).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from neurocs import geometry as geo
from neurocs.data import kins, kitti
from neurocs.configs.run import DatasetConfig

from neurocs.data.difficulty import MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT  # noqa: E402  (the one home)
NOCS_MARGIN = 0.02  # a 3D point is "inside the box" if its NOCS is within 0.5 + this margin
MIN_MASK_FRACTION = 0.5  # instance_format kins: fewer instance rows with a mask than this is an error


def kitti_difficulty(height_px, occluded, truncated) -> np.ndarray:
    """Easiest KITTI difficulty met: 0 easy, 1 moderate, 2 hard, -1 none. Inputs broadcast."""
    h = np.asarray(height_px, np.float64)
    o = np.asarray(occluded)
    t = np.asarray(truncated, np.float64)
    out = np.full(np.broadcast(h, o, t).shape, -1, np.int64)
    for d in (2, 1, 0):
        ok = (h >= MIN_HEIGHT[d]) & (o <= MAX_OCCLUSION[d]) & (o >= 0) & (t <= MAX_TRUNCATION[d])
        out = np.where(ok, d, out)
    return out


def crop_window(bbox, enlarge: float = 1.0, shift=(0.0, 0.0), log_scale: float = 0.0, square: bool = False):
    """Integer crop window (x0, y0, x1, y1), x1/y1 exclusive, from a 2D box [x1, y1, x2, y2].

    The box is enlarged by ``enlarge * exp(log_scale)`` about its centre, shifted by ``shift`` times its
    size; ``square`` makes the window square on its longer side. Windows may extend beyond the image."""
    x1, y1, x2, y2 = [float(v) for v in bbox]
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    w, h = max(x2 - x1, 1.0), max(y2 - y1, 1.0)
    cx += shift[0] * w
    cy += shift[1] * h
    f = enlarge * float(np.exp(log_scale))
    w, h = w * f, h * f
    if square:
        w = h = max(w, h)
    x0, y0 = int(np.floor(cx - w / 2)), int(np.floor(cy - h / 2))
    return x0, y0, max(x0 + 1, int(np.ceil(cx + w / 2))), max(y0 + 1, int(np.ceil(cy + h / 2)))


def crop_array(arr: np.ndarray, window, fill=0) -> np.ndarray:
    """Cut window (x0, y0, x1, y1) from arr [H, W, ...] at native resolution, padding with fill outside."""
    x0, y0, x1, y1 = window
    H, W = arr.shape[:2]
    out = np.full((y1 - y0, x1 - x0) + arr.shape[2:], fill, dtype=arr.dtype)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = arr[sy0:sy1, sx0:sx1]
    return out


def crop_resize(arr: np.ndarray, window, size: tuple[int, int], nearest: bool = False, fill=0) -> np.ndarray:
    """Resample window (x0, y0, x1, y1; may leave the image) of arr [H, W, (C)] to size (h, w).

    Pixel centres map linearly: output pixel (i, j) samples image point
    ``x = x0 + (j + 0.5) * (x1 - x0) / w - 0.5`` (and likewise y) — the same transform for images, masks
    and label maps (see :func:`crop_pixel_centres`)."""
    h, w = size
    x0, y0, x1, y1 = [float(v) for v in window]
    sx, sy = (x1 - x0) / w, (y1 - y0) / h
    M = np.array([[sx, 0, x0 + 0.5 * sx - 0.5], [0, sy, y0 + 0.5 * sy - 0.5]], np.float64)
    a = np.ascontiguousarray(arr)
    squeeze = False
    if a.dtype == bool:
        a = a.astype(np.uint8)
    if a.ndim == 3 and a.shape[2] > 4:
        raise ValueError(f"crop_resize: at most 4 channels, got {a.shape}")
    flags = (cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR) | cv2.WARP_INVERSE_MAP
    if a.dtype == np.int8:
        a = a.astype(np.int16)
        squeeze = True
    out = cv2.warpAffine(a, M, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=fill if np.isscalar(fill) else tuple(fill))
    if arr.dtype == bool:
        return out.astype(bool)
    if squeeze:
        return out.astype(np.int8)
    return out


def resample_map(arr: np.ndarray, map_window, target_window, size: tuple[int, int], nearest: bool = False,
                 fill=0) -> np.ndarray:
    """Resample a map that covers ``map_window`` of the image (stretched to arr's h x w, as written by
    :func:`crop_resize`) onto ``target_window`` at ``size`` (h, w) — the same transform as cropping the
    image itself with ``crop_resize(image, target_window, size)``. Used for label maps from HDF5."""
    mh, mw = arr.shape[:2]
    mx0, my0, mx1, my1 = [float(v) for v in map_window]
    sx, sy = mw / (mx1 - mx0), mh / (my1 - my0)
    # windows are in pixel-edge coordinates (pixel k spans [k, k + 1]); image edge U -> map edge (U - mx0) * sx
    tx0, ty0, tx1, ty1 = [float(v) for v in target_window]
    a = (tx0 - mx0) * sx
    b = (ty0 - my0) * sy
    w_ = (tx1 - tx0) * sx
    h_ = (ty1 - ty0) * sy
    return crop_resize(arr, (a, b, a + w_, b + h_), size, nearest=nearest, fill=fill)


def crop_pixel_centres(window, size: tuple[int, int]) -> np.ndarray:
    """Image coordinates (u, v) of the output pixel centres of :func:`crop_resize`. -> [h, w, 2].

    Pixel (i, j) of the image has its centre at (u, v) = (j, i) here (KITTI/OpenCV convention)."""
    h, w = size
    x0, y0, x1, y1 = [float(v) for v in window]
    u = x0 + (np.arange(w) + 0.5) * (x1 - x0) / w - 0.5
    v = y0 + (np.arange(h) + 0.5) * (y1 - y0) / h - 0.5
    return np.stack(np.meshgrid(u, v), -1)


@dataclass
class Frame:
    frame_id: str
    image: np.ndarray                 # [H, W, 3] uint8 RGB
    calib: kitti.Calib
    labels: kitti.Labels
    instance_ids: np.ndarray | None   # [H, W] int32: 0 background, k = label row k + 1 (visible pixels)
    depth: np.ndarray | None          # [H, W] float32 metres from depth completion, 0 = invalid
    lidar_rect: np.ndarray | None     # [N, 3] Lidar points in the camera frame (z > 0)
    exact: object | None              # synthetic world only: neurocs.data.exact.ExactFrame

    @property
    def shape(self) -> tuple[int, int]:
        return self.image.shape[0], self.image.shape[1]


@dataclass
class InstanceView:
    """One labelled instance, cropped at native resolution over ``window``."""
    frame_id: str
    row: int                          # label row (instance id = row + 1)
    dims: np.ndarray                  # [3] h w l
    loc: np.ndarray                   # [3] bottom centre, camera frame
    ry: float
    center: np.ndarray                # [3] box centre, camera frame
    bbox: np.ndarray                  # [4] label 2D box x1 y1 x2 y2
    truncated: float
    occluded: int
    difficulty: int                   # 0 easy, 1 moderate, 2 hard, -1 none
    window: tuple[int, int, int, int]  # x0 y0 x1 y1 (exclusive), may extend beyond the image
    P2: np.ndarray                    # [3, 4]
    image: np.ndarray                 # [h, w, 3] uint8 (0 outside the image)
    visible: np.ndarray               # [h, w] bool: this instance's visible pixels
    occupancy: np.ndarray             # [h, w] int8: 1 fg, 0 bg, -1 unknown
    depth_nocs: np.ndarray            # [h, w, 3] float32 NOCS from the depth completion (valid where depth_valid)
    depth_valid: np.ndarray           # [h, w] bool: foreground pixel whose completion point lies inside the box
    lidar_nocs: np.ndarray            # [M, 3] float32 NOCS of Lidar points inside the box
    lidar_uv: np.ndarray              # [M, 2] float32 their image coordinates (u, v)
    exact_nocs: np.ndarray | None     # [h, w, 3] float32 exact NOCS (synthetic world)
    exact_mask: np.ndarray | None     # [h, w] bool exact visible mask (synthetic world)

    @property
    def height_px(self) -> float:
        return float(self.bbox[3] - self.bbox[1])

    @property
    def size_lhw(self) -> np.ndarray:
        return geo.dims_hwl_to_lhw(self.dims)


class KittiDataset:
    """Frames of one split of a KITTI-layout root (real or synthetic)."""

    def __init__(self, root: str | Path, split: str, cfg: DatasetConfig | None = None, *,
                 load_lidar: bool = True, load_depth: bool = True, synthetic: bool | None = None):
        self.root = Path(root)
        self.cfg = cfg or DatasetConfig()
        self.split = split
        self.train_dir = self.root / "training"
        ids = kitti.read_split(self.root / "ImageSets" / f"{split}.txt")
        if self.cfg.max_frames > 0:
            ids = ids[: self.cfg.max_frames]
        self.frame_ids = ids
        self.load_lidar = load_lidar
        self.load_depth = load_depth and bool(self.cfg.depth_dir)
        self.synthetic = (self.root / "exact").is_dir() if synthetic is None else synthetic
        self._image_shape: tuple[int, int] | None = None
        self.classes = tuple(self.cfg.classes)
        self._mask_counts: dict | None = None
        self._masks_checked = False

    def __len__(self) -> int:
        return len(self.frame_ids)

    # ------------------------------------------------------------------ frames
    def labels(self, fid: str) -> kitti.Labels:
        return kitti.read_label(self.train_dir / "label_2" / f"{fid}.txt")

    @cached_property
    def _kins(self):
        return self.train_dir / self.cfg.kins_json

    def kins_index(self):
        """The split's KINS json as a :class:`neurocs.data.kins.KinsIndex` (parsed once per process)."""
        return kins.load_kins(self._kins)

    def mask_counts(self) -> dict | None:
        """How many instance rows (``classes``) of the split have a KINS mask, and why the others have none.

        Reads the label files and the (cached) json only, decodes nothing; computed once per dataset.
        Keys: ``rows``, ``with_mask``, ``no_frame`` (the json does not list the frame), ``no_category``
        (the frame has no annotation of the row's category), ``low_iou`` (none with box IoU >= 0.5),
        ``frames``, ``frames_in_json``, ``json``, ``generation``. None for ``instance_format: png``."""
        if self.cfg.instance_format != "kins":
            return None
        if self._mask_counts is None:
            idx = self.kins_index()
            c = {"json": str(self._kins), "generation": idx.generation, "frames": len(self.frame_ids),
                 "frames_in_json": 0, "rows": 0, "with_mask": 0, "no_frame": 0, "no_category": 0, "low_iou": 0}
            examples: dict[str, list[str]] = {}
            for fid in self.frame_ids:
                L = self.labels(fid)
                c["frames_in_json"] += idx.annotations(fid) is not None
                rows = self.instance_rows(L)
                if not len(rows):
                    continue
                m = kins.match_frame(idx, fid, L.type[rows], L.bbox[rows], kins.MIN_IOU)
                c["rows"] += len(rows)
                for r, why in zip(rows, m.reason):
                    key = why or "with_mask"
                    c[key] = c.get(key, 0) + 1
                    if why:
                        examples.setdefault(why, []).append(f"{fid}/{r}")
            c["examples"] = {k: v[:5] for k, v in examples.items()}
            self._mask_counts = c
        return self._mask_counts

    def check_masks(self) -> dict | None:
        """:meth:`mask_counts`, raising :class:`~neurocs.data.kitti.KittiFormatError` when fewer than
        ``MIN_MASK_FRACTION`` of the split's instance rows have a mask (a wrong file or frame link would
        otherwise train on empty masks); a warning names the count when some rows have none."""
        c = self.mask_counts()
        if c is None or c["rows"] == 0:
            return c
        missing = c["rows"] - c["with_mask"]
        what = (f"{c['with_mask']} of {c['rows']} {'/'.join(self.classes)} rows of split {self.split} "
                f"({len(self.frame_ids)} frames, {self.root}) have a KINS mask; without one: {c['no_frame']} in "
                f"frames the json does not list ({c['frames'] - c['frames_in_json']} frames), {c['no_category']} in "
                f"frames without an annotation of their category, {c['low_iou']} with no annotation box at IoU >= "
                f"{kins.MIN_IOU} (e.g. {c['examples']})")
        if c["with_mask"] < MIN_MASK_FRACTION * c["rows"]:
            raise kitti.KittiFormatError(
                f"{self._kins}: only {what}. Check that dataset.kins_json is the KINS file of KITTI's training "
                f"images (update_train_2020.json or instances_train.json), that its images[].file_name hold the "
                f"frame numbers (000123.png) and images[].id the annotations' image_id, that its categories name "
                f"'car' (KINS id 4), and that label_2 is KITTI's")
        if missing:
            warnings.warn(f"{self._kins}: {what}")
        return c

    def _instance_ids(self, fid: str, labels: kitti.Labels, shape) -> np.ndarray | None:
        if self.cfg.instance_format == "png":
            p = self.train_dir / self.cfg.instance_dir / f"{fid}.png"
            if not p.exists():
                return None
            ids = kitti.read_instance_png(p)
            if ids.shape != tuple(shape):
                raise kitti.KittiFormatError(f"{p}: instance map {ids.shape} does not match the image {tuple(shape)}")
            if ids.max(initial=0) > len(labels):
                raise kitti.KittiFormatError(f"{p}: instance id {ids.max()} but the label file has {len(labels)} rows")
            return ids
        if not self._masks_checked:
            self.check_masks()
            self._masks_checked = True
        idx = self.kins_index()
        m = kins.match_frame(idx, fid, labels.type, labels.bbox, kins.MIN_IOU)  # same matching as mask_counts
        ids = np.zeros(shape, np.int32)
        # every labelled object with a mask (all categories: closer objects make pixels unknown); paint far to
        # near (larger layer first) so that the nearest layer wins where visible masks overlap
        matched = [(a.layer, r, a) for r, a in enumerate(m.ann) if a is not None]
        for _, r, a in sorted(matched, key=lambda t: (-t[0], t[1])):
            ids[idx.decode(a.visible, shape)] = r + 1
        return ids

    def frame(self, fid: str) -> Frame:
        img_path = self.train_dir / self.cfg.image_dir / f"{fid}.png"
        calib_path = self.train_dir / "calib" / f"{fid}.txt"
        if not img_path.exists():
            raise kitti.KittiFormatError(f"frame {fid}: image {img_path} not found")
        if not calib_path.exists():
            raise kitti.KittiFormatError(f"frame {fid}: calibration {calib_path} not found")
        image = kitti.read_image(img_path)
        if self._image_shape is None:
            self._image_shape = image.shape[:2]
        elif image.shape[:2] != self._image_shape:
            warnings.warn(f"{img_path}: image size {image.shape[1]}x{image.shape[0]} differs from the split's "
                          f"{self._image_shape[1]}x{self._image_shape[0]} (not resized)")
        calib = kitti.read_calib(calib_path)
        labels = self.labels(fid)
        inst = self._instance_ids(fid, labels, image.shape[:2])
        depth = None
        if self.load_depth:
            dp = self.train_dir / self.cfg.depth_dir / f"{fid}.png"
            if dp.exists():
                depth = kitti.read_depth_png(dp, image.shape[:2])
        lidar = None
        if self.load_lidar:
            vp = self.train_dir / "velodyne" / f"{fid}.bin"
            if vp.exists():
                pts = kitti.read_velodyne(vp)
                rect = geo.velo_to_rect(pts[:, :3], calib.R0_rect, calib.Tr_velo_to_cam)
                lidar = rect[rect[:, 2] > 0.1]
        exact = None
        if self.synthetic:
            from neurocs.data.exact import read_exact
            exact = read_exact(self.root, fid)
        return Frame(fid, image, calib, labels, inst, depth, lidar, exact)

    def instance_rows(self, labels: kitti.Labels) -> np.ndarray:
        """Rows of the category with a valid 3D box."""
        ok = np.isin(labels.type, self.classes) & (labels.dims.min(1) > 0) & (labels.loc[:, 2] > 0.5)
        return np.flatnonzero(ok)

    def instance_refs(self) -> list[tuple[str, int]]:
        """(frame id, label row) of every instance of the split (reads only label files)."""
        out = []
        for fid in self.frame_ids:
            out.extend((fid, int(r)) for r in self.instance_rows(self.labels(fid)))
        return out

    # --------------------------------------------------------------- instances
    def frame_instances(self, frame: Frame, enlarge: float = 1.1, rows=None) -> list[InstanceView]:
        """Views of the frame's instances (all of the category, or the given rows)."""
        rows = self.instance_rows(frame.labels) if rows is None else rows
        return [instance_view(frame, int(r), enlarge) for r in rows]


def instance_view(frame: Frame, row: int, enlarge: float = 1.1, window=None) -> InstanceView:
    """The view of label row ``row`` of ``frame`` over ``window`` (default: its 2D box enlarged)."""
    L = frame.labels
    H, W = frame.shape
    dims, loc, ry = L.dims[row], L.loc[row], float(L.ry[row])
    center = geo.bottom_center_to_center(loc, dims)
    win = window or crop_window(L.bbox[row], enlarge)
    x0, y0, x1, y1 = win
    image = crop_array(frame.image, win)
    inside_img = crop_array(np.ones((H, W), bool), win, fill=False)
    if frame.instance_ids is not None:
        ids = crop_array(frame.instance_ids, win, fill=0)
    else:
        ids = np.zeros((y1 - y0, x1 - x0), np.int32)
    visible = ids == row + 1
    occ = np.zeros(visible.shape, np.int8)
    dist = np.linalg.norm(geo.bottom_center_to_center(L.loc, L.dims), axis=1)
    in_front = np.flatnonzero((dist < dist[row]) & (np.arange(len(L)) != row) & (L.type != "DontCare"))
    occ[np.isin(ids, in_front + 1)] = -1
    for r in np.flatnonzero(L.type == "DontCare"):
        bx = np.round(L.bbox[r]).astype(int) - np.array([x0, y0, x0, y0])
        occ[max(bx[1], 0):max(bx[3] + 1, 0), max(bx[0], 0):max(bx[2] + 1, 0)] = -1
    occ[~inside_img] = -1
    occ[visible] = 1

    hw = visible.shape
    depth_nocs = np.zeros(hw + (3,), np.float32)
    depth_valid = np.zeros(hw, bool)
    if frame.depth is not None:
        d = crop_array(frame.depth, win, fill=0.0)
        m = visible & (d > 0)
        if m.any():
            vv, uu = np.nonzero(m)
            uv = np.stack([uu + x0, vv + y0], -1).astype(np.float64)
            K, b = geo.split_p2(frame.calib.P2)
            n = geo.image_to_normalized(uv, K)
            z = d[m].astype(np.float64)  # completion depth = camera-2 z (KITTI depth maps are z-buffers)
            X = np.concatenate([n * z[:, None], z[:, None]], -1) - b
            o = geo.obj_to_nocs(geo.cam_to_obj(X, center, ry), dims)
            ok = np.abs(o).max(1) <= 0.5 + NOCS_MARGIN
            depth_nocs[vv[ok], uu[ok]] = o[ok]
            depth_valid[vv[ok], uu[ok]] = True

    lidar_nocs = np.zeros((0, 3), np.float32)
    lidar_uv = np.zeros((0, 2), np.float32)
    if frame.lidar_rect is not None and len(frame.lidar_rect):
        o = geo.obj_to_nocs(geo.cam_to_obj(frame.lidar_rect, center, ry), dims)
        ok = np.abs(o).max(1) <= 0.5 + NOCS_MARGIN
        if ok.any():
            uv, _ = geo.project_rect_to_image(frame.lidar_rect[ok], frame.calib.P2)
            lidar_nocs, lidar_uv = o[ok].astype(np.float32), uv.astype(np.float32)

    exact_nocs = exact_mask = None
    if frame.exact is not None:
        exact_nocs = crop_array(frame.exact.nocs, win, fill=0.0).astype(np.float32)
        exact_mask = crop_array(frame.exact.instance, win, fill=0) == row + 1

    height = float(L.bbox[row, 3] - L.bbox[row, 1])
    return InstanceView(
        frame_id=frame.frame_id, row=row, dims=dims.copy(), loc=loc.copy(), ry=ry, center=center,
        bbox=L.bbox[row].copy(), truncated=float(L.truncated[row]), occluded=int(L.occluded[row]),
        difficulty=int(kitti_difficulty(height, L.occluded[row], L.truncated[row])), window=tuple(win),
        P2=frame.calib.P2.copy(), image=image, visible=visible, occupancy=occ, depth_nocs=depth_nocs,
        depth_valid=depth_valid, lidar_nocs=lidar_nocs, lidar_uv=lidar_uv, exact_nocs=exact_nocs,
        exact_mask=exact_mask)
