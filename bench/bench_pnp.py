"""Benchmark of the batched 4-DoF PnP against OpenCV solvePnP (ITERATIVE, 6-DoF) in a per-object loop.

Same correspondences for every solver: KITTI-like cars (tests/pnp_fixtures.py synthetic_problem), K = 1,024 points
per object, 1 px Gaussian noise, 10 % gross outliers (image points moved by 20-100 px). Instances/s
(median of a few runs) and median pose errors (yaw rad, centre m) against the ground truth, for
N = 1, 64, 1,024, 8,192 objects: robust initialization (64 proposals x 16 points x 5 LM steps, then 15
LM iterations) and refinement only (15 LM iterations from a perturbed start: yaw + N(0, 0.1) rad,
centre x (1 + N(0, 0.05)), as a base detector would give). OpenCV runs on 200 objects and is
extrapolated per object. 2 threads.

    .venv/bin/python bench/bench_pnp.py [--quick]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from neurocs.geometry.pnp import solve_pnp_4dof

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from pnp_fixtures import synthetic_problem  # noqa: E402 -- the PnP test fixtures


def _errors(yaw, t, pr, idx=slice(None)):
    dyaw = np.abs((np.asarray(yaw, np.float64) - pr.yaw[idx] + np.pi) % (2 * np.pi) - np.pi)
    dt = np.linalg.norm(np.asarray(t, np.float64) - pr.t[idx], axis=-1)
    return float(np.median(dyaw)), float(np.median(dt))


def _time(fn, repeats):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def opencv_loop(pr, n):
    """cv2.solvePnP ITERATIVE per object on pixel coordinates; yaw from R, centre = tvec - b."""
    uv = pr.p_norm[:n] @ pr.K[:2, :2].T + pr.K[:2, 2]
    yaw, t = np.zeros(n), np.zeros((n, 3))
    dist = np.zeros(5)
    for i in range(n):
        ok, rvec, tvec = cv2.solvePnP(pr.x_obj[i], uv[i], pr.K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        R, _ = cv2.Rodrigues(rvec)
        yaw[i] = np.arctan2(R[0, 2], R[0, 0])
        t[i] = tvec[:, 0] - pr.b
    return yaw, t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="smaller N set (1, 64, 1024)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    try:
        import numba
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
    except ImportError:
        pass
    K = 1024
    Ns = [1, 64, 1024] if args.quick else [1, 64, 1024, 8192]
    pr = synthetic_problem(max(Ns), K, seed=0, noise_px=1.0, outlier_frac=0.1)
    rng = np.random.default_rng(1)
    init_yaw = pr.yaw + rng.normal(0, 0.1, len(pr.yaw))
    init_t = pr.t * (1 + rng.normal(0, 0.05, (len(pr.yaw), 1)))
    x = torch.from_numpy(pr.x_obj)
    p = torch.from_numpy(pr.p_norm)
    w = torch.ones(x.shape[:2], dtype=torch.float64)
    b = torch.from_numpy(pr.b)

    # warm-up (numba compilation / caches)
    solve_pnp_4dof(x[:2], p[:2], w[:2], b, generator=torch.Generator().manual_seed(0))
    solve_pnp_4dof(x[:2], p[:2], w[:2], b, init_yaw=torch.from_numpy(init_yaw[:2]), init_t=torch.from_numpy(init_t[:2]))

    n_cv = 200
    dt_cv, (yaw_cv, t_cv) = _time(lambda: opencv_loop(pr, n_cv), 3)
    cv_rate = n_cv / dt_cv
    e_cv = _errors(yaw_cv, t_cv, pr, slice(0, n_cv))

    # OpenCV is a plain least-squares solver: also show it on outlier-free objects (same generator)
    pr_clean = synthetic_problem(n_cv, K, seed=0, noise_px=1.0, outlier_frac=0.0)
    dt_cv0, (yaw_cv0, t_cv0) = _time(lambda: opencv_loop(pr_clean, n_cv), 1)
    rows = [("opencv ITERATIVE loop (6-DoF)", f"{n_cv} (extrap.)", cv_rate, *e_cv),
            ("opencv, outlier-free objects", f"{n_cv} (extrap.)", n_cv / dt_cv0,
             *_errors(yaw_cv0, t_cv0, pr_clean))]
    rates = {}
    for mode in ("robust", "refine"):
        for backend in ("numba", "torch"):
            for N in Ns:
                if backend == "torch" and (N > 1024 or (mode == "robust" and N > 64)):
                    continue   # the torch CPU path is the slow, CUDA-oriented one: keep the run short
                sl = slice(0, N)
                kw = dict(backend=backend)
                if mode == "refine":
                    kw.update(init_yaw=torch.from_numpy(init_yaw[sl]), init_t=torch.from_numpy(init_t[sl]))
                else:
                    kw.update(generator=torch.Generator().manual_seed(0))
                reps = 5 if N <= 64 else (3 if N <= 1024 else 1)
                dt, res = _time(lambda: solve_pnp_4dof(x[sl], p[sl], w[sl], b, **kw), reps)
                rate = N / dt
                rates[(mode, backend, N)] = rate
                rows.append((f"pnp {mode:6s} {backend} float64", str(N), rate, *_errors(res.yaw, res.t, pr, sl)))

    print(f"K = {K} points/object, 1 px noise, 10 % outliers, torch threads = {torch.get_num_threads()}")
    print(f"{'solver':34s} {'N':>14s} {'objects/s':>12s} {'med yaw err':>12s} {'med centre err':>15s}")
    for name, n, rate, ey, et in rows:
        print(f"{name:34s} {n:>14s} {rate:12.0f} {ey:12.5f} {et:13.4f} m")
    for mode in ("robust", "refine"):
        r = rates.get((mode, "numba", 1024))
        if r is not None:
            print(f"ratio at N = 1,024 ({mode}, numba) vs OpenCV loop: {r / cv_rate:.1f}x")


if __name__ == "__main__":
    main()
