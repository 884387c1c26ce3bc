"""Exact rotated bird's-eye-view (BEV) and 3D IoU of KITTI boxes, in float64, on the CPU.

Conventions (from :mod:`neurocs.geometry`)
------------------------------------------
* A KITTI box is ``loc`` (bottom centre x, y, z in the camera frame), ``dims`` (h, w, l) and ``ry``.
* BEV box: ``(x, z, l, w, ry)``; its footprint is the bottom face of
  :func:`neurocs.geometry.boxes_to_corners_cam` projected onto the camera x-z plane: the object-frame
  point ``(x_o, z_o)`` (``x_o = +-l/2`` along the heading, ``z_o = +-w/2``) maps to
  ``(x + c x_o + s z_o, z - s x_o + c z_o)``, ``c, s = cos ry, sin ry``. The polygon used here lists the
  corners counter-clockwise in (x, z) (a test checks it against ``boxes_to_corners_cam``).
  Dimensions enter through their absolute value (KITTI's DontCare rows carry ``-1``).
* Vertical extent: y points down, a box spans ``[y - h, y]``; the overlap of two boxes is
  ``max(0, min(y_a, y_b) - max(y_a - h_a, y_b - h_b))``.
* 3D IoU = BEV intersection area x vertical overlap / (vol_a + vol_b - intersection volume).

Unlike the float32 ``rotate_iou_gpu_eval`` of the KITTI Python port (which returns 0 or 1/3 for some
exactly coincident rotated boxes), everything here is float64 and exact up to round-off.

Algorithm: Sutherland-Hodgman clipping of one convex quadrilateral by the four half-planes of the other
(points on an edge count as inside), shoelace area. Coincident boxes give 1 (to ~1e-15), boxes that only
touch give 0 (to ~1e-15), nested boxes give area_small / area_big. Pairs whose bounding circles do not
overlap exit early with 0. All kernels are ``numba.njit(cache=True)``.

``criterion`` (as in the KITTI devkit and its Python port): ``-1`` IoU, ``0`` intersection / area (or
volume) of box a, ``1`` intersection / area of box b, ``2`` the raw intersection area (or volume).
A union (or denominator) of 0 gives 0.

:func:`bev_iou_reference` / :func:`iou_3d_reference` are slow pure-Python per-pair references built
on a different algorithm (vertices inside the other box + edge-edge crossings, sorted by angle) and on
``boxes_to_corners_cam`` corners; tests compare the fast kernels with them.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from neurocs.geometry import boxes_to_corners_cam

__all__ = [
    "bev_boxes_from_kitti", "bev_corners", "bev_iou", "bev_intersection", "vertical_overlap", "iou_3d",
    "iou_3d_boxes7", "bev_overlap_blocks", "overlap_3d_blocks", "bev_iou_reference", "iou_3d_reference",
]

_MAXV = 32  # vertex buffer: 4 -> at most 6 -> 9 -> 13 -> 19 vertices, even with inconsistent round-off


# ------------------------------------------------------------------------------------------ kernels

@njit(cache=True)
def _corners_one(x, z, l, w, ry, out):
    """Fill out [4, 2] with the CCW (x, z) footprint of one BEV box."""
    c = math.cos(ry)
    s = math.sin(ry)
    hl = 0.5 * abs(l)
    hw = 0.5 * abs(w)
    # object (x_o, z_o): (+,+), (-,+), (-,-), (+,-) is counter-clockwise; a rotation keeps the order.
    sx = (1.0, -1.0, -1.0, 1.0)
    sz = (1.0, 1.0, -1.0, -1.0)
    for k in range(4):
        xo = sx[k] * hl
        zo = sz[k] * hw
        out[k, 0] = x + c * xo + s * zo
        out[k, 1] = z - s * xo + c * zo


@njit(cache=True)
def _all_corners(boxes):
    """boxes [N, 5] (x, z, l, w, ry) -> corners [N, 4, 2]."""
    n = boxes.shape[0]
    out = np.empty((n, 4, 2))
    for i in range(n):
        _corners_one(boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3], boxes[i, 4], out[i])
    return out


@njit(cache=True)
def _clip_area(ca, i, cb, j, buf_a, buf_b):
    """Area of the intersection of the CCW convex quadrilaterals ca[i] and cb[j] [4, 2] (Sutherland-Hodgman:
    clip ca[i] by the four half-planes of cb[j]; a vertex on an edge line counts as inside)."""
    n = 4
    for k in range(4):
        buf_a[k, 0] = ca[i, k, 0]
        buf_a[k, 1] = ca[i, k, 1]
    src = buf_a
    dst = buf_b
    for e in range(4):
        e1 = e + 1 if e < 3 else 0
        px = cb[j, e, 0]
        pz = cb[j, e, 1]
        ex = cb[j, e1, 0] - px
        ez = cb[j, e1, 1] - pz
        # signed distance (times |edge|) of a vertex: >= 0 is inside (left of a CCW edge)
        qx = src[n - 1, 0]
        qz = src[n - 1, 1]
        dq = ex * (qz - pz) - ez * (qx - px)
        m = 0
        n_in = 0
        for k in range(n):
            cx = src[k, 0]
            cz = src[k, 1]
            dc = ex * (cz - pz) - ez * (cx - px)
            if dc >= 0.0:
                n_in += 1
                if dq < 0.0:
                    t = dq / (dq - dc)
                    dst[m, 0] = qx + t * (cx - qx)
                    dst[m, 1] = qz + t * (cz - qz)
                    m += 1
                dst[m, 0] = cx
                dst[m, 1] = cz
                m += 1
            elif dq >= 0.0:
                t = dq / (dq - dc)
                dst[m, 0] = qx + t * (cx - qx)
                dst[m, 1] = qz + t * (cz - qz)
                m += 1
            qx = cx
            qz = cz
            dq = dc
        if n_in == n:
            continue  # the polygon lies inside this half-plane: dst is a copy of src, keep src
        if m < 3:
            return 0.0
        n = m
        tmp = src
        src = dst
        dst = tmp
    area = 0.0
    qx = src[n - 1, 0]
    qz = src[n - 1, 1]
    for k in range(n):
        area += qx * src[k, 1] - src[k, 0] * qz
        qx = src[k, 0]
        qz = src[k, 1]
    return max(0.5 * area, 0.0)


@njit(cache=True)
def _ratio(inter, area_a, area_b, criterion):
    if criterion == -1:
        den = area_a + area_b - inter
    elif criterion == 0:
        den = area_a
    elif criterion == 1:
        den = area_b
    else:
        return inter
    if den <= 0.0:
        return 0.0
    return inter / den


@njit(cache=True)
def _bev_pair_kernel(ba, bb, criterion, out):
    """out[i, j] = BEV overlap(ba[i], bb[j]) with the given criterion. ba [N, 5], bb [M, 5]."""
    ca = _all_corners(ba)
    cb = _all_corners(bb)
    buf_a = np.empty((_MAXV, 2))
    buf_b = np.empty((_MAXV, 2))
    nb = bb.shape[0]
    rad_b = np.empty(nb)
    area_b = np.empty(nb)
    for j in range(nb):
        rad_b[j] = 0.5 * math.sqrt(bb[j, 2] * bb[j, 2] + bb[j, 3] * bb[j, 3])
        area_b[j] = abs(bb[j, 2] * bb[j, 3])
    for i in range(ba.shape[0]):
        ra = 0.5 * math.sqrt(ba[i, 2] * ba[i, 2] + ba[i, 3] * ba[i, 3])
        area_a = abs(ba[i, 2] * ba[i, 3])
        xa = ba[i, 0]
        za = ba[i, 1]
        for j in range(nb):
            dx = xa - bb[j, 0]
            dz = za - bb[j, 1]
            rr = ra + rad_b[j]
            if dx * dx + dz * dz >= rr * rr:
                out[i, j] = 0.0
                continue
            inter = _clip_area(ca, i, cb, j, buf_a, buf_b)
            out[i, j] = _ratio(inter, area_a, area_b[j], criterion)


@njit(cache=True)
def _box7_pair_kernel(ba, bb, criterion, out):
    """3D overlap of boxes7 (x, y, z, h, w, l, ry) [N, 7] x [M, 7] -> out [N, M]."""
    na = ba.shape[0]
    nb = bb.shape[0]
    bev_a = np.empty((na, 5))
    bev_b = np.empty((nb, 5))
    for i in range(na):
        bev_a[i, 0] = ba[i, 0]
        bev_a[i, 1] = ba[i, 2]
        bev_a[i, 2] = ba[i, 5]
        bev_a[i, 3] = ba[i, 4]
        bev_a[i, 4] = ba[i, 6]
    for j in range(nb):
        bev_b[j, 0] = bb[j, 0]
        bev_b[j, 1] = bb[j, 2]
        bev_b[j, 2] = bb[j, 5]
        bev_b[j, 3] = bb[j, 4]
        bev_b[j, 4] = bb[j, 6]
    ca = _all_corners(bev_a)
    cb = _all_corners(bev_b)
    buf_a = np.empty((_MAXV, 2))
    buf_b = np.empty((_MAXV, 2))
    for i in range(na):
        ra = 0.5 * math.sqrt(ba[i, 4] * ba[i, 4] + ba[i, 5] * ba[i, 5])
        vol_a = abs(ba[i, 3] * ba[i, 4] * ba[i, 5])
        for j in range(nb):
            out[i, j] = 0.0
            # vertical overlap first (cheap), then the bounding circles
            iy = min(ba[i, 1], bb[j, 1]) - max(ba[i, 1] - ba[i, 3], bb[j, 1] - bb[j, 3])
            if iy <= 0.0:
                continue
            rb = 0.5 * math.sqrt(bb[j, 4] * bb[j, 4] + bb[j, 5] * bb[j, 5])
            dx = ba[i, 0] - bb[j, 0]
            dz = ba[i, 2] - bb[j, 2]
            rr = ra + rb
            if dx * dx + dz * dz >= rr * rr:
                continue
            inter = _clip_area(ca, i, cb, j, buf_a, buf_b) * iy
            out[i, j] = _ratio(inter, vol_a, abs(bb[j, 3] * bb[j, 4] * bb[j, 5]), criterion)


@njit(cache=True)
def _bev_blocks_kernel(ba, off_a, bb, off_b, criterion, out, out_off):
    """Per-frame blocks: for frame f, out[out_off[f]:out_off[f+1]] = overlap(ba[fa], bb[fb]).ravel()."""
    for f in range(off_a.shape[0] - 1):
        a0, a1 = off_a[f], off_a[f + 1]
        b0, b1 = off_b[f], off_b[f + 1]
        if a1 == a0 or b1 == b0:
            continue
        blk = out[out_off[f]:out_off[f + 1]].reshape((a1 - a0, b1 - b0))
        _bev_pair_kernel(ba[a0:a1], bb[b0:b1], criterion, blk)


@njit(cache=True)
def _box7_blocks_kernel(ba, off_a, bb, off_b, criterion, out, out_off):
    for f in range(off_a.shape[0] - 1):
        a0, a1 = off_a[f], off_a[f + 1]
        b0, b1 = off_b[f], off_b[f + 1]
        if a1 == a0 or b1 == b0:
            continue
        blk = out[out_off[f]:out_off[f + 1]].reshape((a1 - a0, b1 - b0))
        _box7_pair_kernel(ba[a0:a1], bb[b0:b1], criterion, blk)


# ------------------------------------------------------------------------------------------ public

def _check(arr, cols, name):
    a = np.ascontiguousarray(np.asarray(arr, dtype=np.float64))
    if a.ndim == 1 and a.size == cols:
        a = a.reshape(1, cols)
    if a.ndim != 2 or a.shape[1] != cols:
        raise ValueError(f"{name}: expected shape [N, {cols}], got {np.shape(arr)}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains non-finite values")
    return a


def bev_boxes_from_kitti(loc, dims, ry) -> np.ndarray:
    """KITTI loc [N, 3], dims [N, 3] (h, w, l), ry [N] -> BEV boxes [N, 5] (x, z, l, w, ry)."""
    loc = np.asarray(loc, np.float64).reshape(-1, 3)
    dims = np.asarray(dims, np.float64).reshape(-1, 3)
    ry = np.asarray(ry, np.float64).reshape(-1)
    return np.stack([loc[:, 0], loc[:, 2], dims[:, 2], dims[:, 1], ry], 1)


def boxes7_from_kitti(loc, dims, ry) -> np.ndarray:
    """KITTI loc [N, 3], dims [N, 3] (h, w, l), ry [N] -> [N, 7] (x, y, z, h, w, l, ry)."""
    loc = np.asarray(loc, np.float64).reshape(-1, 3)
    dims = np.asarray(dims, np.float64).reshape(-1, 3)
    ry = np.asarray(ry, np.float64).reshape(-1, 1)
    if not (len(loc) == len(dims) == len(ry)):
        raise ValueError(f"loc {loc.shape}, dims {dims.shape} and ry {ry.shape} disagree in length")
    return np.ascontiguousarray(np.concatenate([loc, dims, ry], 1))


def bev_corners(boxes) -> np.ndarray:
    """BEV boxes [N, 5] (x, z, l, w, ry) -> CCW footprint corners [N, 4, 2] in (x, z), metres."""
    return _all_corners(_check(boxes, 5, "boxes"))


def bev_iou(boxes_a, boxes_b, criterion: int = -1) -> np.ndarray:
    """Pairwise rotated BEV IoU. boxes_a [N, 5], boxes_b [M, 5] as (x, z, l, w, ry) -> [N, M] float64."""
    a = _check(boxes_a, 5, "boxes_a")
    b = _check(boxes_b, 5, "boxes_b")
    out = np.zeros((len(a), len(b)))
    if len(a) and len(b):
        _bev_pair_kernel(a, b, int(criterion), out)
    return out


def bev_intersection(boxes_a, boxes_b) -> np.ndarray:
    """Pairwise BEV intersection areas [N, M] (m^2)."""
    return bev_iou(boxes_a, boxes_b, criterion=2)


def vertical_overlap(y_a, h_a, y_b, h_b) -> np.ndarray:
    """Pairwise overlap of vertical extents [y - h, y] (y down): [N], [N], [M], [M] -> [N, M] metres."""
    y_a = np.asarray(y_a, np.float64).reshape(-1, 1)
    h_a = np.asarray(h_a, np.float64).reshape(-1, 1)
    y_b = np.asarray(y_b, np.float64).reshape(1, -1)
    h_b = np.asarray(h_b, np.float64).reshape(1, -1)
    return np.maximum(np.minimum(y_a, y_b) - np.maximum(y_a - h_a, y_b - h_b), 0.0)


def iou_3d_boxes7(boxes_a, boxes_b, criterion: int = -1) -> np.ndarray:
    """Pairwise 3D overlap of [N, 7] and [M, 7] boxes (x, y, z, h, w, l, ry) -> [N, M]."""
    a = _check(boxes_a, 7, "boxes_a")
    b = _check(boxes_b, 7, "boxes_b")
    out = np.zeros((len(a), len(b)))
    if len(a) and len(b):
        _box7_pair_kernel(a, b, int(criterion), out)
    return out


def iou_3d(loc_a, dims_a, ry_a, loc_b, dims_b, ry_b, criterion: int = -1) -> np.ndarray:
    """Pairwise 3D IoU of KITTI boxes: loc [N, 3] bottom centre, dims [N, 3] (h, w, l), ry [N] -> [N, M]."""
    return iou_3d_boxes7(boxes7_from_kitti(loc_a, dims_a, ry_a), boxes7_from_kitti(loc_b, dims_b, ry_b),
                         criterion)


def _block_offsets(off_a, off_b):
    na = np.diff(off_a)
    nb = np.diff(off_b)
    out_off = np.zeros(len(na) + 1, np.int64)
    np.cumsum(na * nb, out=out_off[1:])
    return out_off


def bev_overlap_blocks(boxes_a, off_a, boxes_b, off_b, criterion: int = -1):
    """Per-frame BEV overlaps of ragged box sets.

    boxes_a [Na, 5] with frame offsets off_a [F + 1] (frame f owns rows off_a[f]:off_a[f+1]); same for b.
    Returns (flat [sum_f na_f * nb_f], block_off [F + 1]); frame f's [na_f, nb_f] block (row-major) is
    ``flat[block_off[f]:block_off[f+1]]``."""
    a = _check(boxes_a, 5, "boxes_a") if len(boxes_a) else np.zeros((0, 5))
    b = _check(boxes_b, 5, "boxes_b") if len(boxes_b) else np.zeros((0, 5))
    off_a = np.asarray(off_a, np.int64)
    off_b = np.asarray(off_b, np.int64)
    out_off = _block_offsets(off_a, off_b)
    out = np.zeros(out_off[-1])
    _bev_blocks_kernel(a, off_a, b, off_b, int(criterion), out, out_off)
    return out, out_off


def overlap_3d_blocks(boxes7_a, off_a, boxes7_b, off_b, criterion: int = -1):
    """Per-frame 3D overlaps of ragged [N, 7] box sets; see :func:`bev_overlap_blocks`."""
    a = _check(boxes7_a, 7, "boxes_a") if len(boxes7_a) else np.zeros((0, 7))
    b = _check(boxes7_b, 7, "boxes_b") if len(boxes7_b) else np.zeros((0, 7))
    off_a = np.asarray(off_a, np.int64)
    off_b = np.asarray(off_b, np.int64)
    out_off = _block_offsets(off_a, off_b)
    out = np.zeros(out_off[-1])
    _box7_blocks_kernel(a, off_a, b, off_b, int(criterion), out, out_off)
    return out, out_off


# ------------------------------------------------------------------------------------------ reference

def _ref_footprint(box5):
    """Footprint of one BEV box from geometry.boxes_to_corners_cam (bottom face, x-z), CCW list."""
    x, z, l, w, ry = (float(v) for v in box5)
    corners = boxes_to_corners_cam(np.array([x, 0.0, z]), np.array([1.0, abs(w), abs(l)]), ry)[:4][:, [0, 2]]
    pts = [tuple(p) for p in corners]
    if _ref_signed_area(pts) < 0:
        pts = pts[::-1]
    return pts


def _ref_signed_area(pts):
    s = 0.0
    for i in range(len(pts)):
        x0, y0 = pts[i]
        x1, y1 = pts[(i + 1) % len(pts)]
        s += x0 * y1 - x1 * y0
    return 0.5 * s


def _ref_inside(p, poly, eps):
    for i in range(len(poly)):
        (ax, ay), (bx, by) = poly[i], poly[(i + 1) % len(poly)]
        if (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax) < -eps:
            return False
    return True


def _ref_inter_area(pa, pb):
    """Intersection area of two CCW convex polygons: inner vertices + edge crossings, sorted by angle."""
    scale = max(max(abs(c) for p in pa + pb for c in p), 1.0)
    eps = 1e-12 * scale * scale
    pts = [p for p in pa if _ref_inside(p, pb, eps)] + [p for p in pb if _ref_inside(p, pa, eps)]
    for i in range(len(pa)):
        p0, p1 = pa[i], pa[(i + 1) % len(pa)]
        for j in range(len(pb)):
            q0, q1 = pb[j], pb[(j + 1) % len(pb)]
            rx, ry_ = p1[0] - p0[0], p1[1] - p0[1]
            sx, sy = q1[0] - q0[0], q1[1] - q0[1]
            den = rx * sy - ry_ * sx
            if abs(den) < 1e-15:
                continue  # parallel edges: their overlap ends are vertices already collected
            t = ((q0[0] - p0[0]) * sy - (q0[1] - p0[1]) * sx) / den
            u = ((q0[0] - p0[0]) * ry_ - (q0[1] - p0[1]) * rx) / den
            if -1e-12 <= t <= 1 + 1e-12 and -1e-12 <= u <= 1 + 1e-12:
                pts.append((p0[0] + t * rx, p0[1] + t * ry_))
    if len(pts) < 3:
        return 0.0
    cx = sum(p[0] for p in pts) / len(pts)
    cy = sum(p[1] for p in pts) / len(pts)
    pts.sort(key=lambda p: math.atan2(p[1] - cy, p[0] - cx))
    return max(_ref_signed_area(pts), 0.0)


def bev_iou_reference(boxes_a, boxes_b, criterion: int = -1) -> np.ndarray:
    """Slow pure-Python reference of :func:`bev_iou` (different algorithm, geometry.py corners)."""
    a = np.asarray(boxes_a, np.float64).reshape(-1, 5)
    b = np.asarray(boxes_b, np.float64).reshape(-1, 5)
    out = np.zeros((len(a), len(b)))
    for i in range(len(a)):
        pa = _ref_footprint(a[i])
        for j in range(len(b)):
            inter = _ref_inter_area(pa, _ref_footprint(b[j]))
            out[i, j] = _ratio_py(inter, abs(a[i, 2] * a[i, 3]), abs(b[j, 2] * b[j, 3]), criterion)
    return out


def _ratio_py(inter, area_a, area_b, criterion):
    den = {-1: area_a + area_b - inter, 0: area_a, 1: area_b}.get(criterion)
    if den is None:
        return inter
    return inter / den if den > 0 else 0.0


def iou_3d_reference(loc_a, dims_a, ry_a, loc_b, dims_b, ry_b, criterion: int = -1) -> np.ndarray:
    """Slow pure-Python reference of :func:`iou_3d`."""
    ba = boxes7_from_kitti(loc_a, dims_a, ry_a)
    bb = boxes7_from_kitti(loc_b, dims_b, ry_b)
    out = np.zeros((len(ba), len(bb)))
    for i in range(len(ba)):
        x, y, z, h, w, l, r = ba[i]
        pa = _ref_footprint((x, z, l, w, r))
        for j in range(len(bb)):
            x2, y2, z2, h2, w2, l2, r2 = bb[j]
            iy = max(0.0, min(y, y2) - max(y - h, y2 - h2))
            inter = _ref_inter_area(pa, _ref_footprint((x2, z2, l2, w2, r2))) * iy
            out[i, j] = _ratio_py(inter, abs(h * w * l), abs(h2 * w2 * l2), criterion)
    return out
