"""Stage-3 benchmark: training crops/s and data-wait fraction, inference crops/s.

Default config (ResNet-18, 64^2 crops, batch 32, score head with the PnP in the loop), bf16 on / off.
Data: the analytic box world of tests/box_world.py at KITTI's image size (1242 x 375), or, with
``--world``/``--labels``, a generated synthetic world and a label file (e.g. of stage 2).

    .venv/bin/python bench/bench_stage3.py [--steps 8] [--threads 2]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from neurocs.run.config import load_config  # noqa: E402
from stage3_student.data import BatchLoader, CropParams, ImageCache, LabelSet  # noqa: E402
from stage3_student.driver import build_student, compute_losses, pnp_options  # noqa: E402
from stage3_student.losses import pnp_on_batch  # noqa: E402


def make_data(tmp: Path, frames: int):
    from box_world import write_label_h5, write_world
    world = write_world(tmp, frames, cars_per_frame=5, width=1242, height=375, f=721.5, seed=0)
    write_label_h5(tmp / "labels_train.h5", tmp, world, sorted(world), "train", map_size=64)
    return tmp / "labels_train.h5", tmp / "training" / "image_2"


def bench_train(sec, labels, images, steps: int, prefetch: int):
    torch.manual_seed(0)
    m = build_student(sec).to(memory_format=torch.channels_last).train()
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    rng, gen, opts = np.random.default_rng(0), torch.Generator().manual_seed(0), pnp_options(sec)
    params = CropParams.from_config(sec, augment=True)
    n_needed = (steps + 2) * sec.batch_size
    idx = np.resize(np.arange(len(labels)), n_needed)
    loader = BatchLoader(images, labels, params, sec.batch_size, seed=0, epoch=0, indices=idx, prefetch=prefetch)
    t_pnp = 0.0
    it = iter(loader)
    for k in range(steps + 2):
        if k == 2:                         # two warm-up steps (numba cache load, oneDNN primitives)
            loader.wait_s, t0, t_pnp = 0.0, time.perf_counter(), 0.0
        b = next(it)
        terms, pred = compute_losses(m, b, sec, rng, gen, opts)
        opt.zero_grad(set_to_none=True)
        terms.total.backward()
        opt.step()
        tp = time.perf_counter()
        pnp_on_batch(pred, b, sec.size_noise, rng, opts, gen)   # timed separately (a second solve)
        t_pnp += time.perf_counter() - tp
    dt = time.perf_counter() - t0 - t_pnp
    return steps * sec.batch_size / dt, loader.wait_s / dt, t_pnp / steps


def bench_data(sec, labels, images, batches: int):
    params = CropParams.from_config(sec, augment=True)
    idx = np.resize(np.arange(len(labels)), batches * sec.batch_size)
    loader = BatchLoader(images, labels, params, sec.batch_size, indices=idx, prefetch=0)
    t0 = time.perf_counter()
    for _ in loader:
        pass
    return batches * sec.batch_size / (time.perf_counter() - t0)


@torch.no_grad()
def bench_infer(sec, labels, images, reps: int, tta: bool, batch: int = 64):
    m = build_student(sec).to(memory_format=torch.channels_last).eval()
    b = next(iter(BatchLoader(images, labels, CropParams.from_config(sec, False), batch, augment=False, prefetch=0)))
    m.predict(b.crops, tta_flip=tta)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        m.predict(b.crops, tta_flip=tta)
        ts.append(time.perf_counter() - t0)
    return len(b) / float(np.median(ts))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--labels", type=Path, default=None, help="label HDF5 (default: analytic box world)")
    ap.add_argument("--images", type=Path, default=None, help="image folder of --labels")
    ap.add_argument("--set", action="append", default=[], help="config override, e.g. stage3.crop_size=128")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as td:
        t0 = time.perf_counter()
        if a.labels is None:
            lab_path, img_dir = make_data(Path(td), a.frames)
        else:
            lab_path, img_dir = a.labels, a.images
        labels = LabelSet.load(lab_path)
        images = ImageCache(img_dir, labels.frame_id)
        print(f"data: {len(labels)} instances, {len(images.images)} images ({images.nbytes / 1e6:.0f} MB) "
              f"in {time.perf_counter() - t0:.1f} s; torch threads {torch.get_num_threads()}")
        base = load_config(None, a.set).stage3
        print(f"config: {base.backbone}, crop {base.crop_size}, batch {base.batch_size}, score_head {base.score_head}")
        print(f"crop building alone (1 thread, synchronous): {bench_data(base, labels, images, 4):.0f} crops/s")
        for bf in (True, False):
            sec = load_config(None, a.set + [f"stage3.bf16={str(bf).lower()}"]).stage3
            for pf in (2, 0):
                cps, wait, tpnp = bench_train(sec, labels, images, a.steps, pf)
                print(f"train bf16={bf!s:5} prefetch={pf}: {cps:6.1f} crops/s, data wait {100 * wait:4.1f} % of a step, "
                      f"PnP-in-loop {1000 * tpnp:.0f} ms/batch")
            for tta in (False, True):
                print(f"infer bf16={bf!s:5} tta={tta!s:5}: {bench_infer(sec, labels, images, 5, tta):6.1f} crops/s")


if __name__ == "__main__":
    main()
