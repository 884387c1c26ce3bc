"""Dataset-layer benchmark at KITTI's size: the KINS index, instance extraction, and the other per-frame readers.

    .venv/bin/python bench/bench_dataset.py                     # full size: ~3-5 min on 2 cores
    .venv/bin/python bench/bench_dataset.py --images 500        # quick look

Generates (in a temporary folder, removed afterwards unless --keep) a KITTI-layout root with a KINS-format
json of KITTI's counts (7,481 images, 8 annotations each = 59,848 polygon annotations, 6 frames left out,
image ids != frame numbers; ``tests/test_kins_scale.make_kins_root``), then measures, each in a fresh
process so that peak memory (VmHWM) belongs to that phase alone:

1. ``index``   parsing the json into the per-frame index once (seconds, peak and retained RSS);
2. ``frames``  the split-wide mask counts, then ``KittiDataset.frame`` + ``frame_instances`` (lidar and
   depth off: the KINS part) on frames spread over the 7,481-frame split: frames/s, instances/s, peak RSS;
   and the stage-1 bank at configs/kitti.yaml's sizes (64-px crops, <= 64 x 64 rays): bytes per instance;
3. ``legacy``  the old per-frame path (parse the whole json for every frame, as ``read_kins_masks`` did) on
   a few frames: s/frame and peak RSS, for the before/after ratio;
4. ``readers`` the other per-frame readers (velodyne .bin of the real fixture, a full-size depth PNG, a
   result file of a detections folder): each reads only its own frame's file, ms per frame.
Prints one JSON line per phase and a summary.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _gen_module():
    spec = importlib.util.spec_from_file_location("kins_gen", REPO / "tests" / "test_kins_scale.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_mb() -> float:
    """This process's peak RSS (VmHWM: reset by exec, unlike ru_maxrss, which a child started by
    subprocess inherits from its parent on Linux)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _cfg():
    from neurocs.configs.run import DatasetConfig
    return DatasetConfig(kind="kitti", instance_format="kins", depth_dir="")


def phase_index(root: Path, args) -> dict:
    from neurocs.data import kins
    before = _rss_mb()
    t = time.perf_counter()
    idx = kins.load_kins(root / "training" / "kins" / "instances.json")
    dt = time.perf_counter() - t
    return {"phase": "index", "seconds": round(dt, 2), "rss_before_mb": round(before, 1),
            "peak_mb": round(_peak_mb(), 1), "retained_mb": round(_rss_mb() - before, 1), **idx.stats}


def phase_frames(root: Path, args) -> dict:
    import warnings

    from neurocs.data.dataset import KittiDataset
    from stage1_shape import train as T
    before = _rss_mb()
    ds = KittiDataset(root, "all", _cfg(), load_lidar=False, load_depth=False)
    t = time.perf_counter()
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        c = ds.check_masks()
    t_counts = time.perf_counter() - t          # includes parsing the json once
    pick = np.linspace(0, len(ds.frame_ids) - 1, args.frames).round().astype(int)
    fids = [ds.frame_ids[i] for i in pick]
    n_inst = n_vis = 0
    views = []
    t = time.perf_counter()
    for fid in fids:
        f = ds.frame(fid)
        vs = ds.frame_instances(f, 1.1)
        n_inst += len(vs)
        n_vis += sum(int(v.visible.any()) for v in vs)
        if len(views) < args.bank:
            views += [v for v in vs if v.visible.any()]
    dt = time.perf_counter() - t
    # stage-1 bank at configs/kitti.yaml sizes
    t = time.perf_counter()
    recs = [T.extract_instance(v, 64, 64, 40.0, 0) for v in views[: args.bank]]
    recs = [r for r in recs if T.usable(r)]
    t_rec = time.perf_counter() - t
    bank = T.pack_bank(recs, "cpu", use_lidar=False, use_depth=False)
    import torch
    nbytes = sum(v.numel() * v.element_size() for v in vars(bank).values() if isinstance(v, torch.Tensor))
    return {"phase": "frames", "split_frames": len(ds.frame_ids), "mask_counts_s": round(t_counts, 2),
            "rows": c["rows"], "with_mask": c["with_mask"], "no_frame": c["no_frame"], "low_iou": c["low_iou"],
            "no_category": c["no_category"], "frames_timed": len(fids), "frames_per_s": round(len(fids) / dt, 1),
            "instances_per_s": round(n_inst / dt, 1), "instances_with_mask": n_vis,
            "bank_instances": len(recs), "bank_bytes_per_instance": int(nbytes / max(len(recs), 1)),
            "record_ms_per_instance": round(1000 * t_rec / max(len(recs), 1), 2),
            "peak_mb": round(_peak_mb(), 1), "rss_before_mb": round(before, 1)}


