"""Drawing helpers (OpenCV only): 3D boxes projected on images, bird's-eye views, NOCS colour maps, mosaics.

All images are RGB uint8 ``[H, W, 3]`` (as :func:`neurocs.data.kitti.read_image` returns and
:func:`neurocs.data.kitti.write_png` writes); colours are RGB tuples. Functions return new images and never
modify their inputs. Boxes follow the KITTI label convention of :mod:`neurocs.geometry` (bottom-centre
location, h w l, ry).
"""
from __future__ import annotations

import numpy as np
import cv2

from neurocs import geometry as geo

__all__ = ["COLORS", "draw_boxes_3d", "draw_boxes_2d", "bev_image", "nocs_to_rgb", "mosaic", "put_label",
           "legend", "titled_grid"]

COLORS = {  # RGB
    "gt": (40, 200, 60), "base": (240, 80, 40), "solved": (40, 140, 255), "fused": (230, 40, 230),
    "text": (255, 255, 255), "grid": (70, 70, 70), "camera": (255, 220, 0),
}

# edges of geometry.box_corners_obj's corner order: bottom face 0-3, top 4-7, front = corners 0, 1, 4, 5
_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
_FRONT_CROSS = [(0, 5), (1, 4)]
NEAR_Z = 0.1  # metres; box edges are clipped to z >= this before projection


def _as_boxes(loc, dims, ry):
    loc = np.asarray(loc, np.float64).reshape(-1, 3)
    dims = np.asarray(dims, np.float64).reshape(-1, 3)
    ry = np.asarray(ry, np.float64).reshape(-1)
    if not (len(loc) == len(dims) == len(ry)):
        raise ValueError(f"boxes: loc {loc.shape}, dims {dims.shape} and ry {ry.shape} disagree in length")
    return loc, dims, ry


def _clip_segment_near(a, b, near=NEAR_Z):
    """Clip the 3D segment a-b (camera frame) to z >= near; None if entirely behind."""
    za, zb = a[2], b[2]
    if za < near and zb < near:
        return None
    if za < near:
        a = a + (b - a) * (near - za) / (zb - za)
    elif zb < near:
        b = b + (a - b) * (near - zb) / (za - zb)
    return a, b


def draw_boxes_3d(image: np.ndarray, loc, dims, ry, P2, color=COLORS["solved"], thickness: int = 2,
                  labels=None) -> np.ndarray:
    """Project 3D boxes onto a copy of ``image`` and draw their 12 edges (a cross on the front face).

    loc [N, 3] bottom centres, dims [N, 3] h w l, ry [N], P2 [3, 4]; labels: optional N strings written at
    the top of each box. Edges are clipped to z >= NEAR_Z so boxes that pass behind the camera draw sanely."""
    img = np.ascontiguousarray(image, dtype=np.uint8).copy()
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    loc, dims, ry = _as_boxes(loc, dims, ry)
    if len(loc) == 0:
        return img
    corners = geo.boxes_to_corners_cam(loc, dims, ry)   # [N, 8, 3]
    color = tuple(int(c) for c in color)
    for n in range(len(loc)):
        c = corners[n]
        if not np.isfinite(c).all():
            continue
        for e, (i, j) in enumerate(_EDGES + _FRONT_CROSS):
            seg = _clip_segment_near(c[i], c[j])
            if seg is None:
                continue
            uv, _ = geo.project_rect_to_image(np.stack(seg), P2)
            if not np.isfinite(uv).all() or np.abs(uv).max() > 1e5:
                continue
            p = np.round(uv).astype(np.int64)
            th = thickness if e < len(_EDGES) else max(1, thickness - 1)
            cv2.line(img, tuple(int(v) for v in p[0]), tuple(int(v) for v in p[1]), color, th, cv2.LINE_AA)
        if labels is not None and (c[:, 2] > NEAR_Z).all():
            uv, _ = geo.project_rect_to_image(c, P2)
            org = (int(uv[:, 0].min()), int(max(uv[:, 1].min() - 4, 10)))
            put_label(img, str(labels[n]), org, color, scale=0.4)
    return img


def draw_boxes_2d(image: np.ndarray, boxes, color=COLORS["base"], thickness: int = 1) -> np.ndarray:
    """Axis-aligned 2D boxes [N, 4] (x1 y1 x2 y2) on a copy of image."""
    img = np.ascontiguousarray(image, dtype=np.uint8).copy()
    for b in np.asarray(boxes, np.float64).reshape(-1, 4):
        p = np.round(b).astype(int)
        cv2.rectangle(img, (p[0], p[1]), (p[2], p[3]), tuple(int(c) for c in color), thickness, cv2.LINE_AA)
    return img


def put_label(img: np.ndarray, text: str, org, color=COLORS["text"], scale: float = 0.5,
              thickness: int = 1) -> np.ndarray:
    """Write text at org (x, y baseline) in place, with a dark outline for legibility. Returns img."""
    org = (int(org[0]), int(org[1]))
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thickness + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, tuple(int(c) for c in color), thickness,
                cv2.LINE_AA)
    return img


