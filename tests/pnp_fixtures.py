"""Synthetic KITTI-like PnP problems (:func:`synthetic_problem`) for the PnP tests and benchmarks
(``bench/bench_pnp.py``, ``scripts/gpu_check.py`` put this folder on their path)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from neurocs.geometry import split_p2, yaw_to_rotation

__all__ = ["KITTI_P2", "SyntheticPnP", "synthetic_problem"]

KITTI_P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728],
                     [0.0, 721.5377, 172.854, 0.2163791],
                     [0.0, 0.0, 1.0, 0.002745884]])   # KITTI object calib, camera 2


@dataclass
class SyntheticPnP:
    """Synthetic correspondences (see :func:`synthetic_problem`); numpy float64."""
    x_obj: np.ndarray     # [N, K, 3] object frame metres (outliers: a wrong point inside the box)
    p_norm: np.ndarray    # [N, K, 2] normalized image points (with noise)
    yaw: np.ndarray       # [N] true yaw
    t: np.ndarray         # [N, 3] true box centre, camera frame
    lhw: np.ndarray       # [N, 3] box size (l, h, w)
    b: np.ndarray         # [3] camera-2 offset
    K: np.ndarray         # [3, 3] intrinsics
    outlier: np.ndarray   # [N, K] bool


def synthetic_problem(N: int, K: int, *, seed: int = 0, noise_px: float = 0.0, outlier_frac: float = 0.0,
                      outlier_mode: str = "image", depth_range=(5.0, 60.0),
                      P2: np.ndarray = KITTI_P2) -> SyntheticPnP:
    """KITTI-like cars: yaw ~ U[-pi, pi), depth ~ U(depth_range), centre x/z ~ U[-0.6, 0.6], centre
    y ~ 1.65 - h/2 + N(0, 0.1) m, l ~ U[3.5, 4.8], h ~ U[1.4, 1.7], w ~ U[1.5, 1.9]. Points uniform on
    the box faces visible from camera 2 (area weighted), projected with P2 = K [I | b], plus isotropic
    Gaussian pixel noise (noise_px) in normalized units (/ f). A fraction outlier_frac of the points is
    corrupted: outlier_mode "image" moves the image point by 20-100 px in a random direction (a gross
    outlier); "nocs" replaces the 3D point by a uniform random point inside the box (a wrong NOCS, which
    is a coherent, milder error that biases any robust M-estimator towards the box centre)."""
    rng = np.random.default_rng(seed)
    Kmat, b = split_p2(P2)
    yaw = rng.uniform(-np.pi, np.pi, N)
    z = rng.uniform(*depth_range, N)
    lhw = np.stack([rng.uniform(3.5, 4.8, N), rng.uniform(1.4, 1.7, N), rng.uniform(1.5, 1.9, N)], -1)
    t = np.stack([z * rng.uniform(-0.6, 0.6, N), 1.65 - lhw[:, 1] / 2 + rng.normal(0, 0.1, N), z], -1)
    R = yaw_to_rotation(yaw)                                            # [N, 3, 3]
    cam_obj = np.einsum("nji,nj->ni", R, -b[None] - t)                  # camera-2 centre in object frame
    half = lhw / 2
    # faces: axis a, sign sg; visible iff the camera is outside that face's plane
    x = np.zeros((N, K, 3))
    for n in range(N):
        faces, areas = [], []
        for a in range(3):
            for sg in (-1.0, 1.0):
                if sg * cam_obj[n, a] > half[n, a]:
                    o1, o2 = [i for i in range(3) if i != a]
                    faces.append((a, sg, o1, o2))
                    areas.append(4 * half[n, o1] * half[n, o2])
        areas = np.asarray(areas)
        f = rng.choice(len(faces), K, p=areas / areas.sum())
        pts = rng.uniform(-1, 1, (K, 3)) * half[n]
        for i, (a, sg, _, _) in enumerate(faces):
            pts[f == i, a] = sg * half[n, a]
        x[n] = pts
    Xc = np.einsum("nij,nkj->nki", R, x) + t[:, None] + b
    p = Xc[..., :2] / Xc[..., 2:3]
    p = p + rng.normal(0, 1, p.shape) * noise_px / Kmat[0, 0]
    outlier = rng.random((N, K)) < outlier_frac
    if outlier_mode == "nocs":
        wrong = rng.uniform(-0.5, 0.5, (N, K, 3)) * lhw[:, None]
        x = np.where(outlier[..., None], wrong, x)
    elif outlier_mode == "image":
        ang = rng.uniform(-np.pi, np.pi, (N, K))
        rad = rng.uniform(20.0, 100.0, (N, K)) / Kmat[0, 0]
        p = np.where(outlier[..., None], p + rad[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1), p)
    else:
        raise ValueError(f"synthetic_problem: unknown outlier_mode {outlier_mode!r}")
    return SyntheticPnP(x_obj=x, p_norm=p, yaw=yaw, t=t, lhw=lhw, b=b, K=Kmat, outlier=outlier)
