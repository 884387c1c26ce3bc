"""Stage-2 benchmark: label instances rendered + written per second, and random-instance read throughput.

    .venv/bin/python bench/bench_stage2.py                 # < 2 min on 2 cores

Uses a small synthetic world (generated once into --world, default /tmp/neurocs_bench_world) and a
randomly initialised stage-1 ShapeModel with the default stage-1 architecture (or --model PATH, a
stage-1 model.pt: a trained density makes the early ray stop realistic). Prints (1) the end-to-end write
rate of ``write_label_file`` (frame loading, encoder, rendering, HDF5 writes) at the default map size /
samples / batch, the previous release's torch renderer (``kernels="torch"``) and the fused one (with the
default shortcuts) side by side, (2) the rendering part alone, interleaved (A B C A B C ..., medians):
torch, fused with every sample, fused with the shortcuts, their ratios, rendered pixels/s and samples/s
against what the decoders' FLOPs allow at the float32 matmul rate measured in the same run, and (3)
random ``read_instance`` throughput of the written file (cold-ish: a fresh h5py handle).
"""
from __future__ import annotations

import os

os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from neurocs.data import labels_h5  # noqa: E402
from neurocs.configs.stage1 import Stage1Config  # noqa: E402
from neurocs.configs.stage2 import Stage2Config  # noqa: E402
from neurocs.configs.synth import SynthConfig  # noqa: E402
from neurocs.data.dataset import KittiDataset  # noqa: E402
from stage2_labels.render_labels import LabelJob, render_views, write_label_file  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))      # bench_stage1's timing helpers


def world(path: Path, frames: int) -> Path:
    from neurocs.synth import generate_world
    if not (path / "world.json").exists():
        print(f"generating a {frames}-frame synthetic world in {path} ...")
        generate_world(dataclasses.replace(SynthConfig(), frames=frames, val_fraction=0.0, workers=2), path,
                       progress=False)
    return path


def model_from(args):
    if args.model:
        from stage1_shape.checkpoint import load_shape_model
        m, meta = load_shape_model(args.model, "cpu")
        return m, int(meta.get("crop_size", m.crop_size))
    from stage1_shape.model import ShapeModel
    c = Stage1Config()
    torch.manual_seed(0)
    m = ShapeModel(levels=c.levels, feat_dim=c.feat_dim, num_bases=c.num_bases, hidden=c.hidden,
                   crop_size=c.crop_size, deform=c.deform).eval()
    return m, c.crop_size


def main():
    s2 = Stage2Config()
    ap = argparse.ArgumentParser()
    ap.add_argument("--world", default="/tmp/neurocs_bench_world")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--model", default="")
    ap.add_argument("--map-size", type=int, default=s2.map_size)
    ap.add_argument("--n-samples", type=int, default=s2.n_samples)
    ap.add_argument("--batch", type=int, default=s2.batch_instances)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reads", type=int, default=2000)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    root = world(Path(args.world), args.frames)
    ds = KittiDataset(root, "train", load_lidar=False, load_depth=False, synthetic=False)
    model, crop = model_from(args)
    n = len(ds.instance_refs())
    print(f"world {root}: {len(ds)} frames, {n} instances; map {args.map_size}^2, {args.n_samples} samples/ray, "
          f"batch {args.batch}, {torch.get_num_threads()} threads")

    shortcuts = dict(stop_transmittance=s2.stop_transmittance, color_min_weight=s2.color_min_weight)
    with tempfile.TemporaryDirectory() as tmp:
        print("\n== write_label_file (load frames + encode + render + HDF5), previous release vs this one ==")
        rates = {}
        for name, kern, kw in (("torch (previous)", "torch", {}), ("fused + shortcuts", "auto", shortcuts)):
            model.kernels = kern
            path = Path(tmp) / f"labels_train_{kern}.h5"
            with torch.inference_mode():
                job = LabelJob(map_size=args.map_size, box_enlarge=s2.box_enlarge, encoder_enlarge=s2.box_enlarge,
                               crop_size=crop, n_samples=args.n_samples, batch_instances=args.batch,
                               compression_level=s2.compression_level, **kw)
                st = write_label_file(path, ds, model, job, split="train", stage1_key="bench", config_yaml="bench\n",
                                      progress=False)
            rates[kern] = st.num_instances / st.seconds
            print(f"  {name:18s} {st.num_instances} instances in {st.seconds:.2f} s: {rates[kern]:.1f} inst/s"
                  f"  ({st.num_instances * args.map_size ** 2 / st.seconds / 1e3:.1f} k rendered pixels/s); "
                  f"file {path.stat().st_size / 1e6:.2f} MB ({path.stat().st_size / max(n, 1) / 1e3:.1f} kB/inst)")
        print(f"  -> new / old: {rates['auto'] / rates['torch']:.2f}x (one run each, not interleaved)")

        # rendering alone, on one batch of views, interleaved
        from bench_stage1 import _interleaved, matmul_rate
        fr = [ds.frame(fid) for fid in ds.frame_ids[:4]]
        views = [v for f in fr for v in ds.frame_instances(f, s2.box_enlarge)][: args.batch]

        def rv(kern, kw):
            model.kernels = kern
            with torch.inference_mode():
                render_views(model, views, views, args.map_size, crop, args.n_samples, **kw)
        rate = matmul_rate()
        t = _interleaved({"torch": lambda: rv("torch", {}), "fused": lambda: rv("auto", {}),
                          "fused + shortcuts": lambda: rv("auto", shortcuts)}, 3)
        model.kernels = "auto"
        H, D = model.density_mlp[0].out_features, model.density_mlp[0].in_features
        flop = 2 * (D * H + H + 2 * D * H + 3 * H)           # decoders' multiply-adds per sample (both MLPs)
        px = len(views) * args.map_size ** 2
        print(f"== render_views alone, {len(views)} instances x {args.map_size}^2 pixels x {args.n_samples} samples, "
              f"interleaved x3 (float32 matmul {rate:.0f} GFLOP/s this run: {rate * 1e9 / flop / 1e6:.0f} M samples/s "
              f"of decoder FLOPs) ==")
        for k, v in t.items():
            print(f"  {k:18s} {len(views) / v:6.1f} inst/s  {px / v / 1e3:7.1f} k pixels/s  "
                  f"{px * args.n_samples / v / 1e6:6.2f} M samples/s (all samples counted)  "
                  f"-> {t['torch'] / v:.2f}x the torch renderer")

        rng = np.random.default_rng(0)
        with labels_h5.open_label_file(path) as f:
            idx = rng.integers(0, n, args.reads)
            t0 = time.perf_counter()
            for i in idx:
                labels_h5.read_instance(f, int(i))
            t = time.perf_counter() - t0
        print(f"== random read_instance ==\n  {args.reads} reads in {t:.2f} s: {args.reads / t:.0f} inst/s")


if __name__ == "__main__":
    main()