def legend(img: np.ndarray, entries, org=(8, 18), scale: float = 0.5) -> np.ndarray:
    """Colour legend in place: entries = [(name, rgb), ...] stacked from org downwards. Returns img."""
    x, y = org
    for name, col in entries:
        cv2.rectangle(img, (x, y - 10), (x + 14, y + 2), tuple(int(c) for c in col), -1)
        put_label(img, name, (x + 20, y), COLORS["text"], scale)
        y += int(22 * scale / 0.5)
    return img


def bev_image(boxes_by_colour, x_range=(-30.0, 30.0), z_range=(0.0, 70.0), px_per_m: float = 8.0,
              points=None, point_color=(120, 120, 120), grid_m: float = 10.0, thickness: int = 2) -> np.ndarray:
    """Bird's-eye view (camera x to the right, camera z up the image; the camera at the bottom centre).

    boxes_by_colour: list of (rgb, loc [N, 3], dims [N, 3], ry [N]) (or a dict rgb -> (loc, dims, ry)); each
    box is its footprint with a line from the centre to the front edge (heading). points: optional [M, 3]
    camera-frame points (e.g. Lidar) drawn as dots. Grid lines every grid_m metres, labelled."""
    W = int(round((x_range[1] - x_range[0]) * px_per_m))
    H = int(round((z_range[1] - z_range[0]) * px_per_m))
    img = np.full((H, W, 3), 20, np.uint8)

    def to_px(x, z):
        return np.stack([(np.asarray(x) - x_range[0]) * px_per_m, (z_range[1] - np.asarray(z)) * px_per_m], -1)

    for gx in np.arange(np.ceil(x_range[0] / grid_m) * grid_m, x_range[1] + 1e-9, grid_m):
        u = int(round((gx - x_range[0]) * px_per_m))
        cv2.line(img, (u, 0), (u, H - 1), COLORS["grid"], 1)
    for gz in np.arange(np.ceil(z_range[0] / grid_m) * grid_m, z_range[1] + 1e-9, grid_m):
        v = int(round((z_range[1] - gz) * px_per_m))
        cv2.line(img, (0, v), (W - 1, v), COLORS["grid"], 1)
        put_label(img, f"{gz:.0f} m", (3, max(v - 3, 12)), (170, 170, 170), 0.35)
    cam = to_px(0.0, 0.0).astype(int)
    cv2.circle(img, (int(cam[0]), int(min(cam[1], H - 3))), 4, COLORS["camera"], -1)
    if points is not None:
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        uv = np.round(to_px(pts[:, 0], pts[:, 2])).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        img[uv[ok, 1], uv[ok, 0]] = point_color
    items = boxes_by_colour.items() if isinstance(boxes_by_colour, dict) else [
        (c, (l, d, r)) for c, l, d, r in boxes_by_colour]
    for color, (loc, dims, ry) in items:
        loc, dims, ry = _as_boxes(loc, dims, ry)
        if len(loc) == 0:
            continue
        corners = geo.boxes_to_corners_cam(loc, dims, ry)       # [N, 8, 3]; 0..3 = bottom face
        col = tuple(int(c) for c in color)
        for n in range(len(loc)):
            if not np.isfinite(corners[n]).all():
                continue
            foot = np.round(to_px(corners[n, :4, 0], corners[n, :4, 2])).astype(np.int32)
            cv2.polylines(img, [foot], True, col, thickness, cv2.LINE_AA)
            ctr = to_px(loc[n, 0], loc[n, 2])
            front = to_px(corners[n, [0, 1], 0].mean(), corners[n, [0, 1], 2].mean())
            cv2.line(img, tuple(int(v) for v in np.round(ctr)), tuple(int(v) for v in np.round(front)), col,
                     max(1, thickness - 1), cv2.LINE_AA)
    return img


def nocs_to_rgb(nocs: np.ndarray, mask=None, background=(0, 0, 0)) -> np.ndarray:
    """NOCS [..., 3] in [-0.5, 0.5] -> RGB uint8 ``round((o + 0.5) * 255)`` (clipped); pixels outside
    ``mask`` (bool [...], default: all-zero NOCS or non-finite) get ``background``."""
    o = np.asarray(nocs, np.float64)
    rgb = np.clip(np.round((np.nan_to_num(o, nan=0.0) + 0.5) * 255.0), 0, 255).astype(np.uint8)
    if mask is None:
        mask = np.isfinite(o).all(-1) & (np.abs(np.nan_to_num(o)).sum(-1) > 0)
    rgb[~np.asarray(mask, bool)] = background
    return rgb


