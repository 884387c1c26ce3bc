"""Rendering NOCS pseudo labels from the stage-1 shape model and writing them into the label HDF5.

Rays
----
A label map of ``S x S`` pixels covers the crop window (x0, y0, x1, y1) of the image, stretched; its pixel
(i, j) is centred at the image point :func:`neurocs.data.dataset.crop_pixel_centres` gives (the same transform
as ``crop_resize`` for images and masks). One ray per map pixel starts at camera 2's centre, goes through
that image point (``geometry.pixel_rays_cam``, unit direction, ``t`` in metres) and is moved into the NOCS
space of the instance's ground-truth box (``X_obj = R_y(ry)^T (X_cam - centre)``, then ``/ [l, h, w]``) --
the stage-1 ray convention of ``stage1_shape.render`` (see its module docstring).

Rendering
---------
The latent code is the mean of q(z|I) (``model.encode(crops, sample=False)``) from the stage-1 encoder
input (``stage1_shape.encoder_input.encoder_input``) over the window stage 1 was trained with (its
``meta["box_enlarge"]``); samples are the bin midpoints (``stratified=False``), so labels are
deterministic. Stored per pixel: the raw rendered NOCS ``sum_k w_k x_k / m``, the occupancy ``m`` and the
colour composited over black ``sum_k w_k c_k`` (divide by ``m`` for the surface colour). Consumers use
the occupancy (> 0.5) and the GT mask to decide where the NOCS is a label. On the CPU one fused kernel
renders each ray (``stage1_shape.render.render_rays``) and takes two shortcuts of stage 2's config: a ray
stops once its transmittance is below ``stop_transmittance`` (1e-4: occupancy and colour lose at most
that, the NOCS of a surface ~1e-4 / m, under the float16 the labels are stored in) and colour is
evaluated only at samples of weight above ``color_min_weight`` (1e-5: the colour loses at most
``n_samples`` times that, under uint8's 1/255); 0 and -1 evaluate every sample as the torch path does.

Storage and resuming
--------------------
:func:`write_label_file` renders a split in fixed batches (batch ``b`` = instances ``[b B, (b + 1) B)`` in
the order of ``KittiDataset.instance_refs()``), writes each batch into ``<path>.partial``, flushes, and only
then sets ``done`` for its instances. A re-run opens the partial file and renders the batches not done;
because the batches are fixed, the result is bit-identical to an uninterrupted run. When every instance
is done the file is marked complete and renamed onto ``path``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import h5py
import numpy as np
import torch
from neurocs.utils.progress import progress_bar as tqdm  # tqdm on a terminal, a line every N s in a log

from neurocs import geometry as geo
from neurocs.data import labels_h5
from neurocs.data.dataset import InstanceView, KittiDataset, crop_pixel_centres, crop_resize, instance_view

__all__ = [
    "LabelMaps", "render_label_maps", "render_views", "visible_mask_map",
    "WriteStats", "LabelJob", "write_label_file", "partial_path", "shard_file", "shard_files",
]


class LabelMaps(NamedTuple):
    nocs: np.ndarray        # [I, S, S, 3] float32 rendered NOCS (raw, also where occupancy is low)
    occupancy: np.ndarray   # [I, S, S] float32 accumulated opacity in [0, 1]
    rgb: np.ndarray         # [I, S, S, 3] float32 colour composited over black, in [0, 1]


@torch.no_grad()
def render_label_maps(model, crops: np.ndarray, origins: np.ndarray, dirs: np.ndarray, map_size: int,
                      n_samples: int, device="cpu", max_points: int = 1 << 20, stop_transmittance: float = 0.0,
                      color_min_weight: float = -1.0) -> LabelMaps:
    """Render label maps for I instances in one batch (only the rays that hit the box are evaluated).

    model: stage-1 ShapeModel (eval mode); crops: [I, 4, C, C] encoder inputs; origins, dirs: [I, S*S, 3]
    NOCS rays (:func:`stage1_shape.render.rays_for_crop`). Latents are the posterior means. Where the
    model's fused kernels serve (CPU) every ray is rendered by one kernel
    (:func:`stage1_shape.render.render_rays`, with the two shortcuts ``stop_transmittance`` and
    ``color_min_weight``); elsewhere the rays are rendered in chunks of at most ``max_points`` samples
    (over all I instances) by ``render_instances`` (no shortcuts)."""
    from stage1_shape.render import render_instances, render_rays

    I, R = origins.shape[:2]
    S = int(map_size)
    if crops.ndim != 4 or crops.shape[0] != I or origins.shape != (I, S * S, 3) or dirs.shape != origins.shape:
        raise ValueError(f"render_label_maps: crops {crops.shape}, origins {origins.shape}, dirs {dirs.shape} "
                         f"for {I} instances of {S}x{S} rays")
    from stage1_shape.render import ray_cube_intersection

    dev = torch.device(device)
    lat = model.encode(torch.from_numpy(np.ascontiguousarray(crops, np.float32)).to(dev), sample=False)
    o = torch.from_numpy(np.ascontiguousarray(origins, np.float32)).to(dev)
    d = torch.from_numpy(np.ascontiguousarray(dirs, np.float32)).to(dev)
    if model.fused_renderer(o):       # misses cost nothing there: no packing, no chunks
        out = render_rays(model, lat, o, d, int(n_samples), stop_transmittance, color_min_weight)
        return LabelMaps(np.ascontiguousarray(out.nocs.reshape(I, S, S, 3).numpy(), np.float32),
                         np.clip(out.occupancy.reshape(I, S, S).numpy(), 0.0, 1.0),
                         np.clip(out.rgb.reshape(I, S, S, 3).numpy(), 0.0, 1.0))
    # Rays that miss the cube render to exactly 0 (no samples count): render only the hits, packed to the
    # largest hit count of the batch (shorter rows are padded with their own misses), and scatter back.
    _, _, hit = ray_cube_intersection(o, d)                                    # [I, R]
    R_hit = int(hit.sum(1).max()) if I else 0
    order = torch.argsort((~hit).to(torch.int8), dim=1, stable=True)[:, :R_hit]   # [I, R_hit] hits first
    o_p = torch.gather(o, 1, order[..., None].expand(-1, -1, 3))
    d_p = torch.gather(d, 1, order[..., None].expand(-1, -1, 3))
    chunk = max(1, int(max_points) // max(1, I * int(n_samples)))
    nocs, occ, rgb = [], [], []
    for a in range(0, R_hit, chunk):
        out = render_instances(model, lat, o_p[:, a:a + chunk], d_p[:, a:a + chunk], n_samples=int(n_samples),
                               stratified=False)
        nocs.append(out.nocs.float())
        occ.append(out.occupancy.float())
        rgb.append(out.rgb.float())
    full = torch.zeros(I, R, 7, device=dev)
    if R_hit:
        packed = torch.cat([torch.cat(nocs, 1), torch.cat(occ, 1)[..., None], torch.cat(rgb, 1)], -1)
        full.scatter_(1, order[..., None].expand(-1, -1, 7), packed)
    full = full.cpu().view(I, S, S, 7).numpy()
    return LabelMaps(np.ascontiguousarray(full[..., :3]), np.clip(full[..., 3], 0.0, 1.0),
                     np.clip(full[..., 4:], 0.0, 1.0))


def visible_mask_map(view: InstanceView, map_size: int) -> np.ndarray:
    """The GT visible mask of a view resized to [S, S] (nearest) -> bool."""
    h, w = view.visible.shape
    return crop_resize(view.visible, (0, 0, w, h), (map_size, map_size), nearest=True)


def raw_label_maps(views: Sequence[InstanceView], map_size: int, source: str) -> LabelMaps:
    """Label maps from the raw 3D data instead of the shape model ("w/o NeRF" baselines).

    lidar: each Lidar point inside the box labels the map pixel its projection falls in (sparse);
    completion: the depth completion back-projected to NOCS on the visible mask (``depth_nocs``), resampled
    mask-weighted to S x S. ``occupancy`` is 1 where a label exists, 0 elsewhere; rgb is 0."""
    S = int(map_size)
    nocs = np.zeros((len(views), S, S, 3), np.float32)
    occ = np.zeros((len(views), S, S), np.float32)
    for k, v in enumerate(views):
        x0, y0, x1, y1 = v.window
        if source == "lidar":
            if len(v.lidar_uv):
                j = np.floor((v.lidar_uv[:, 0] + 0.5 - x0) * S / (x1 - x0)).astype(np.int64)
                i = np.floor((v.lidar_uv[:, 1] + 0.5 - y0) * S / (y1 - y0)).astype(np.int64)
                ok = (i >= 0) & (i < S) & (j >= 0) & (j < S)
                nocs[k, i[ok], j[ok]] = np.clip(v.lidar_nocs[ok], -0.5, 0.5)
                occ[k, i[ok], j[ok]] = 1.0
        elif source == "completion":
            h, w = v.depth_valid.shape
            val = v.depth_valid.astype(np.float32)
            stack = np.concatenate([v.depth_nocs * val[..., None], val[..., None]], -1)
            rs = crop_resize(stack, (0, 0, w, h), (S, S))
            good = rs[..., 3] > 0.5
            nocs[k][good] = np.clip(rs[..., :3][good] / rs[..., 3][good][:, None], -0.5, 0.5)
            occ[k][good] = 1.0
        else:
            raise ValueError(f"unknown label source {source!r} (nerf, lidar, completion)")
    return LabelMaps(nocs=nocs, occupancy=occ, rgb=np.zeros((len(views), S, S, 3), np.float32))


def render_views(model, enc_views: Sequence[InstanceView], label_views: Sequence[InstanceView], map_size: int,
                 crop_size: int, n_samples: int, device="cpu", max_points: int = 1 << 20,
                 stop_transmittance: float = 0.0, color_min_weight: float = -1.0) -> LabelMaps:
    """Label maps of instances: encoder input from ``enc_views`` (stage-1 window), rays over the windows of
    ``label_views`` (the same instances, stage-2 window); the shortcuts as :func:`render_label_maps`."""
    from stage1_shape.encoder_input import encoder_input

    if len(enc_views) != len(label_views):
        raise ValueError(f"{len(enc_views)} encoder views for {len(label_views)} label views")
    S = int(map_size)
    if not label_views:
        z = np.zeros((0, S, S), np.float32)
        return LabelMaps(np.zeros((0, S, S, 3), np.float32), z, np.zeros((0, S, S, 3), np.float32))
    from stage1_shape.render import rays_for_crop
    crops = np.stack([encoder_input(v, crop_size) for v in enc_views])
    # the crop-ray convention has one home: stage 1's renderer (stage 2 renders stage 1's model)
    rays = [rays_for_crop(v.P2, v.window, (S, S), v.center, v.ry, v.dims) for v in label_views]
    return render_label_maps(model, crops, np.stack([r.origins_nocs for r in rays]),
                             np.stack([r.dirs_nocs for r in rays]), S, n_samples, device, max_points,
                             stop_transmittance, color_min_weight)


# ------------------------------------------------------------------------------------------------------
# The label file of one split
# ------------------------------------------------------------------------------------------------------
@dataclass
class WriteStats:
    path: Path                 # the complete label file
    num_instances: int         # instances in the file
    rendered: int              # instances rendered by this call (the rest were done before a resume)
    batches: int               # batches rendered by this call
    seconds: float             # wall time of this call
    resumed: bool              # a partial file was continued


def partial_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".partial")


def _check_same_job(f: h5py.File, part: Path, n: int, map_size: int, stage1_key: str, config_yaml: str,
                    refs: list[tuple[str, int]]) -> None:
    attrs = dict(f.attrs)
    same = (int(attrs.get("map_size", -1)) == map_size and len(f["row"]) == n
            and str(attrs.get("stage1_key")) == stage1_key and str(attrs.get("config")) == config_yaml)
    if same and n:
        fids = [x.decode() for x in f["frame_id"][...]]
        same = fids == [r[0] for r in refs] and f["row"][...].tolist() == [r[1] for r in refs]
    if not same:
        raise labels_h5.LabelFileError(
            f"{part}: partial label file of another job (instances, map size, stage-1 key or config differ); "
            "delete it to start over")


def _open_partial(part: Path, n: int, map_size: int, stage1_key: str, config_yaml: str,
                  refs: list[tuple[str, int]]) -> h5py.File:
    """Validate a partial file left by an interrupted run (schema, truncation, same job) and open it r+."""
    f = labels_h5.open_label_file(part, require_complete=False)   # raises LabelFileError naming the file
    try:
        _check_same_job(f, part, n, map_size, stage1_key, config_yaml, refs)
    finally:
        f.close()
    try:
        return h5py.File(part, "r+")
    except OSError as e:
        raise labels_h5.LabelFileError(f"{part}: cannot reopen the partial label file for writing: {e}") from None


def shard_file(path: str | Path, index: int, count: int) -> Path:
    """The part of ``path`` that shard ``index`` of ``count`` writes: ``labels_<split>.h5.shard-i-of-n``."""
    path = Path(path)
    return path.with_name(f"{path.name}.shard-{index}-of-{count}")


def shard_files(path: str | Path) -> list[Path]:
    """Every shard part of ``path`` in its folder (finished or interrupted), sorted."""
    path = Path(path)
    return sorted(path.parent.glob(f"{path.name}.shard-*-of-*"))


def _merge_rows(dst: h5py.File, srcs: Sequence[Path], n: int, B: int, S: int, stage1_key: str, config_yaml: str,
                refs: list[tuple[str, int]]) -> int:
    """Copy the done batches of shard parts into dst (not yet done there). Returns instances copied."""
    copied = 0
    done = dst["done"][...] if n else np.zeros(0, bool)
    for src_path in srcs:
        with labels_h5.open_label_file(src_path, require_complete=False) as src:
            _check_same_job(src, src_path, n, S, stage1_key, config_yaml, refs)
            sdone = src["done"][...] if n else np.zeros(0, bool)
            names = [k for k in src.keys() if k not in ("frame_id", "row", "done")]
            for b in range(0, n, B):
                sl = slice(b, min(b + B, n))
                if done[sl].all() or not sdone[sl].all():
                    continue
                for k in names:
                    dst[k][sl] = src[k][sl]
                dst.flush()                               # maps on disk before they are flagged done
                dst["done"][sl] = True
                done[sl] = True
                copied += sl.stop - sl.start
        dst.flush()
    return copied


def _write_rows(f, sl: slice, lab_views: list, maps, S: int) -> None:
    """Write the rows ``sl`` of the label file (every dataset of the schema), then flag them done: the
    maps are on disk before the flag, so a killed run never trusts a half-written row."""
    f["window"][sl] = np.array([v.window for v in lab_views], np.int32)
    f["box"][sl] = np.array([np.r_[v.dims, v.loc, v.ry] for v in lab_views], np.float64)
    f["bbox"][sl] = np.array([v.bbox for v in lab_views], np.float64)
    f["truncated"][sl] = np.array([v.truncated for v in lab_views], np.float32)
    f["occluded"][sl] = np.array([v.occluded for v in lab_views], np.int8)
    f["difficulty"][sl] = np.array([v.difficulty for v in lab_views], np.int8)
    f["P2"][sl] = np.array([v.P2 for v in lab_views], np.float64)
    f["nocs"][sl] = maps.nocs.astype(np.float16)
    f["occupancy"][sl] = maps.occupancy.astype(np.float16)
    f["mask"][sl] = np.stack([visible_mask_map(v, S) for v in lab_views]).astype(np.uint8)
    f["rgb"][sl] = np.round(maps.rgb * 255.0).astype(np.uint8)
    f.flush()
    f["done"][sl] = True
    f.flush()


@dataclass(frozen=True)
class LabelJob:
    """What a label file holds and how it is rendered: stage 2's section plus what stage 1's model fixes
    (:meth:`from_config`). ``source`` "nerf" renders the model; "lidar" / "completion" write the raw maps."""
    map_size: int
    box_enlarge: float
    encoder_enlarge: float
    crop_size: int
    n_samples: int
    batch_instances: int = 16
    compression_level: int = 4
    source: str = "nerf"
    stop_transmittance: float = 0.0
    color_min_weight: float = -1.0

    @staticmethod
    def from_config(sec, crop_size: int, encoder_enlarge: float) -> "LabelJob":
        """The job of a Stage2Config; crop_size / encoder_enlarge: the stage-1 model's encoder crops."""
        return LabelJob(map_size=sec.map_size, box_enlarge=sec.box_enlarge, encoder_enlarge=float(encoder_enlarge),
                        crop_size=int(crop_size), n_samples=sec.n_samples, batch_instances=sec.batch_instances,
                        compression_level=sec.compression_level, source=sec.label_source,
                        stop_transmittance=sec.stop_transmittance, color_min_weight=sec.color_min_weight)


