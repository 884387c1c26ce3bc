"""Benchmark of the CPU KITTI evaluator and the rotated-IoU kernels.

Builds a KITTI-val-sized synthetic set in memory (3,769 frames, ~15,000 GT cars plus Vans and DontCare,
~50,000 detections: noisy copies of ~85 % of the cars with depth error growing with distance, and
low-scored false positives), then prints:
* the first-call time (numba compile, or loading from the on-disk cache when it is warm; use
  ``--fresh-cache`` to force a real compile into a temporary cache directory),
* the median wall time of ``evaluate`` (all 4 metrics x 3 difficulties x 2 overlap sets),
* BEV / 3D IoU pairs per second on a dense scene (about half the pairs overlap) and on a sparse one.

    .venv/bin/python bench/bench_eval.py [--repeats 3] [--fresh-cache]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time


def build_set(rng, n_frames=3769, cars_per_frame=4.0, fp_per_frame=9.0):
    import numpy as np

    from neurocs.data.kitti import Labels

    f_cam = 721.5
    gt, dt = {}, {}
    n_gt = n_dt = 0
    for f in range(n_frames):
        n_car = int(rng.poisson(cars_per_frame))
        n_van = int(rng.poisson(0.4))
        n_dc = int(rng.poisson(0.8))
        n = n_car + n_van
        z = rng.uniform(4, 60, n)
        x = rng.uniform(-0.6, 0.6, n) * z
        dims = np.c_[rng.normal(1.53, 0.1, n), rng.normal(1.63, 0.1, n), rng.normal(3.88, 0.3, n)]
        dims[n_car:] *= [1.4, 1.1, 1.3]
        y = rng.normal(1.7, 0.1, n)
        ry = rng.uniform(-np.pi, np.pi, n)
        hpx = f_cam * dims[:, 0] / z
        u = 609 + f_cam * x / z
        v = 173 + f_cam * y / z
        wpx = f_cam * np.maximum(dims[:, 1], dims[:, 2]) / z
        bbox = np.c_[u - wpx / 2, v - hpx, u + wpx / 2, v]
        occ = rng.choice([0, 1, 2, 3], n, p=[0.55, 0.25, 0.15, 0.05])
        trunc = np.clip(rng.exponential(0.08, n), 0, 0.99)
        types = ["Car"] * n_car + ["Van"] * n_van
        alpha = ry - np.arctan2(x, z)
        dcb = np.c_[rng.uniform(0, 1100, n_dc), rng.uniform(150, 200, n_dc)]
        dcb = np.c_[dcb, dcb + rng.uniform(15, 60, (n_dc, 2))]
        g = Labels.from_arrays(types + ["DontCare"] * n_dc, np.r_[trunc, -np.ones(n_dc)], np.r_[occ, -np.ones(n_dc)],
                               np.r_[alpha, -10 * np.ones(n_dc)], np.r_[bbox, dcb], np.r_[dims, -np.ones((n_dc, 3))],
                               np.r_[np.c_[x, y, z], -1000 * np.ones((n_dc, 3))], np.r_[ry, -10 * np.ones(n_dc)])
        # detections: noisy copies (depth error ~ 2 % of z + 0.1 m), and false positives
        keep = np.flatnonzero(rng.uniform(size=n) < 0.85)
        m = len(keep)
        zk = z[keep]
        d_loc = np.c_[x[keep], y[keep], zk] + rng.normal(size=(m, 3)) * np.c_[0.05 + 0.005 * zk, 0.05 + 0.002 * zk,
                                                                                 0.1 + 0.02 * zk]
        d_dims = dims[keep] * rng.normal(1, 0.05, (m, 3))
        d_ry = ry[keep] + rng.normal(0, 0.1, m) + np.pi * (rng.uniform(size=m) < 0.05)
        d_bbox = bbox[keep] + rng.normal(0, 2.0, (m, 4)) * (1 + hpx[keep, None] / 100)
        score = np.clip(rng.normal(0.75, 0.15, m) - 0.004 * zk, 0.01, 1)
        k = int(rng.poisson(fp_per_frame))
        fz = rng.uniform(4, 70, k)
        fx = rng.uniform(-0.6, 0.6, k) * fz
        f_dims = np.c_[rng.normal(1.53, 0.1, k), rng.normal(1.63, 0.1, k), rng.normal(3.88, 0.3, k)]
        fh = f_cam * f_dims[:, 0] / fz
        fu = 609 + f_cam * fx / fz
        fv = 173 + f_cam * 1.7 / fz
        f_bbox = np.c_[fu - fh, fv - fh, fu + fh, fv]
        f_ry = rng.uniform(-np.pi, np.pi, k)
        all_loc = np.r_[d_loc, np.c_[fx, np.full(k, 1.7), fz]]
        all_ry = np.r_[d_ry, f_ry]
        d = Labels.from_arrays(["Car"] * (m + k), np.zeros(m + k), np.zeros(m + k),
                               all_ry - np.arctan2(all_loc[:, 0], all_loc[:, 2]), np.r_[d_bbox, f_bbox],
                               np.r_[d_dims, f_dims], all_loc, all_ry, np.r_[score, rng.uniform(0.01, 0.5, k)])
        key = f"{f:06d}"
        gt[key], dt[key] = g, d
        n_gt += n_car
        n_dt += m + k
    return gt, dt, n_gt, n_dt


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fresh-cache", action="store_true", help="compile into a temporary NUMBA_CACHE_DIR")
    args = ap.parse_args(argv)
    if args.fresh_cache:
        os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="neurocs_numba_")
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

    import numpy as np

    from neurocs.evaluation import evaluate, format_table
    from neurocs.geometry.iou import bev_iou, iou_3d_boxes7

    rng = np.random.default_rng(0)
    t = time.perf_counter()
    gt, dt, n_gt, n_dt = build_set(rng)
    print(f"synthetic set: {len(gt)} frames, {n_gt} GT cars, {n_dt} detections "
          f"(built in {time.perf_counter() - t:.1f} s)")

    small = {k: gt[k] for k in list(gt)[:5]}
    t = time.perf_counter()
    evaluate(small, dt)
    bev_iou(np.zeros((1, 5)) + 1, np.zeros((1, 5)) + 1)
    iou_3d_boxes7(np.ones((1, 7)), np.ones((1, 7)))
    print(f"first call (numba {'compile' if args.fresh_cache else 'compile or cache load'}): "
          f"{time.perf_counter() - t:.2f} s")

    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        res = evaluate(gt, dt)
        times.append(time.perf_counter() - t)
    print(f"evaluate (python protocol, Car, 2 overlap sets): median {np.median(times):.2f} s over "
          f"{args.repeats} runs (min {min(times):.2f} s)")
    print(format_table(res))

    # IoU throughput: dense (boxes in a 6 m x 6 m patch, about half the pairs overlap) and sparse scenes
    def boxes(n, spread):
        return np.c_[rng.uniform(-spread, spread, (n, 2)), rng.normal(3.9, 0.3, n), rng.normal(1.6, 0.1, n),
                     rng.uniform(-np.pi, np.pi, n)]
    for name, spread in (("dense", 3.0), ("sparse", 40.0)):
        a, b = boxes(2000, spread), boxes(2000, spread)
        bev_iou(a[:2], b[:2])
        t = time.perf_counter()
        iou = bev_iou(a, b)
        dtime = time.perf_counter() - t
        a7 = np.c_[a[:, 0], rng.normal(1.7, 0.05, 2000), a[:, 1], rng.normal(1.5, 0.1, 2000), a[:, 3], a[:, 2], a[:, 4]]
        b7 = np.c_[b[:, 0], rng.normal(1.7, 0.05, 2000), b[:, 1], rng.normal(1.5, 0.1, 2000), b[:, 3], b[:, 2], b[:, 4]]
        t = time.perf_counter()
        iou_3d_boxes7(a7, b7)
        d3 = time.perf_counter() - t
        print(f"IoU {name:6s}: {np.mean(iou > 0):5.1%} pairs overlap; BEV {a.shape[0] * b.shape[0] / dtime / 1e6:6.1f} "
              f"M pairs/s, 3D {a.shape[0] * b.shape[0] / d3 / 1e6:6.1f} M pairs/s (1 thread)")


if __name__ == "__main__":
    main()