def mosaic(images, cols: int | None = None, pad: int = 4, background=(255, 255, 255),
           titles=None) -> np.ndarray:
    """Tile images (RGB uint8 or grey [H, W]) row-major into one image with ``cols`` columns (default:
    all in one row). Cells are sized to the largest image in their row / column (images are not
    resized; smaller ones are centred). titles: optional strings drawn at each cell's top-left."""
    ims = []
    for im in images:
        a = np.asarray(im)
        if a.dtype != np.uint8:
            raise ValueError(f"mosaic: images must be uint8, got {a.dtype}")
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, -1)
        ims.append(a)
    if not ims:
        raise ValueError("mosaic: no images")
    cols = len(ims) if cols is None else max(1, int(cols))
    rows = (len(ims) + cols - 1) // cols
    hs = [max(ims[r * cols + c].shape[0] for c in range(cols) if r * cols + c < len(ims)) for r in range(rows)]
    ws = [max(ims[r * cols + c].shape[1] for r in range(rows) if r * cols + c < len(ims)) for c in range(cols)]
    H = sum(hs) + pad * (rows + 1)
    W = sum(ws) + pad * (cols + 1)
    out = np.empty((H, W, 3), np.uint8)
    out[:] = background
    y = pad
    for r in range(rows):
        x = pad
        for c in range(cols):
            k = r * cols + c
            if k < len(ims):
                a = ims[k]
                oy, ox = y + (hs[r] - a.shape[0]) // 2, x + (ws[c] - a.shape[1]) // 2
                out[oy:oy + a.shape[0], ox:ox + a.shape[1]] = a
                if titles is not None and k < len(titles) and titles[k]:
                    put_label(out, str(titles[k]), (ox + 6, oy + 18), COLORS["text"], 0.55)
            x += ws[c] + pad
        y += hs[r] + pad
    return out


def _text_width(text: str, scale: float, thickness: int = 1) -> int:
    return cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)[0][0]


def _fit_text(text: str, width: int, scale: float) -> tuple[str, float]:
    """Shrink the font (down to 0.3) and then cut the text so it fits ``width`` pixels."""
    while scale > 0.3 and _text_width(text, scale) > width:
        scale -= 0.05
    while len(text) > 1 and _text_width(text, scale) > width:
        text = text[:-2] + "~"
    return text, scale


def titled_grid(rows, col_titles, row_titles=None, pad: int = 2, title_height: int = 18,
                row_title_width: int = 0, background=(255, 255, 255), text_color=(0, 0, 0)) -> np.ndarray:
    """A multi-panel image with a title above every column (and optionally one left of every row).

    rows: list of rows, each a list of RGB uint8 (or grey) tiles; tiles of one column are centred in its
    width, of one row in its height. col_titles: one string per column (e.g. "input", "GT mask",
    "rendered NOCS", "exact NOCS"); fewer titles than columns leave the rest untitled, more are an error.
    row_titles: one string per row written in a left margin of ``row_title_width`` pixels (default: as
    wide as the longest title needs). Titles are shrunk (then cut) to fit their column."""
    grid = []
    for r, row in enumerate(rows):
        tiles = []
        for im in row:
            a = np.asarray(im)
            if a.dtype != np.uint8:
                raise ValueError(f"titled_grid: row {r}: tiles must be uint8, got {a.dtype}")
            tiles.append(np.repeat(a[..., None], 3, -1) if a.ndim == 2 else a[..., :3])
        grid.append(tiles)
    if not grid or not any(grid):
        raise ValueError("titled_grid: no tiles")
    ncols = max(len(r) for r in grid)
    col_titles = list(col_titles or [])
    if len(col_titles) > ncols:
        raise ValueError(f"titled_grid: {len(col_titles)} column titles for {ncols} columns: {col_titles}")
    if row_titles is not None and len(row_titles) != len(grid):
        raise ValueError(f"titled_grid: {len(row_titles)} row titles for {len(grid)} rows")
    ws = [max((r[c].shape[1] for r in grid if c < len(r)), default=0) for c in range(ncols)]
    hs = [max(t.shape[0] for t in r) if r else 0 for r in grid]
    left = 0
    if row_titles is not None:
        left = row_title_width or (max(_text_width(str(t), 0.4) for t in row_titles) + 8)
    H = title_height + sum(hs) + pad * (len(grid) + 1)
    W = left + sum(ws) + pad * (ncols + 1)
    out = np.empty((H, W, 3), np.uint8)
    out[:] = background
    x = left + pad
    for c in range(ncols):
        if c < len(col_titles) and col_titles[c]:
            text, sc = _fit_text(str(col_titles[c]), ws[c], 0.45)
            tx = x + max(0, (ws[c] - _text_width(text, sc)) // 2)
            cv2.putText(out, text, (tx, title_height - 5), cv2.FONT_HERSHEY_SIMPLEX, sc, tuple(int(v) for v in text_color),
                        1, cv2.LINE_AA)
        x += ws[c] + pad
    y = title_height + pad
    for r, row in enumerate(grid):
        if row_titles is not None:
            text, sc = _fit_text(str(row_titles[r]), left - 6, 0.4)
            cv2.putText(out, text, (3, y + hs[r] // 2 + 4), cv2.FONT_HERSHEY_SIMPLEX, sc,
                        tuple(int(v) for v in text_color), 1, cv2.LINE_AA)
        x = left + pad
        for c, a in enumerate(row):
            oy, ox = y + (hs[r] - a.shape[0]) // 2, x + (ws[c] - a.shape[1]) // 2
            out[oy:oy + a.shape[0], ox:ox + a.shape[1]] = a
            x += ws[c] + pad
        y += hs[r] + pad
    return out
