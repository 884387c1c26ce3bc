"""Scaling-out benchmark: stage-1 and stage-3 training throughput with 1 and 2 processes (torchrun, DDP, gloo).

Each case runs the real stage code (stage-1 driver, stage-3 ``train_student``) under the real launcher
(``python -m torch.distributed.run --standalone``) and reads rank 0's throughput of the *training loop*
(stage 1: ``train_rays_per_s`` of the global batch; stage 3: ``crops_per_s`` of the last epoch), so
extraction, previews and evaluation are not counted. Cases (threads per process x processes):

    1 x 1   one process, one thread
    2 x 1   one process, two threads (all cores of this machine)
    1 x 2   two DDP processes, one thread each

    .venv/bin/python bench/bench_distributed.py [--steps1 40] [--epochs3 2] [--frames 8]

On this 2-core machine the 1 x 2 case measures the overhead of DDP (gloo all-reduce of every gradient,
per-rank duplicated sampling) against intra-op threading on the same two cores; it says nothing about GPUs
(see the README section "Scaling out and real KITTI" for what is projected there).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))


def _stage1_overrides(steps: int) -> list[str]:
    return ["run.device=cpu", "run.progress=false", f"stage1.steps={steps}", "stage1.log_every=10",
            f"stage1.checkpoint_every={10 * steps}", "stage1.preview_instances=0", "stage1.mesh_instances=0",
            "stage1.eval_instances=1"]


def _stage3_overrides(epochs: int) -> list[str]:
    return ["run.device=cpu", "run.progress=false", f"stage3.epochs={epochs}", "stage3.bf16=false",
            "stage3.batch_size=16", "stage3.prefetch=2", "stage3.val_every=1000"]


def worker(job: dict) -> None:
    """Runs inside torchrun (or alone): one stage's training, rank 0 writes the throughput."""
    import torch

    from neurocs.train import collective as D
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import DataSource, StageContext
    D.apply_threads(int(job["threads"]))          # torch, numba (the PnP in stage 3's step) and OpenCV
    shard = D.init_from_env("cpu")
    cfg = load_config(None, job["overrides"])
    work = Path(job["work"])
    work.mkdir(parents=True, exist_ok=True)
    if job["stage"] == 1:
        from stage1_shape.driver import run
        m = run(StageContext(cfg=cfg, section=cfg.stage1, data=DataSource(Path(job["root"]), Path(job["root"]),
                                                                          "bench", True),
                             inputs={}, work_dir=work, key="bench", device="cpu", progress=False, shard=shard))
        out = {"rays_per_s": m.get("train_rays_per_s"), "train_s": m.get("seconds", {}).get("train")}
    else:
        from stage3_student.data import ImageCache, LabelSet
        from stage3_student.driver import train_student
        L = LabelSet.load(Path(job["labels"]))
        imgs = ImageCache(Path(job["root"]) / "training" / "image_2", L.frame_id)
        res = train_student(cfg.stage3, L, imgs, work, shard=shard)
        out = {"crops_per_s": res.history[-1]["crops_per_s"], "train_s": res.seconds}
    if shard.is_main:
        Path(job["result"]).write_text(json.dumps(out))
    D.barrier(shard)
    if shard.group:
        torch.distributed.destroy_process_group()


def run_case(job: dict, nproc: int, tmp: Path, name: str) -> dict:
    job = dict(job, work=str(tmp / name), result=str(tmp / f"{name}.json"))
    env = dict(os.environ, OMP_NUM_THREADS=str(job["threads"]),
               PYTHONPATH=os.pathsep.join([str(REPO), str(REPO / "tests"), os.environ.get("PYTHONPATH", "")]))
    me = str(Path(__file__).resolve())
    if nproc == 1:
        cmd = [sys.executable, me, "--worker", json.dumps(job)]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes=1",
               f"--nproc_per_node={nproc}", me, "--worker", json.dumps(job)]
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    return json.loads(Path(job["result"]).read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps1", type=int, default=40, help="stage-1 steps per case")
    ap.add_argument("--epochs3", type=int, default=2, help="stage-3 epochs per case (the last one is timed)")
    ap.add_argument("--frames", type=int, default=8, help="frames of the synthetic world (stage 1)")
    ap.add_argument("--box-frames", type=int, default=24, help="frames of the box world (stage 3, 5 cars each)")
    ap.add_argument("--only", choices=["1", "3"], default=None)
    a = ap.parse_args()
    from neurocs.run.config import load_config
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        rows = []
        cases = [(1, 1), (2, 1), (1, 2)]            # (threads per process, processes)
        if a.only in (None, "1"):
            from neurocs.synth import generate_world
            root = tmp / "world"
            generate_world(dataclasses.replace(load_config(None).synth, frames=a.frames), root, progress=False)
            job = {"stage": 1, "root": str(root), "overrides": _stage1_overrides(a.steps1)}
            res = {c: run_case(dict(job, threads=c[0]), c[1], tmp, f"s1_{c[0]}x{c[1]}") for c in cases}
            rows.append(("stage 1 train rays/s (16 inst x 128 rays)", {c: r["rays_per_s"] for c, r in res.items()}))
        if a.only in (None, "3"):
            from box_world import write_label_h5, write_world
            broot = tmp / "box"
            w = write_world(broot, a.box_frames, cars_per_frame=5, width=1242, height=375, f=721.5, seed=0)
            write_label_h5(broot / "labels_train.h5", broot, w, sorted(w), "train", map_size=64)
            job = {"stage": 3, "root": str(broot), "labels": str(broot / "labels_train.h5"),
                   "overrides": _stage3_overrides(a.epochs3)}
            res = {c: run_case(dict(job, threads=c[0]), c[1], tmp, f"s3_{c[0]}x{c[1]}") for c in cases}
            rows.append(("stage 3 train crops/s (ResNet-18, 64^2, batch 16, fp32)",
                         {c: r["crops_per_s"] for c, r in res.items()}))
    head = f"{'':58s}" + "".join(f"{f'{t} thr x {p} proc':>18s}" for t, p in cases) + f"{'2 proc / 1x1':>14s}"
    print(head)
    for name, vals in rows:
        line = f"{name:58s}" + "".join(f"{vals[c]:18.1f}" for c in cases)
        print(line + f"{vals[(1, 2)] / vals[(1, 1)]:14.2f}")


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--worker":
        worker(json.loads(sys.argv[2]))
    else:
        main()