def _legacy_read_kins_masks(path, image_id, labels, image_shape):
    """The old path (before neurocs/data/kins.py): parse the whole json, then select by image_id == frame."""
    from neurocs.data import kins
    data = json.loads(Path(path).read_text())
    H, W = image_shape
    anns = [a for a in data.get("annotations", []) if int(a.get("image_id", -1)) == int(image_id)]
    vis = np.zeros((len(labels), H, W), bool)
    if anns:
        for li, a in enumerate(anns[: len(labels)]):
            vis[li] = kins.decode_segmentation(a.get("i_segm", a.get("segmentation")), H, W)
    return vis


def phase_legacy(root: Path, args) -> dict:
    from neurocs.data import kitti
    path = root / "training" / "kins" / "instances.json"
    fids = [f"{i:06d}" for i in np.linspace(0, args.images - 1, args.legacy_frames).round().astype(int)]
    t = time.perf_counter()
    for fid in fids:
        L = kitti.read_label(root / "training" / "label_2" / f"{fid}.txt")
        _legacy_read_kins_masks(path, int(fid), L, (375, 1242))
    dt = time.perf_counter() - t
    return {"phase": "legacy", "frames_timed": len(fids), "s_per_frame": round(dt / len(fids), 2),
            "peak_mb": round(_peak_mb(), 1)}


