"""KITTI file formats: readers and writers, strict, with errors that name the file, line and field.

* label_2: 15 columns ``type trunc occ alpha x1 y1 x2 y2 h w l x y z ry``; result files add a 16th
  column (score). One space between fields. A frame with no objects is an empty file.
* calib: ``P0..P3`` (3x4), ``R0_rect`` (3x3), ``Tr_velo_to_cam`` and ``Tr_imu_to_velo`` (3x4).
* velodyne: float32 x 4 (x, y, z, reflectance) in the Lidar frame.
* depth completion PNG: uint16, metres x 256, 0 = invalid. PENet writes a 352 x 1216 bottom crop
  (rows H-352.., columns centred); :func:`read_depth_png` maps it back onto the full image.
* instance PNG (our format): uint16, 0 = background, k = label row k + 1.
* KINS-style COCO json: polygons or RLE per instance, matched to label rows by 2D IoU (neurocs/data/kins.py).
"""
from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from neurocs.utils.atomic import atomic_write_bytes, atomic_write_text  # noqa: F401  (the one home; re-exported)

LABEL_COLUMNS = 15
RESULT_COLUMNS = 16
_FIELDS = ["type", "truncated", "occluded", "alpha", "x1", "y1", "x2", "y2", "h", "w", "l", "x", "y", "z", "ry", "score"]


# the object types of KITTI's label_2 (compared case-insensitively, as the evaluators do)
KITTI_TYPES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare")
_KITTI_TYPES_LOWER = {t.lower() for t in KITTI_TYPES}


class KittiFormatError(ValueError):
    """A KITTI file is malformed. The message names the file (and line / field where known)."""


