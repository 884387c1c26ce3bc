"""Stage 2 driver: NOCS pseudo ground truth rendered from the stage-1 shape model into HDF5.

For each split of ``stage2.splits`` ("train" -> ``dataset.train_split``, "val" -> ``dataset.val_split``,
anything else is an ImageSets name; :mod:`neurocs.data.splits`) writes ``labels_<imageset>.h5``, named, like its
metrics and quality entries, after the ImageSets name (schema: :mod:`neurocs.data.labels_h5`;
rendering and resuming: :mod:`stage2_labels.render_labels`). On the synthetic world it then measures the
labels against the exact NOCS (:mod:`stage2_labels.quality`): ``quality.json``, a printed table and
``quality_<split>.png``.

Sharding (:mod:`neurocs.train.collective`): with ``ctx.shard`` = i/n each process renders the contiguous block i
of the split's fixed instance batches into ``labels_<split>.h5.shard-i-of-n``; under torchrun rank 0 then
merges the parts (after a barrier) into ``labels_<split>.h5``; independent ``--shard`` processes leave
their parts, and the next run without a shard merges them (rendering whatever no part holds). The batches
are fixed, so the merged file holds the same arrays as an unsharded run.
"""
from __future__ import annotations

import json
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import torch
import yaml

from neurocs.train import collective as D
from neurocs.data import labels_h5
from neurocs.run.config import to_plain
from neurocs.data.dataset import KittiDataset
from neurocs.utils.errors import with_filename
from neurocs.run.stage import DataReads, DataSource, StageContext, StageSpec, kitti_root_problems, split_file_problems
from neurocs.data.splits import imageset_of
from stage2_labels import quality as Q
from stage2_labels import report
from stage2_labels.render_labels import LabelJob, shard_file, shard_files, write_label_file

__all__ = ["STAGE", "run", "stage1_key_of"]




def stage1_key_of(folder: Path) -> str:
    """The key of a published stage-1 artifact (its manifest, else the folder name)."""
    m = Path(folder) / "manifest.json"
    if m.is_file():
        try:
            return str(json.loads(m.read_text()).get("key", Path(folder).name))
        except json.JSONDecodeError:
            pass
    return Path(folder).name


def run(ctx: StageContext) -> dict:
    """Label every split of ``stage2.splits`` (by ImageSets name), measure on the synthetic world."""
    sec = ctx.section
    write = _label_writer(ctx)
    shard = ctx.shard
    merges = not shard.distributed or (shard.group and shard.is_main)    # this process writes labels_<split>.h5
    metrics: dict = {"splits": {}}
    results = []
    ctx.work_dir.mkdir(parents=True, exist_ok=True)
    for split in dict.fromkeys(imageset_of(s, ctx.cfg.dataset) for s in sec.splits):     # ImageSets names
        out = ctx.work_dir / labels_h5.label_file_name(split)
        m = _label_split(ctx, split, out, write, merges)
        if m is None:
            continue            # an independent part: rank 0 / a run without --shard merges
        metrics["splits"][split] = m
        if ctx.data.synthetic and merges:
            qds = KittiDataset(ctx.data.root, split, ctx.cfg.dataset, synthetic=True)
            r = Q.evaluate_label_file(out, qds, ctx.progress, panel_count=sec.panels)
            if r.panel_items:
                Q.write_panel(ctx.work_dir / f"quality_{split}.png", r.panel_items)
            results.append(r)
            a = r.buckets.get("all")
            if a is not None:
                m["quality_all"] = {s: {"median_cm": v.median_cm, "p90_cm": v.p90_cm, "coverage": v.coverage}
                                    for s, v in a.sources.items()}
    if results:
        Q.write_quality_json(ctx.work_dir / "quality.json", results)
        print(Q.format_table(results), file=sys.stderr)
    if shard.distributed:
        metrics["shard"] = str(shard)
        metrics["processes" if shard.group else "shards"] = shard.count
    return metrics


