"""Benchmark of the synthetic world generator: frames/s and rays/s (camera, shadow, Lidar and amodal rays).

    .venv/bin/python bench/bench_synth.py [--frames 20] [--workers 2]

Also prints the single-process per-stage split of one frame (process CPU time)."""
from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from neurocs.configs.synth import SynthConfig
from neurocs.synth import generate_world


def stage_split(cfg: SynthConfig, index: int = 0) -> dict:
    from neurocs.synth import render as R
    from neurocs.synth.calib import kitti_calib, lidar_pose
    from neurocs.synth.scene import sample_layout
    from neurocs.synth.world import _pixel_rays
    c = kitti_calib()
    o, d = _pixel_rays()
    pt = time.process_time
    t = {}
    t0 = pt()
    lay = sample_layout(cfg, np.random.default_rng([cfg.seed, index, 1]), c.P2)
    sc, g = R.build_scene(lay.objects)
    t["layout+meshes"] = pt() - t0
    t0 = pt()
    cam = R.render_camera(lay, sc, g, o, d, np.random.default_rng(0), cfg.image_noise_std, cfg.image_blur_sigma)
    t["camera"] = pt() - t0
    t0 = pt()
    ld = R.lidar_dirs(cfg.lidar_beams, cfg.lidar_elev_min, cfg.lidar_elev_max, cfg.lidar_az_step, cfg.lidar_az_half_fov)
    R.render_lidar(lay, sc, g, lidar_pose(c), ld, cfg, np.random.default_rng(0))
    t["lidar"] = pt() - t0
    t0 = pt()
    R.depth_completion(cam.depth, cfg, np.random.default_rng(0))
    t["completion"] = pt() - t0
    return t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    cfg = SynthConfig(frames=args.frames, workers=args.workers)
    split = stage_split(cfg)
    print("one frame, single process (CPU s):", {k: round(v, 3) for k, v in split.items()})
    tmp = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    try:
        t0 = time.perf_counter()
        generate_world(cfg, tmp / "world", progress=False)
        dt = time.perf_counter() - t0
        meta = json.loads((tmp / "world" / "world.json").read_text())
        print(f"generate_world: {args.frames} frames, {args.workers} workers: {dt:.2f} s = "
              f"{args.frames / dt:.2f} frames/s, {meta['rays'] / dt / 1e6:.2f} M rays/s "
              f"({meta['rays'] / args.frames / 1e6:.2f} M rays/frame); "
              f"200-frame default world ~ {200 / (args.frames / dt):.0f} s")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