def write_label_file(path: str | Path, dataset: KittiDataset, model, job: LabelJob, *, split: str,
                     stage1_key: str, config_yaml: str, device="cpu", progress: bool = True,
                     on_progress: Callable[[int], None] | None = None, extra_attrs: dict | None = None,
                     shard: tuple[int, int] = (0, 1), merge_from: Sequence[Path] = ()) -> WriteStats:
    """Render every instance of ``dataset`` into the label file ``path`` (resumable; see module docstring).

    job.source "nerf" renders the stage-1 ``model``; "lidar" / "completion" write the raw alternatives instead
    (:func:`raw_label_maps`; model unused, the dataset must load Lidar / depth) — the paper's "w/o NeRF" rows.

    shard (i, n) with n > 1: render only the contiguous block i of n of the fixed batches
    (:func:`neurocs.train.collective.shard_range` over the batch indices) and leave ``path`` as an *unfinished*
    part (not marked complete; ``path`` should be :func:`shard_file`). merge_from: parts whose done batches
    are copied into this file before rendering what is still missing. Since the batches are fixed, a file
    merged from any number of parts holds exactly the arrays of an unsharded run.

    job.stop_transmittance / color_min_weight: the fused CPU renderer's shortcuts (:func:`render_label_maps`;
    the defaults evaluate every sample).

    on_progress(k) is called after the k-th batch of this call has been written and flagged done (the one
    test hook of docs/DESIGN.md §5: tests raise from it to simulate a kill)."""
    import time

    t0 = time.time()
    path = Path(path)
    part = partial_path(path)
    S = int(job.map_size)
    B = max(1, int(job.batch_instances))
    box_enlarge, encoder_enlarge, source = job.box_enlarge, job.encoder_enlarge, job.source
    refs = dataset.instance_refs()
    n = len(refs)
    resumed = part.exists()
    if resumed:
        f = _open_partial(part, n, S, stage1_key, config_yaml, refs)
    else:
        f = labels_h5.create_label_file(part, n, S, split, stage1_key, config_yaml, job.compression_level)
        if n:
            f["frame_id"][...] = np.array([r[0].encode() for r in refs], dtype="S6")
            f["row"][...] = np.array([r[1] for r in refs], np.int32)
        f.attrs.update(extra_attrs or {})
        f.flush()
    rendered = batches = 0
    try:
        if merge_from:
            _merge_rows(f, merge_from, n, B, S, stage1_key, config_yaml, refs)
        done = f["done"][...] if n else np.zeros(0, bool)
        starts = list(range(0, n, B))
        if shard[1] > 1:
            from neurocs.train.collective import shard_range
            lo, hi = shard_range(len(starts), int(shard[0]), int(shard[1]))
            starts = starts[lo:hi]
        todo = [b for b in starts if not done[b:b + B].all()]
        frames: dict[str, object] = {}
        bar = tqdm(total=n, initial=int(done.sum()), desc=f"stage2 labels {split}", unit="inst",
                   disable=not progress, leave=False)
        for b in todo:
            idx = list(range(b, min(b + B, n)))
            need = {refs[i][0] for i in idx}
            frames = {k: v for k, v in frames.items() if k in need}
            for fid in sorted(need - set(frames)):
                frames[fid] = dataset.frame(fid)
            lab_views = [instance_view(frames[refs[i][0]], refs[i][1], box_enlarge) for i in idx]
            enc_views = lab_views if encoder_enlarge == box_enlarge else [
                instance_view(frames[refs[i][0]], refs[i][1], encoder_enlarge) for i in idx]
            if source == "nerf":
                maps = render_views(model, enc_views, lab_views, S, job.crop_size, job.n_samples, device,
                                    stop_transmittance=job.stop_transmittance, color_min_weight=job.color_min_weight)
            else:
                maps = raw_label_maps(lab_views, S, source)
            _write_rows(f, slice(idx[0], idx[-1] + 1), lab_views, maps, S)
            rendered += len(idx)
            batches += 1
            bar.update(len(idx))
            if on_progress is not None:
                on_progress(batches)
        bar.close()
        if shard[1] <= 1:
            labels_h5.mark_complete(f)
    finally:
        f.close()
    os.replace(part, path)
    return WriteStats(path, n, rendered, batches, time.time() - t0, resumed)