def phase_readers(root: Path, args) -> dict:
    from neurocs import geometry as geo
    from neurocs.data import kitti
    fx = Path(os.environ.get("NEUROCS_KITTI_FIXTURE", REPO.parent / "shared" / "fixtures" / "kitti_real"))
    out = {"phase": "readers"}
    rng = np.random.default_rng(0)
    tmp = root / "_readers"
    tmp.mkdir(exist_ok=True)
    vel = fx / "training" / "velodyne" / "000000.bin"
    if not vel.exists():                                 # a KITTI-sized scan: 120 k points
        vel = tmp / "000000.bin"
        kitti.write_velodyne(vel, rng.normal(0, 10, (120_000, 4)).astype(np.float32))
    calib = kitti.read_calib(root / "training" / "calib" / "000000.txt")
    d = np.clip(rng.normal(20, 5, (375, 1242)), 0, 80)
    kitti.write_depth_png(tmp / "depth.png", d)
    det = tmp / "det.txt"
    L = kitti.read_label(root / "training" / "label_2" / "000000.txt")
    kitti.write_label(det, L.concatenate([L] * 2), with_score=True)   # ~16 detections
    reps = args.reader_reps

    def timed(fn):
        fn()
        t = time.perf_counter()
        for _ in range(reps):
            fn()
        return round(1000 * (time.perf_counter() - t) / reps, 2)
    out["velodyne_ms"] = timed(lambda: geo.velo_to_rect(kitti.read_velodyne(vel)[:, :3], calib.R0_rect,
                                                        calib.Tr_velo_to_cam))
    out["velodyne_points"] = int(vel.stat().st_size // 16)
    out["depth_png_ms"] = timed(lambda: kitti.read_depth_png(tmp / "depth.png", (375, 1242)))
    out["detections_file_ms"] = timed(lambda: kitti.sanitize_detections(kitti.read_label(det, result=True), det))
    out["label_file_ms"] = timed(lambda: kitti.read_label(root / "training" / "label_2" / "000000.txt"))
    out["image_png_ms"] = timed(lambda: kitti.read_image(root / "training" / "image_2" / "000000.png"))
    return out


PHASES = {"index": phase_index, "frames": phase_frames, "legacy": phase_legacy, "readers": phase_readers}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=7481)
    ap.add_argument("--per-image", type=int, default=8)
    ap.add_argument("--vertices", type=int, default=45, help="polygon vertices per mask (sets the file size)")
    ap.add_argument("--generation", choices=["2019", "2020"], default="2020")
    ap.add_argument("--frames", type=int, default=300, help="frames timed through KittiDataset")
    ap.add_argument("--bank", type=int, default=300, help="instances packed into a stage-1 bank")
    ap.add_argument("--legacy-frames", type=int, default=3)
    ap.add_argument("--reader-reps", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--root", default="", help="an existing generated root (skips generation)")
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--phase", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.phase:
        import cv2
        cv2.setNumThreads(args.threads)
        print(json.dumps(PHASES[args.phase](Path(args.root), args)), flush=True)
        return
    tmp = None
    if args.root:
        root = Path(args.root)
    else:
        tmp = Path(tempfile.mkdtemp(prefix="neurocs_bench_kins_"))
        root = tmp / "kitti"
        t = time.perf_counter()
        truth = _gen_module().make_kins_root(root, args.images, args.per_image, args.generation,
                                             vertices=args.vertices)
        print(json.dumps({"phase": "generate", "seconds": round(time.perf_counter() - t, 1),
                          "json_mb": round(truth["bytes"] / 2**20, 1), **{k: v for k, v in truth.items() if k != "bytes"}}),
              flush=True)
    res = {}
    try:
        for ph in ("index", "frames", "legacy", "readers"):
            cmd = [sys.executable, __file__, "--phase", ph, "--root", str(root)] + \
                  [a for k, v in vars(args).items() if k not in ("phase", "root", "keep")
                   for a in (f"--{k.replace('_', '-')}", str(v))]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": str(args.threads)})
            line = out.stdout.strip().splitlines()[-1]
            print(line, flush=True)
            res[ph] = json.loads(line)
    finally:
        if tmp is not None and not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp is not None:
            print(f"kept {root}")
    f, lg = res["frames"], res["legacy"]
    per_frame_new = 1.0 / f["frames_per_s"]
    print(f"\nKINS index: {res['index']['annotations']} annotations of {res['index']['images']} images parsed once in "
          f"{res['index']['seconds']} s (peak {res['index']['peak_mb']:.0f} MB, retained {res['index']['retained_mb']:.0f} MB)")
    print(f"instance extraction: {f['frames_per_s']} frames/s, {f['instances_per_s']} instances/s over {f['frames_timed']} "
          f"frames of a {f['split_frames']}-frame split (peak RSS {f['peak_mb']:.0f} MB); split-wide mask counts "
          f"{f['mask_counts_s']} s: {f['with_mask']} of {f['rows']} car rows with a mask ({f['no_frame']} no frame, "
          f"{f['low_iou']} low IoU, {f['no_category']} no category)")
    print(f"old path: {lg['s_per_frame']} s/frame (peak {lg['peak_mb']:.0f} MB) -> {lg['s_per_frame'] / per_frame_new:.0f}x "
          f"slower per frame; a {f['split_frames']}-frame pass {lg['s_per_frame'] * f['split_frames'] / 3600:.1f} h vs "
          f"{(res['index']['seconds'] + f['split_frames'] * per_frame_new) / 60:.1f} min")
    print(f"stage-1 bank (64-px crops, <= 64 x 64 rays): {f['bank_bytes_per_instance'] / 2**10:.0f} KiB per instance")
    r = res["readers"]
    print(f"other per-frame readers (ms per frame): velodyne {r['velodyne_ms']} ({r['velodyne_points']} points), "
          f"depth PNG {r['depth_png_ms']}, detections file {r['detections_file_ms']}, label {r['label_file_ms']}, "
          f"image {r['image_png_ms']}")


if __name__ == "__main__":
    main()
