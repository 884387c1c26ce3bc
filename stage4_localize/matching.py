"""Each detection's GT box and the errors of boxes against it (pure functions; stage 4's calibration,
variants and error analysis read them).

Every detection of a split is matched one-to-one to a GT row of the evaluated classes by 2D IoU (greedy,
highest first, IoU >= MATCH_IOU; :func:`stage4_localize.localize.match_greedy`). For matched detections
a box is compared with its GT box (:func:`box_errors`):

* ``depth_rel``  signed relative depth error of the box centre, ``(z - z_gt) / z_gt``
* ``lateral``    signed lateral error of the box centre, ``x - x_gt`` (metres, camera frame)
* ``yaw_err``    ``|wrap(yaw - yaw_gt)|`` in degrees; a *flip* is ``yaw_err > 90``
* ``iou3d``      3D IoU with the GT box (KITTI convention, :func:`neurocs.geometry.iou.iou_3d`)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from neurocs import geometry as geo
from neurocs.geometry.iou import iou_3d
from stage4_localize.localize import match_greedy

__all__ = ["GTMatch", "match_split", "box_errors"]


@dataclass
class GTMatch:
    """The GT box of every detection of a split (NaN / -1 where unmatched)."""
    matched: np.ndarray    # [N] bool
    center: np.ndarray     # [N, 3] GT box centre
    dims: np.ndarray       # [N, 3] GT h w l
    yaw: np.ndarray        # [N] GT ry
    occluded: np.ndarray   # [N] int GT occlusion level (-1 unmatched)
    row: np.ndarray        # [N] GT label row in its frame (-1 unmatched)
    truncated: np.ndarray | None = None   # [N] GT truncation (NaN unmatched)
    box_height: np.ndarray | None = None  # [N] GT 2D box height, px (NaN unmatched)

    def __post_init__(self):
        N = len(self.matched)
        if self.truncated is None:
            self.truncated = np.full(N, np.nan)
        if self.box_height is None:
            self.box_height = np.full(N, np.nan)

    @property
    def depth(self) -> np.ndarray:
        return self.center[:, 2]


def match_split(frame_of: np.ndarray, row_of: np.ndarray, frame_ids, det_boxes2d: dict, gt_labels: dict,
                classes, min_iou: float) -> GTMatch:
    """Greedy 2D-IoU matching per frame. det_boxes2d: frame id -> [D, 4] (row order); gt_labels: frame id ->
    kitti.Labels. frame_of / row_of [N] locate each flat detection."""
    N = len(frame_of)
    out = GTMatch(np.zeros(N, bool), np.full((N, 3), np.nan), np.full((N, 3), np.nan), np.full(N, np.nan),
                  np.full(N, -1, np.int64), np.full(N, -1, np.int64))
    for fi, fid in enumerate(frame_ids):
        idx = np.flatnonzero(frame_of == fi)
        gt = gt_labels.get(fid)
        if len(idx) == 0 or gt is None or len(gt) == 0:
            continue
        rows = np.flatnonzero(np.isin(gt.type, classes))
        m = match_greedy(np.asarray(det_boxes2d[fid])[row_of[idx]], gt.bbox[rows], min_iou)
        ok = m >= 0
        sel, g = idx[ok], rows[m[ok]]
        out.matched[sel] = True
        out.center[sel] = geo.bottom_center_to_center(gt.loc[g], gt.dims[g])
        out.dims[sel] = gt.dims[g]
        out.yaw[sel] = gt.ry[g]
        out.occluded[sel] = np.minimum(gt.occluded[g].astype(np.int64), 2)
        out.row[sel] = g
        out.truncated[sel] = gt.truncated[g]
        out.box_height[sel] = gt.bbox[g, 3] - gt.bbox[g, 1]
    return out


def box_errors(center: np.ndarray, dims: np.ndarray, yaw: np.ndarray, gt: GTMatch) -> dict[str, np.ndarray]:
    """Per-detection errors of boxes [N] against their GT (NaN where unmatched or the box is not finite)."""
    N = len(yaw)
    m = gt.matched & np.isfinite(center).all(1) & np.isfinite(yaw) & np.isfinite(dims).all(1)
    out = {k: np.full(N, np.nan) for k in ("depth_rel", "lateral", "yaw_err", "iou3d")}
    if not m.any():
        return out
    c, g = center[m], gt.center[m]
    out["depth_rel"][m] = (c[:, 2] - g[:, 2]) / g[:, 2]
    out["lateral"][m] = c[:, 0] - g[:, 0]
    out["yaw_err"][m] = np.degrees(np.abs(geo.wrap_angle(yaw[m] - gt.yaw[m])))
    loc = geo.center_to_bottom_center(c, dims[m])
    gloc = geo.center_to_bottom_center(g, gt.dims[m])
    out["iou3d"][m] = np.array([iou_3d(loc[i][None], dims[m][i][None], [yaw[m][i]], gloc[i][None],
                                       gt.dims[m][i][None], [gt.yaw[m][i]])[0, 0] for i in range(int(m.sum()))])
    return out
