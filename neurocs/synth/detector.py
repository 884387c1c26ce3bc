"""Simulated monocular base detector (a DID-M3D stand-in) writing KITTI result files.

Noise model, per ground-truth ``Car`` row of a frame (parameters in DetectorNoiseConfig):

* **Miss**: cars whose 2D box is lower than ``min_height_px`` are never detected; otherwise detected with
  probability ``detect_prob * (1 - miss_occ_slope * occ) * (1 - miss_trunc_slope * trunc) *
  exp(-z / miss_depth_scale)``.
* **2D box**: each edge moves by ``N(0, box2d_jitter * box size)`` (clipped to the image).
* **Size**: ``h, w, l`` each multiplied by ``exp(N(0, size_rel_std))``.
* **Direct depth**: ``z' = z * (1 + depth_bias_rel) + N(0, depth_abs_std + depth_rel_std * z +
  depth_quad_std * z^2)``; the 3D centre is re-projected from the GT projected centre moved by
  ``N(0, center_px_std)`` pixels, at depth z', so x and y follow the depth error as a real monocular
  detector's do. The location written is the bottom centre of the box with the noisy height.
* **Yaw**: ``ry + N(0, yaw_std)``; with probability ``yaw_flip_prob`` a further ``+ pi``; with
  probability ``yaw_outlier_prob`` a uniform random yaw instead. ``alpha`` is recomputed from ``ry``.
* **Score**: ``q = exp(-0.5 (rel. depth error / score_depth_sigma)^2) * (1 - 0.4 [yaw error > 0.5])``,
  score = ``clip(0.25 + 0.7 q - 0.1 occ + N(0, score_noise), score_floor, 1)``: well-localized cars score
  higher, as a detector's confidence tracks its quality.
* **False positives**: ``Poisson(fp_per_frame)`` boxes per frame, car-sized, on the road plane at a random
  depth in 5-50 m and a random image column, scores uniform in ``[0.05, fp_score_max]``.

Results are written to ``<root>/detections/<split>/NNNNNN.txt`` (16 columns, empty file when none);
the truncation and occlusion columns are 0, as real detectors (DID-M3D) write them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from neurocs import geometry as G
from neurocs import kitti as K
from neurocs.configs.synth import DetectorNoiseConfig, SynthConfig
from neurocs.synth.calib import IMAGE_H, IMAGE_W, kitti_calib


def detect_frame(gt: K.Labels, P2: np.ndarray, cfg: DetectorNoiseConfig, rng: np.random.Generator,
                 camera_height: float = 1.65) -> K.Labels:
    """Simulated detections of one frame from its GT labels (only ``Car`` rows are detected)."""
    out = dict(type=[], truncated=[], occluded=[], alpha=[], bbox=[], dims=[], loc=[], ry=[], score=[])
    K2, b = G.split_p2(P2)
    for i in np.flatnonzero(gt.type == "Car"):
        # draw every random number of a car unconditionally so that changing one noise level does not
        # reshuffle the others
        r = rng.random(5)
        nrm = rng.standard_normal(10)
        x1, y1, x2, y2 = gt.bbox[i]
        bw, bh = x2 - x1, y2 - y1
        z = gt.loc[i, 2]
        occ = int(max(gt.occluded[i], 0))
        p = cfg.detect_prob * (1 - cfg.miss_occ_slope * occ) * (1 - cfg.miss_trunc_slope * gt.truncated[i])
        p *= np.exp(-z / cfg.miss_depth_scale)
        if bh < cfg.min_height_px or r[0] >= p:
            continue
        box = np.array([x1 + nrm[0] * cfg.box2d_jitter * bw, y1 + nrm[1] * cfg.box2d_jitter * bh,
                        x2 + nrm[2] * cfg.box2d_jitter * bw, y2 + nrm[3] * cfg.box2d_jitter * bh])
        box[[0, 2]] = np.clip(np.sort(box[[0, 2]]), 0, IMAGE_W - 1)
        box[[1, 3]] = np.clip(np.sort(box[[1, 3]]), 0, IMAGE_H - 1)
        dims = gt.dims[i] * np.exp(cfg.size_rel_std * nrm[4:7])
        centre = G.bottom_center_to_center(gt.loc[i], gt.dims[i])
        uv, _ = G.project_rect_to_image(centre, P2)
        uv = uv + cfg.center_px_std * nrm[7:9]
        std = cfg.depth_abs_std + cfg.depth_rel_std * z + cfg.depth_quad_std * z * z
        zc = centre[2] * (1 + cfg.depth_bias_rel) + std * nrm[9]
        zc = max(zc, 1.0)
        # back-project (u, v) at depth zc through P2 = K [I | b]: X + b = zc' K^-1 [u, v, 1]
        n = G.image_to_normalized(uv, K2)
        zp = zc + b[2]
        c_new = np.array([n[0] * zp, n[1] * zp, zp]) - b
        yaw = gt.ry[i] + cfg.yaw_std * rng.standard_normal()
        if r[1] < cfg.yaw_flip_prob:
            yaw += np.pi
        if r[2] < cfg.yaw_outlier_prob:
            yaw = rng.uniform(-np.pi, np.pi)
        else:
            rng.uniform(-np.pi, np.pi)  # keep the stream aligned
        yaw = float(G.wrap_angle(yaw))
        loc = G.center_to_bottom_center(c_new, dims)
        rel = abs(zc - centre[2]) / max(centre[2], 1e-6)
        yaw_err = abs(float(G.wrap_angle(yaw - gt.ry[i])))
        q = np.exp(-0.5 * (rel / cfg.score_depth_sigma) ** 2) * (1 - 0.4 * (yaw_err > 0.5))
        score = float(np.clip(0.25 + 0.7 * q - 0.1 * occ + cfg.score_noise * rng.standard_normal(), cfg.score_floor, 1))
        for k, v in (("type", "Car"), ("truncated", 0.0), ("occluded", 0),  # as real detectors write them
                     ("alpha", float(G.alpha_from_ry(yaw, loc[0], loc[2]))), ("bbox", box), ("dims", dims),
                     ("loc", loc), ("ry", yaw), ("score", score)):
            out[k].append(v)
    for _ in range(rng.poisson(cfg.fp_per_frame)):
        z = rng.uniform(5, 50)
        u = rng.uniform(0, IMAGE_W - 1)
        dims = np.array([1.52, 1.63, 3.9]) * np.exp(0.08 * rng.standard_normal(3))
        n = G.image_to_normalized(np.array([u, 0.0]), K2)
        loc = np.array([n[0] * z, camera_height, z])
        yaw = rng.uniform(-np.pi, np.pi)
        corners = G.boxes_to_corners_cam(loc, dims, yaw)
        if corners[:, 2].min() < 0.5:
            continue
        box = G.box2d_from_corners(corners, P2, (IMAGE_W, IMAGE_H))
        if box[2] - box[0] < 2 or box[3] - box[1] < 2:
            continue
        for k, v in (("type", "Car"), ("truncated", 0.0), ("occluded", 0), ("alpha", float(G.alpha_from_ry(yaw, loc[0], loc[2]))),
                     ("bbox", box), ("dims", dims), ("loc", loc), ("ry", yaw),
                     ("score", rng.uniform(0.05, cfg.fp_score_max))):
            out[k].append(v)
    if not out["type"]:
        return K.Labels()
    return K.Labels.from_arrays(**out)


def simulate_detections(cfg: SynthConfig, root: Path) -> None:
    """Write ``root/detections/{train,val}/NNNNNN.txt`` from ``root/training/label_2`` and the splits."""
    root = Path(root)
    P2 = kitti_calib().P2
    for split in ("train", "val"):
        ids = K.read_split(root / "ImageSets" / f"{split}.txt")
        for fid in ids:
            gt = K.read_label(root / "training" / "label_2" / f"{fid}.txt")
            rng = np.random.default_rng([cfg.seed + cfg.detector.seed_offset, int(fid)])
            det = detect_frame(gt, P2, cfg.detector, rng, cfg.camera_height)
            K.write_label(root / "detections" / split / f"{fid}.txt", det, with_score=True)
