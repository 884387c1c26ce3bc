"""Simulated monocular base detector (a DID-M3D stand-in) writing KITTI result files.

Its error budget is calibrated to published figures of real monocular detectors on KITTI val (each
parameter's source is named in :class:`neurocs.configs.synth.DetectorNoiseConfig`; ``bench/bench_detector_budget.py``
prints ours next to them). Noise model, per ground-truth ``Car`` row of a frame:

* **Miss**: cars whose 2D box is lower than ``min_height_px`` are never detected; otherwise detected with
  probability ``detect_prob * (1 - miss_occ_slope * occ) * (1 - miss_trunc_slope * trunc) *
  exp(-z / miss_depth_scale)``.
* **2D box**: each edge moves by ``N(0, box2d_jitter * box size)`` (clipped to the image).
* **Size**: ``h, w, l`` each multiplied by ``exp(N(0, size_rel_std_<h|w|l>))``.
* **Direct depth**: ``z' = z * (1 + depth_bias_rel) + s * N(0, 1)`` with ``s = (depth_abs_std + depth_rel_std * z
  + depth_quad_std * z^2) * (1 + depth_occ_slope * occ + depth_trunc_slope * trunc)``, times ``depth_tail_scale``
  with probability ``depth_tail_prob`` (a scale mixture: real depth errors are peaked with heavy tails, and
  carried by the occluded and truncated cars).
* **Projected 3D centre**: the GT projected centre moved by ``N(0, c)`` pixels in u and v, with
  ``c = (center_px_std + center_box_frac * sqrt(box width * box height)) * (1 + center_occ_slope * occ +
  center_trunc_slope * trunc)``; the 3D centre is back-projected from it at depth z', so x and y follow both errors, as a
  real monocular detector's do. The location written is the bottom centre of the box with the noisy height.
* **Yaw**: ``ry + N(0, yaw_std)``; with probability ``yaw_flip_prob`` a further ``+ pi``; with
  probability ``yaw_outlier_prob`` a uniform random yaw instead. ``alpha`` is recomputed from ``ry``.
* **Score**: the detector does not know its realized error, only what makes a car hard: its quality
  estimate is ``r = (1 - score_error_weight) * 0.8 * s / z + score_error_weight * |z' - z| / z`` (0.8 s is the
  expected |error| of the depth's core), ``q = exp(-0.5 (r / score_depth_sigma)^2) * (1 - 0.4 [yaw error > 0.5]
  * score_error_weight)``, score = ``clip(0.25 + 0.7 q - 0.1 occ - 0.3 trunc + N(0, score_noise), score_floor, 1)``.
* **Train-split optimism**: on the frames of the train split (the frames a real detector was trained on)
  every continuous error above and the miss, flip and outlier rates are scaled by ``train_noise_factor``.
* **False positives**: ``Poisson(fp_per_frame)`` boxes per frame, car-sized, on the road plane at a random
  depth in 5-50 m and a random image column, scores uniform in ``[0.05, fp_score_max]``.

Results are written to ``<out>/<split>/NNNNNN.txt`` (16 columns, empty file when none) with
``<out>/detector.json`` (the detector's config and :func:`detector_identity`) written last; the truncation
and occlusion columns are 0, as real detectors (DID-M3D) write them. The world generator writes the world's
own detections to ``<root>/detections/``; :func:`ensure_detections` adds those of another detector config
beside them (``<root>/detections-<identity>/``) without touching the world.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import asdict
from pathlib import Path

import numpy as np

from neurocs import geometry as G
from neurocs.data import kitti as K
from neurocs.utils.atomic import atomic_write_text
from neurocs.configs.synth import DetectorNoiseConfig, SynthConfig
from neurocs.synth.calib import IMAGE_H, IMAGE_W, kitti_calib
from neurocs.synth.identity import world_identity

DETECTOR_VERSION = "det-2"   # bump when the noise model's code changes what it writes
DETECTOR_FILE = "detector.json"


def detector_identity(cfg: SynthConfig) -> str:
    """Stable hash of what the simulated detections depend on: the world (its identity), the detector's
    config and the model's version. Changes only when the detections' files would change."""
    s = json.dumps({"version": DETECTOR_VERSION, "world": world_identity(cfg), "detector": asdict(cfg.detector)},
                   sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(s.encode()).hexdigest()[:16]


def detect_frame(gt: K.Labels, P2: np.ndarray, cfg: DetectorNoiseConfig, rng: np.random.Generator,
                 camera_height: float = 1.65, noise_factor: float = 1.0) -> K.Labels:
    """Simulated detections of one frame from its GT labels (only ``Car`` rows are detected).
    ``noise_factor`` scales every error and the miss / flip / outlier rates (the train split's optimism)."""
    out = dict(type=[], truncated=[], occluded=[], alpha=[], bbox=[], dims=[], loc=[], ry=[], score=[])
    K2, b = G.split_p2(P2)
    f = float(noise_factor)
    size_std = np.array([cfg.size_rel_std_h, cfg.size_rel_std_w, cfg.size_rel_std_l])
    for i in np.flatnonzero(gt.type == "Car"):
        # draw every random number of a car unconditionally so that changing one noise level does not
        # reshuffle the others
        r = rng.random(6)
        nrm = rng.standard_normal(12)
        x1, y1, x2, y2 = gt.bbox[i]
        bw, bh = x2 - x1, y2 - y1
        z = gt.loc[i, 2]
        occ = int(max(gt.occluded[i], 0))
        trunc = float(gt.truncated[i])
        p = cfg.detect_prob * (1 - cfg.miss_occ_slope * occ) * (1 - cfg.miss_trunc_slope * trunc)
        p *= np.exp(-z / cfg.miss_depth_scale)
        p = 1 - f * (1 - p)
        if bh < cfg.min_height_px or r[0] >= p:
            continue
        box = np.array([x1 + nrm[0] * f * cfg.box2d_jitter * bw, y1 + nrm[1] * f * cfg.box2d_jitter * bh,
                        x2 + nrm[2] * f * cfg.box2d_jitter * bw, y2 + nrm[3] * f * cfg.box2d_jitter * bh])
        box[[0, 2]] = np.clip(np.sort(box[[0, 2]]), 0, IMAGE_W - 1)
        box[[1, 3]] = np.clip(np.sort(box[[1, 3]]), 0, IMAGE_H - 1)
        dims = gt.dims[i] * np.exp(f * size_std * nrm[4:7])
        centre = G.bottom_center_to_center(gt.loc[i], gt.dims[i])
        uv, _ = G.project_rect_to_image(centre, P2)
        c_px = cfg.center_px_std + cfg.center_box_frac * np.sqrt(max(bw, 1.0) * max(bh, 1.0))
        c_px *= 1 + cfg.center_occ_slope * occ + cfg.center_trunc_slope * trunc
        uv = uv + f * c_px * nrm[7:9]
        std = cfg.depth_abs_std + cfg.depth_rel_std * z + cfg.depth_quad_std * z * z
        std *= 1 + cfg.depth_occ_slope * occ + cfg.depth_trunc_slope * trunc
        tail = cfg.depth_tail_scale if r[3] < f * cfg.depth_tail_prob else 1.0
        zc = centre[2] * (1 + cfg.depth_bias_rel) + f * std * tail * nrm[9]
        zc = max(zc, 1.0)
        # back-project (u, v) at depth zc through P2 = K [I | b]: X + b = zc' K^-1 [u, v, 1]
        n = G.image_to_normalized(uv, K2)
        zp = zc + b[2]
        c_new = np.array([n[0] * zp, n[1] * zp, zp]) - b
        yaw = gt.ry[i] + f * cfg.yaw_std * nrm[10]
        if r[1] < f * cfg.yaw_flip_prob:
            yaw += np.pi
        u_yaw = rng.uniform(-np.pi, np.pi)  # drawn always: keeps the stream aligned
        if r[2] < f * cfg.yaw_outlier_prob:
            yaw = u_yaw
        yaw = float(G.wrap_angle(yaw))
        loc = G.center_to_bottom_center(c_new, dims)
        rel = abs(zc - centre[2]) / max(centre[2], 1e-6)
        yaw_err = abs(float(G.wrap_angle(yaw - gt.ry[i])))
        w = cfg.score_error_weight
        est = (1 - w) * 0.8 * std / max(z, 1e-6) + w * rel   # what the detector "knows" of its depth error
        q = np.exp(-0.5 * (est / cfg.score_depth_sigma) ** 2) * (1 - 0.4 * w * (yaw_err > 0.5))
        score = float(np.clip(0.25 + 0.7 * q - 0.1 * occ - 0.3 * trunc + cfg.score_noise * nrm[11],
                              cfg.score_floor, 1))
        for k, v in (("type", "Car"), ("truncated", 0.0), ("occluded", 0),  # as real detectors write them
                     ("alpha", float(G.alpha_from_ry(yaw, loc[0], loc[2]))), ("bbox", box), ("dims", dims),
                     ("loc", loc), ("ry", yaw), ("score", score)):
            out[k].append(v)
    for _ in range(rng.poisson(cfg.fp_per_frame * f)):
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


def simulate_detections(cfg: SynthConfig, root: Path, out_dir: Path) -> None:
    """Write ``out_dir/{train,val}/NNNNNN.txt`` from ``root/training/label_2`` and the splits, then
    ``out_dir/detector.json`` (config and identity) last. The train split's frames get the detector's
    train-split optimism (``train_noise_factor``)."""
    root, out_dir = Path(root), Path(out_dir)
    P2 = kitti_calib().P2
    for split in ("train", "val"):
        ids = K.read_split(root / "ImageSets" / f"{split}.txt")
        factor = cfg.detector.train_noise_factor if split == "train" else 1.0
        for fid in ids:
            gt = K.read_label(root / "training" / "label_2" / f"{fid}.txt")
            rng = np.random.default_rng([cfg.seed + cfg.detector.seed_offset, int(fid)])
            det = detect_frame(gt, P2, cfg.detector, rng, cfg.camera_height, factor)
            K.write_label(out_dir / split / f"{fid}.txt", det, with_score=True)
    atomic_write_text(out_dir / DETECTOR_FILE, json.dumps(
        {"identity": detector_identity(cfg), "version": DETECTOR_VERSION, "detector": asdict(cfg.detector),
         "train_split_noise_factor": cfg.detector.train_noise_factor}, indent=1, sort_keys=True) + "\n")


def _identity_of(folder: Path) -> str | None:
    try:
        return json.loads((folder / DETECTOR_FILE).read_text()).get("identity")
    except (OSError, ValueError, AttributeError):
        return None


def ensure_detections(cfg: SynthConfig, root: Path) -> Path:
    """The folder of this detector config's results on the world at ``root``: ``root/detections`` when the
    world was generated with it, else ``root/detections-<identity>``, simulated now when missing (built in a
    ``.partial`` sibling and renamed when complete, so a killed run never leaves a folder that looks done)."""
    root = Path(root)
    ident = detector_identity(cfg)
    for folder in (root / "detections", root / f"detections-{ident}"):
        if _identity_of(folder) == ident:
            return folder
    out = root / f"detections-{ident}"
    part = root / f".detections-{ident}.partial{os.getpid()}"
    if part.exists():
        shutil.rmtree(part)
    try:
        simulate_detections(cfg, root, part)
        if out.exists():            # a folder without a valid detector.json: never trusted, replaced
            shutil.rmtree(out)
        os.replace(part, out)
    finally:
        if part.exists():
            shutil.rmtree(part, ignore_errors=True)
    return out
