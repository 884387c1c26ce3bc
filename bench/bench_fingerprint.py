"""Cost of the input fingerprints in the cache keys at KITTI's size (docs/DESIGN.md §4).

A KITTI-layout tree of empty files: 7,481 training frames x 6 per-frame folders (image, label, calib,
velodyne, depth, instance masks), the 3,712 / 3,769 train / val lists, a KINS json; then the keys of all four
registered stages with ``configs/kitti.yaml`` (every stage's fingerprints, as ``status`` and ``run`` compute
them), cold (first call after the tree is written) and warm (the stat cache filled), best of 3.

    .venv/bin/python bench/bench_fingerprint.py
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FOLDERS = {"image_2": ".png", "label_2": ".txt", "calib": ".txt", "velodyne": ".bin", "depth_dense": ".png",
           "instance_2": ".png"}


def make_tree(root: Path, n: int = 7481) -> None:
    tr = root / "training"
    for d, ext in FOLDERS.items():
        (tr / d).mkdir(parents=True)
        for i in range(n):
            open(tr / d / f"{i:06d}{ext}", "w").close()
    (tr / "kins").mkdir()
    (tr / "kins" / "instances.json").write_text("{}")
    (root / "ImageSets").mkdir()
    ids = [f"{i:06d}" for i in range(n)]
    (root / "ImageSets" / "train.txt").write_text("\n".join(ids[::2][:3712]) + "\n")
    (root / "ImageSets" / "val.txt").write_text("\n".join(ids[1::2][:3769]) + "\n")
    (root / "detections" / "val").mkdir(parents=True)
    for i in ids[1::2][:3769]:
        open(root / "detections" / "val" / f"{i}.txt", "w").close()


def main() -> None:
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import data_identity, detections_identity, discover_stages, stage_data_inputs, stage_keys
    with tempfile.TemporaryDirectory() as td:
        root = Path(td) / "kitti"
        t0 = time.perf_counter()
        make_tree(root)
        print(f"tree of {7481 * len(FOLDERS) + 3769} empty files written in {time.perf_counter() - t0:.1f} s")
        stages = discover_stages()
        cfg = load_config(REPO / "configs" / "kitti.yaml", [f"dataset.root={root}", "dataset.detections=",
                                                            "dataset.instance_format=png"])
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            inputs = stage_data_inputs(cfg, stages)
            stage_keys(cfg, stages, data_identity(cfg), detections_identity(cfg), inputs)
            times.append(time.perf_counter() - t0)
        n_stat = 7481 * len(FOLDERS) + 3769      # each frame folder listed once, the detections walked once
        print(f"keys of all 4 stages (fingerprints included): first {times[0]:.3f} s, best {min(times):.3f} s "
              f"({n_stat:,} stat calls; inputs per stage: "
              + ", ".join(f"{k} {len(v)}" for k, v in inputs.items()) + ")")


if __name__ == "__main__":
    os.environ.setdefault("NEUROCS_PROGRESS", "lines")
    main()
