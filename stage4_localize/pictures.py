"""Stage 4's pictures: the NOCS each frame's boxes were solved from, and the primary variant's boxes on the
image beside a bird's-eye view (``pictures/<split>_<fid>.png``)."""
from __future__ import annotations

import numpy as np

from neurocs.data import kitti
from neurocs import viz
from stage4_localize import localize as L


def nocs_picture(frame, sec, classes, pred_win):
    """The NOCS a frame's boxes are solved from: the exact NOCS of its cars (oracle) or the student's pasted
    back into the image (``pred_win``: (prediction, windows)); None without either."""
    if sec.nocs_source == "oracle" and frame.exact is not None:
        g = np.isin(frame.exact.instance - 1, np.flatnonzero(np.isin(frame.labels.type, classes)))
        return viz.nocs_to_rgb(frame.exact.nocs, g & (frame.exact.instance > 0))
    if pred_win is not None:
        return _paste_student_nocs(frame.image.shape[:2], *pred_win, sec.fg_threshold)
    return None


def draw_pictures(ctx, setup, ds, sd, v, nocs_pics: dict, split: str, primary: str):
    """The primary variant ``v`` on the split's picture frames (``setup.pictures[split]``; ``sd``: the split's
    SplitDetections, ``nocs_pics``: frame id -> :func:`nocs_picture`)."""
    for fid in sorted(setup.pictures[split]):
        frame = ds.frame(fid)
        idx = np.flatnonzero(sd.frame_of == sd.frame_ids.index(fid))
        rows = L.result_labels(sd.dets[fid], v.own[idx], v.yaw[idx], v.center[idx], v.dims[idx], v.score[idx])
        pic = draw_frame(frame, sd.dets[fid], rows, v.own[idx], nocs_pics.get(fid), setup.classes,
                         f"{split} {fid}  {primary} ({ctx.section.nocs_source})")
        kitti.write_png(ctx.work_dir / "pictures" / f"{split}_{fid}.png", pic)


def draw_frame(frame, det: kitti.Labels, solved: kitti.Labels, solved_ok: np.ndarray, nocs_rgb: np.ndarray | None,
               classes, title: str) -> np.ndarray:
    """Image with GT / base / solved boxes, a bird's-eye view, and (optional) the NOCS map used."""
    P2 = frame.calib.P2
    gt = frame.labels
    g = np.flatnonzero(np.isin(gt.type, classes))
    s = np.flatnonzero(solved_ok)
    img = viz.draw_boxes_3d(frame.image, gt.loc[g], gt.dims[g], gt.ry[g], P2, viz.COLORS["gt"], 2)
    img = viz.draw_boxes_3d(img, det.loc, det.dims, det.ry, P2, viz.COLORS["base"], 1)
    img = viz.draw_boxes_3d(img, solved.loc[s], solved.dims[s], solved.ry[s], P2, viz.COLORS["solved"], 2,
                            labels=[f"{v:.2f}" for v in solved.score[s]])
    viz.legend(img, [("GT", viz.COLORS["gt"]), ("base detector", viz.COLORS["base"]),
                     ("PnP (score)", viz.COLORS["solved"])])
    viz.put_label(img, title, (img.shape[1] - 9 * len(title) - 10, 20), viz.COLORS["text"], 0.5)
    zmax = float(max(40.0, np.nanmax(np.concatenate([gt.loc[g, 2], det.loc[:, 2], [0.0]])) + 5.0))
    bev = viz.bev_image([(viz.COLORS["gt"], gt.loc[g], gt.dims[g], gt.ry[g]),
                         (viz.COLORS["base"], det.loc, det.dims, det.ry),
                         (viz.COLORS["solved"], solved.loc[s], solved.dims[s], solved.ry[s])],
                        x_range=(-25.0, 25.0), z_range=(0.0, min(zmax, 80.0)), px_per_m=img.shape[0] * 2 / 80.0)
    left = [img] if nocs_rgb is None else [img, nocs_rgb]
    left_img = viz.mosaic(left, cols=1, pad=0)
    return viz.mosaic([left_img, bev], cols=2, pad=4, background=(255, 255, 255))


def pick_pictures(sd, n: int) -> list[str]:
    """n frames spread evenly over the split's frames that have detections."""
    with_det = [fid for fid in sd.frame_ids if len(sd.dets[fid])]
    if n <= 0 or not with_det:
        return []
    idx = np.unique(np.round(np.linspace(0, len(with_det) - 1, min(n, len(with_det)))).astype(int))
    return [with_det[i] for i in idx]


def _paste_student_nocs(shape, pred, windows, fg_threshold: float) -> np.ndarray:
    """The student's NOCS predictions pasted back into the image (farther boxes first)."""
    import cv2
    H, W = shape
    out = np.zeros((H, W, 3), np.uint8)
    fg, nocs = pred.fg_prob.numpy(), pred.nocs.numpy()
    areas = [(w[2] - w[0]) * (w[3] - w[1]) for w in windows]
    for r in np.argsort(areas):
        x0, y0, x1, y1 = [int(v) for v in windows[r]]
        rgb = viz.nocs_to_rgb(nocs[r], fg[r] > fg_threshold)
        m = (fg[r] > fg_threshold).astype(np.uint8)
        rgb = cv2.resize(rgb, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
        m = cv2.resize(m, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST).astype(bool)
        sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        if sx1 <= sx0 or sy1 <= sy0:
            continue
        sub_m = m[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0]
        out[sy0:sy1, sx0:sx1][sub_m] = rgb[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0][sub_m]
    return out