def read_text_file(path, what: str = "file") -> str:
    """A text file as UTF-8 (a leading byte-order mark, as Windows editors write it, is dropped). A byte
    that is not UTF-8 is an error naming the file and line; a missing file names the file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise KittiFormatError(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise KittiFormatError(f"{path}: is a folder, expected a {what}") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        col = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
        raise KittiFormatError(f"{path}:{line}: byte 0x{data[e.start]:02x} at column {col} is not UTF-8 text") from None


@dataclass
class Labels:
    """The rows of one label_2 or result file as arrays (N rows).

    dims are (h, w, l); loc is the bottom centre in the camera frame; score is 1 for label files."""
    type: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype="<U16"))  # [N] str
    truncated: np.ndarray = field(default_factory=lambda: np.zeros(0))           # [N] float
    occluded: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # [N] int 0..3 (-1 DontCare)
    alpha: np.ndarray = field(default_factory=lambda: np.zeros(0))               # [N]
    bbox: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))           # [N, 4] x1 y1 x2 y2 px
    dims: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))           # [N, 3] h w l
    loc: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))            # [N, 3] bottom centre
    ry: np.ndarray = field(default_factory=lambda: np.zeros(0))                  # [N]
    score: np.ndarray = field(default_factory=lambda: np.zeros(0))               # [N]

    def __len__(self) -> int:
        return len(self.type)

    def subset(self, idx) -> "Labels":
        idx = np.asarray(idx)
        return Labels(**{k: getattr(self, k)[idx] for k in self.__dataclass_fields__})

    @staticmethod
    def concatenate(parts: list["Labels"]) -> "Labels":
        if not parts:
            return Labels()
        return Labels(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in Labels.__dataclass_fields__})

    @staticmethod
    def from_arrays(type, truncated, occluded, alpha, bbox, dims, loc, ry, score=None) -> "Labels":
        n = len(type)
        return Labels(
            type=np.asarray(type, dtype="<U16"), truncated=np.asarray(truncated, np.float64).reshape(n),
            occluded=np.asarray(occluded, np.int64).reshape(n), alpha=np.asarray(alpha, np.float64).reshape(n),
            bbox=np.asarray(bbox, np.float64).reshape(n, 4), dims=np.asarray(dims, np.float64).reshape(n, 3),
            loc=np.asarray(loc, np.float64).reshape(n, 3), ry=np.asarray(ry, np.float64).reshape(n),
            score=np.ones(n) if score is None else np.asarray(score, np.float64).reshape(n))


def read_label(path, result: bool | None = False, types=KITTI_TYPES, positive_dims: bool = False) -> Labels:
    """Read a label_2 file (result=False, 15 columns), a result file (True, 16) or either (None).

    The type of each row must be one of ``types`` (KITTI's, case-insensitively; None = any name), so a
    misspelt class is an error naming file and line rather than an object no evaluator counts.
    ``positive_dims``: a row (other than DontCare) whose h, w or l is not > 0 is an error naming file and
    line (a box without volume cannot be scored: eval reads results so)."""
    path = Path(path)
    text = read_text_file(path, "file")
    allowed_types = None if types is None else ({t.lower() for t in types} if types is not KITTI_TYPES
                                                else _KITTI_TYPES_LOWER)
    rows = []
    for lineno, line in enumerate(text.split("\n"), 1):  # "\n" only: line numbers as an editor counts them
        line = line.rstrip("\r")
        if not line.strip():
            continue
        parts = line.split()
        if allowed_types is not None and parts[0].lower() not in allowed_types:
            raise KittiFormatError(f"{path}:{lineno}: unknown object type {parts[0]!r} "
                                   f"(KITTI types: {', '.join(KITTI_TYPES if types is KITTI_TYPES else types)})")
        allowed = {False: (LABEL_COLUMNS,), True: (RESULT_COLUMNS,), None: (LABEL_COLUMNS, RESULT_COLUMNS)}[result]
        if len(parts) not in allowed:
            want = " or ".join(str(a) for a in allowed)
            raise KittiFormatError(f"{path}:{lineno}: expected {want} fields, got {len(parts)}: {line!r}")
        vals = []
        for i, p in enumerate(parts[1:], 1):
            try:
                v = float(p)
            except ValueError:
                raise KittiFormatError(f"{path}:{lineno}: field {i + 1} ({_FIELDS[i]}) is not a number: {p!r}") from None
            if not np.isfinite(v):
                raise KittiFormatError(f"{path}:{lineno}: field {i + 1} ({_FIELDS[i]}) is not finite: {p!r}")
            vals.append(v)
        if positive_dims and parts[0].lower() != "dontcare":
            for i in (7, 8, 9):                       # h, w, l: fields 9, 10, 11
                if not vals[i] > 0:
                    raise KittiFormatError(f"{path}:{lineno}: field {i + 2} ({_FIELDS[i + 1]}) is {parts[i + 1]!r}: "
                                           f"a box size must be > 0 (h, w, l in metres)")
        if len(vals) == LABEL_COLUMNS - 1:
            vals.append(1.0)
        rows.append((parts[0], vals))
    if not rows:
        return Labels()
    v = np.array([r[1] for r in rows], dtype=np.float64)
    return Labels(type=np.array([r[0] for r in rows], dtype="<U16"), truncated=v[:, 0],
                  occluded=v[:, 1].astype(np.int64), alpha=v[:, 2], bbox=v[:, 3:7], dims=v[:, 7:10],
                  loc=v[:, 10:13], ry=v[:, 13], score=v[:, 14])


def format_label_rows(labels: Labels, with_score: bool) -> str:
    lines = []
    for i in range(len(labels)):
        vals = [labels.truncated[i], labels.occluded[i], labels.alpha[i], *labels.bbox[i], *labels.dims[i],
                *labels.loc[i], labels.ry[i]]
        s = f"{labels.type[i]} {vals[0]:.2f} {int(vals[1])} " + " ".join(f"{x:.2f}" for x in vals[2:])
        if with_score:
            s += f" {labels.score[i]:.4f}"
        lines.append(s)
    return "".join(line + "\n" for line in lines)




def write_label(path, labels: Labels, with_score: bool = False) -> None:
    """Write a label_2 (with_score=False) or result file (True). Empty Labels -> empty file."""
    atomic_write_text(path, format_label_rows(labels, with_score))


@dataclass
class Calib:
    """One frame's calibration. Matrices as float64 arrays."""
    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    R0_rect: np.ndarray        # [3, 3]
    Tr_velo_to_cam: np.ndarray  # [3, 4]
    Tr_imu_to_velo: np.ndarray  # [3, 4]


_CALIB_SHAPES = {"P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4), "R0_rect": (3, 3),
                 "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4)}
_CALIB_ALIASES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}


def read_calib(path) -> Calib:
    path = Path(path)
    found: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(read_text_file(path, "calibration file").splitlines(), 1):
        if not line.strip():
            continue
        if ":" not in line:
            raise KittiFormatError(f"{path}:{lineno}: expected 'NAME: values', got {line!r}")
        key, rest = line.split(":", 1)
        key = _CALIB_ALIASES.get(key.strip(), key.strip())
        if key not in _CALIB_SHAPES:
            continue
        try:
            vals = np.array([float(x) for x in rest.split()], dtype=np.float64)
        except ValueError:
            raise KittiFormatError(f"{path}:{lineno}: {key} has a non-numeric value") from None
        shape = _CALIB_SHAPES[key]
        if vals.size != shape[0] * shape[1]:
            raise KittiFormatError(f"{path}:{lineno}: {key} needs {shape[0] * shape[1]} values, got {vals.size}")
        found[key] = vals.reshape(shape)
    required = ["P2", "R0_rect", "Tr_velo_to_cam"]
    missing = [k for k in required if k not in found]
    if missing:
        raise KittiFormatError(f"{path}: calibration is missing {', '.join(missing)}")
    for k in ("P0", "P1", "P3"):
        found.setdefault(k, found["P2"].copy())
    found.setdefault("Tr_imu_to_velo", np.hstack([np.eye(3), np.zeros((3, 1))]))
    return Calib(**found)


def write_calib(path, calib: Calib) -> None:
    lines = [f"{k}: " + " ".join(f"{v:.12e}" for v in np.asarray(getattr(calib, k)).ravel())
             for k in _CALIB_SHAPES]
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_velodyne(path) -> np.ndarray:
    """[N, 4] float32 (x, y, z, reflectance). Non-finite points are dropped with a counted warning."""
    path = Path(path)
    if not path.exists():
        raise KittiFormatError(f"{path}: velodyne file not found")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise KittiFormatError(f"{path}: size {raw.size * 4} bytes is not a multiple of 16 (float32 x 4)")
    pts = raw.reshape(-1, 4)
    good = np.isfinite(pts).all(1)
    if not good.all():
        warnings.warn(f"{path}: dropped {int((~good).sum())} non-finite Lidar points of {len(pts)}")
        pts = pts[good]
    return pts


def write_velodyne(path, pts: np.ndarray) -> None:
    atomic_write_bytes(path, np.ascontiguousarray(pts, dtype=np.float32).tobytes())


def read_image(path) -> np.ndarray:
    """RGB uint8 [H, W, 3]. An unreadable or truncated file is an error naming it."""
    path = Path(path)
    if not path.exists():
        raise KittiFormatError(f"{path}: image not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise KittiFormatError(f"{path}: cannot decode image (truncated or not a PNG/JPEG)")
    return img[:, :, ::-1].copy()


def write_png(path, array: np.ndarray) -> None:
    """Write RGB uint8 [H, W, 3] or single-channel uint8/uint16 [H, W] PNG atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    a = np.asarray(array)
    if a.ndim == 3:
        a = a[:, :, ::-1]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise IOError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())


def read_split(path) -> list[str]:
    path = Path(path)
    ids = []
    for i, line in enumerate(read_text_file(path, "split file").splitlines(), 1):
        fid = line.strip()
        if not fid:
            continue
        if not (fid.isascii() and fid.isdigit()):
            raise KittiFormatError(f"{path}:{i}: frame id {fid!r} is not a number")
        ids.append(f"{int(fid):06d}")
    return ids


def write_split(path, ids) -> None:
    atomic_write_text(path, "".join(f"{i}\n" for i in ids))


PENET_CROP = (352, 1216)


def read_depth_png(path, image_shape=None) -> np.ndarray:
    """Depth completion PNG -> float32 metres [H, W], 0 = invalid.

    When image_shape=(H, W) is given and the PNG is PENet's 352 x 1216 bottom crop, it is placed back on
    the full image (rows H-352.., columns (W-1216)//2..); other mismatches are an error."""
    path = Path(path)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise KittiFormatError(f"{path}: cannot read depth PNG")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise KittiFormatError(f"{path}: depth PNG must be single-channel uint16, got {raw.dtype} {raw.shape}")
    depth = raw.astype(np.float32) / 256.0
    if image_shape is not None and tuple(depth.shape) != tuple(image_shape):
        H, W = image_shape
        ch, cw = depth.shape
        if ch <= H and cw <= W and (ch, cw) == PENET_CROP:
            full = np.zeros((H, W), np.float32)
            j = (W - cw) // 2
            full[H - ch:, j:j + cw] = depth
            return full
        raise KittiFormatError(f"{path}: depth size {depth.shape} does not match image size {tuple(image_shape)}")
    return depth


def write_depth_png(path, depth_m: np.ndarray) -> None:
    d = np.clip(np.nan_to_num(np.asarray(depth_m, np.float64), nan=0.0) * 256.0, 0, 65535)
    write_png(path, np.round(d).astype(np.uint16))


def read_instance_png(path) -> np.ndarray:
    """Instance-id PNG -> int32 [H, W]: 0 background, k = label row k + 1."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise KittiFormatError(f"{path}: cannot read instance PNG")
    if raw.ndim != 2:
        raise KittiFormatError(f"{path}: instance PNG must be single-channel, got shape {raw.shape}")
    return raw.astype(np.int32)


def write_instance_png(path, ids: np.ndarray) -> None:
    write_png(path, np.asarray(ids).astype(np.uint16))


# KINS / COCO masks: neurocs/data/kins.py (reading, writing: write_kins_json, rle_encode, rle_decode,
# decode_segmentation); it imports this module, never the reverse.

def box_iou_2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of [N, 4] and [M, 4] boxes (x1, y1, x2, y2) -> [N, M]."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = iw * ih
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def match_boxes_greedy(a: np.ndarray, b: np.ndarray, min_iou: float) -> np.ndarray:
    """Greedy one-to-one matching of [A, 4] boxes to [B, 4] boxes by 2D IoU, highest first (ties in row-major
    order), pairs below ``min_iou`` left out -> [A] index into b or -1."""
    out = np.full(len(a), -1, np.int64)
    if len(a) == 0 or len(b) == 0:
        return out
    iou = box_iou_2d(a, b)
    used = np.zeros(len(b), bool)
    for flat in np.argsort(-iou, axis=None, kind="stable"):
        i, j = np.unravel_index(flat, iou.shape)
        if iou[i, j] < min_iou:
            break
        if out[i] >= 0 or used[j]:
            continue
        out[i] = j
        used[j] = True
    return out


def sanitize_detections(dets: Labels, path) -> tuple[Labels, list[str]]:
    """Drop detections a localizer cannot use, with one reason per dropped row (naming file and line).

    Dropped: a non-positive size, a box at or behind the camera (z <= 0.1 m), an empty or inverted 2D box."""
    keep, reasons = [], []
    for i in range(len(dets)):
        why = None
        if (dets.dims[i] <= 0).any():
            why = f"zero or negative size h w l = {dets.dims[i].tolist()}"
        elif dets.loc[i, 2] <= 0.1:
            why = f"behind or at the camera (z = {dets.loc[i, 2]:.2f} m)"
        elif dets.bbox[i, 2] <= dets.bbox[i, 0] or dets.bbox[i, 3] <= dets.bbox[i, 1]:
            why = f"empty 2D box {dets.bbox[i].tolist()}"
        if why:
            reasons.append(f"{path}:{i + 1}: {why}")
        else:
            keep.append(i)
    return dets.subset(np.array(keep, dtype=np.int64)), reasons
