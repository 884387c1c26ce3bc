"""Preview mosaic of a generated world: per frame, the image with instance-mask overlays and projected
3D box edges, and below it the image (dimmed) with the Lidar points coloured by depth."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from neurocs import geometry as G
from neurocs.data import kitti as K

# box edges as corner-index pairs (geometry.box_corners_obj order): bottom, top, verticals
_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
_TYPE_COLOURS = {"Car": (40, 230, 40), "Pedestrian": (250, 200, 30), "Misc": (60, 180, 255)}


def _depth_colour(z: np.ndarray, zmax: float = 60.0) -> np.ndarray:
    """Depth -> RGB uint8 [N, 3] (jet-like: near red, far blue)."""
    v = np.clip(255 * (1 - np.clip(z / zmax, 0, 1)), 0, 255).astype(np.uint8)
    return cv2.applyColorMap(v[:, None], cv2.COLORMAP_JET)[:, 0, ::-1]


def render_frame_panels(root: Path, fid: str) -> np.ndarray:
    """[2H, W, 3] uint8: (image + masks + 3D boxes) over (dimmed image + Lidar)."""
    tr = Path(root) / "training"
    img = K.read_image(tr / "image_2" / f"{fid}.png")
    calib = K.read_calib(tr / "calib" / f"{fid}.txt")
    labels = K.read_label(tr / "label_2" / f"{fid}.txt")
    inst = K.read_instance_png(tr / "instance_2" / f"{fid}.png")
    top = img.astype(np.float64)
    rng = np.random.default_rng(1)
    pal = rng.integers(60, 255, (max(len(labels), 1) + 1, 3))
    m = inst > 0
    top[m] = 0.55 * top[m] + 0.45 * pal[inst[m]]
    top = np.ascontiguousarray(np.clip(top, 0, 255).astype(np.uint8))
    for i in range(len(labels)):
        corners = G.boxes_to_corners_cam(labels.loc[i], labels.dims[i], labels.ry[i])
        uv, _ = G.project_rect_to_image(corners, calib.P2)
        col = _TYPE_COLOURS.get(str(labels.type[i]), (255, 255, 255))
        for a, b in _EDGES:
            cv2.line(top, tuple(int(round(x)) for x in uv[a]), tuple(int(round(x)) for x in uv[b]), col, 1, cv2.LINE_AA)
        # front face cross marks the heading
        cv2.line(top, tuple(int(round(x)) for x in uv[0]), tuple(int(round(x)) for x in uv[5]), col, 1, cv2.LINE_AA)
        x1, y1 = labels.bbox[i, :2]
        cv2.putText(top, f"{labels.type[i][0]}{i} o{labels.occluded[i]} t{labels.truncated[i]:.1f}",
                    (int(x1), max(int(y1) - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.35, col, 1, cv2.LINE_AA)
    bottom = (img.astype(np.float64) * 0.45).astype(np.uint8)
    pts = K.read_velodyne(tr / "velodyne" / f"{fid}.bin")
    rect = G.velo_to_rect(pts[:, :3], calib.R0_rect, calib.Tr_velo_to_cam)
    uv, depth = G.project_rect_to_image(rect, calib.P2)
    H, W = img.shape[:2]
    ok = (depth > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    u, v = uv[ok, 0].astype(int), uv[ok, 1].astype(int)
    cols = _depth_colour(rect[ok, 2])
    order = np.argsort(-rect[ok, 2])  # near points drawn last
    bottom[v[order], u[order]] = cols[order]
    bottom[np.clip(v[order] + 1, 0, H - 1), u[order]] = cols[order]
    from neurocs.viz import put_label
    put_label(top, f"{fid}: image, instance masks, label boxes", (8, 18))
    put_label(bottom, f"{fid}: Lidar points coloured by depth (red near, blue far)", (8, 18))
    return np.concatenate([top, bottom], 0)


def write_preview(root: Path, out_png: Path, frames: list[str]) -> None:
    """PNG mosaic of the given frames (two panels each, stacked vertically)."""
    if not frames:
        raise ValueError("write_preview: no frames given")
    panels = [render_frame_panels(Path(root), f) for f in frames]
    sep = np.full((6, panels[0].shape[1], 3), 255, np.uint8)
    out = []
    for p in panels:
        out += [p, sep]
    K.write_png(out_png, np.concatenate(out[:-1], 0))