def _label_writer(ctx: StageContext):
    """write(split, dataset, path, **kw): :func:`write_label_file` with this stage's settings (and the
    stage-1 model, unless the labels come raw from Lidar or depth completion)."""
    sec = ctx.section
    if sec.label_source != "nerf":     # the "w/o NeRF" baselines
        model, crop_size, enc_enlarge, s1key = None, 0, sec.box_enlarge, f"none ({sec.label_source})"
    else:
        from stage1_shape.checkpoint import load_shape_model
        s1 = Path(ctx.inputs["stage1_shape"])
        model, meta = load_shape_model(s1 / "model.pt", ctx.device)
        crop_size = int(meta.get("crop_size", model.crop_size))
        enc_enlarge = float(meta.get("box_enlarge", sec.box_enlarge))
        s1key = stage1_key_of(s1)
    config_yaml = yaml.safe_dump(to_plain(sec), sort_keys=True)
    job = LabelJob.from_config(sec, crop_size, enc_enlarge)

    def write(split, ds, path, **kw):
        with torch.inference_mode(), _names_file(path):
            return write_label_file(
                path, ds, model, job, split=split, stage1_key=s1key, config_yaml=config_yaml, device=ctx.device,
                progress=ctx.progress, **kw,
                extra_attrs={"imageset": split, "data_identity": ctx.data.identity, "label_source": sec.label_source})
    return write


@contextmanager
def _names_file(path):
    """An OSError without a file name (h5py's failed write on a full disk) names the label file."""
    try:
        yield
    except OSError as e:
        if getattr(e, "filename", None):
            raise
        raise with_filename(e, path) from e


def _label_split(ctx: StageContext, split: str, out: Path, write, merges: bool) -> dict | None:
    """Write (or keep, or merge the parts of) ``out`` for one split; its metrics, or None for a part that
    another process merges."""
    sec, shard = ctx.section, ctx.shard
    if out.exists():     # finished before an interruption of a later split: validate, keep
        with labels_h5.open_label_file(out) as f:
            return {"instances": int(len(f["row"])), "resumed": True}
    ds = KittiDataset(ctx.data.root, split, ctx.cfg.dataset, load_lidar=sec.label_source == "lidar",
                      load_depth=sec.label_source == "completion", synthetic=False)
    t0 = time.time()
    if shard.distributed:       # this process's block of the fixed batches -> its part file
        part = shard_file(out, shard.index, shard.count)
        if not part.exists():
            write(split, ds, part, shard=(shard.index, shard.count))
        D.barrier(shard)
        if not merges:
            return None
    parts = shard_files(out)    # parts of this or an earlier sharded run: merged, the rest rendered
    st = write(split, ds, out, merge_from=parts)
    for p in parts:
        p.unlink()
    seconds = time.time() - t0
    m = {"instances": st.num_instances, "seconds": round(seconds, 3),
         "instances_per_s": round(st.rendered / max(st.seconds, 1e-9), 2), "resumed": st.resumed}
    if parts:
        m.update(merged_parts=len(parts), rendered_after_merge=st.rendered,
                 instances_per_s=round(st.num_instances / max(seconds, 1e-9), 2))
    return m


def data_reads(cfg) -> DataReads:
    """What stage 2 reads of the data: images, labels, calibration and masks of every split it labels, and
    the Lidar / depth completion of the raw label sources."""
    src = cfg.stage2.label_source
    parts = ("image", "label", "calib", "masks") + (("velodyne",) if src == "lidar" else ()) + (
        ("depth",) if src == "completion" else ())
    return DataReads(splits=tuple(dict.fromkeys(imageset_of(s, cfg.dataset) for s in cfg.stage2.splits)), frames=parts)


def check_inputs(cfg, data: DataSource) -> list[str]:
    """What stage 2 reads that is missing: the frames (with instance masks) and lists of the train split and
    of every split it labels."""
    splits = (cfg.dataset.train_split, *(imageset_of(s, cfg.dataset) for s in cfg.stage2.splits))
    return kitti_root_problems(cfg, data, masks=True) + split_file_problems(data, splits)


STAGE = StageSpec(name="stage2_labels", number=2, section="stage2", data_reads=data_reads,
                  inputs=lambda cfg: ("stage1_shape",) if cfg.stage2.label_source == "nerf" else (), run=run,
                  title="NOCS pseudo labels", scale="shard", check_inputs=check_inputs, report=report.section)
