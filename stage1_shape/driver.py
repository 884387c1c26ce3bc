"""Stage 1 driver: fit the category-level deformable latent-grid NeRF (docs/DESIGN.md §1).

``run(ctx)`` does, in ``ctx.work_dir``:

1. pre-extract every instance of the train split into an in-memory :class:`~stage1_shape.train.InstanceBank`
   (instances with an empty visible mask, or without any ray that hits their box, are skipped with one
   counted warning);
2. train with Adam (grids + decoders at ``lr``, encoder at ``encoder_lr``, both decaying exponentially
   to ``lr_final_factor``), writing ``metrics.jsonl`` every ``log_every`` steps and a resumable
   ``checkpoint.pt`` (model, optimizer, step, RNG state, log accumulator; atomic) every
   ``checkpoint_every`` steps -- a killed run resumes from it and ends with the same model as an
   uninterrupted one;
3. write ``model.pt`` (:func:`stage1_shape.checkpoint.save_shape_model`), ``previews/*.png`` (image crop |
   GT mask (white fg, black bg, grey unknown) | rendered occupancy | rendered RGB | rendered NOCS, and the
   exact NOCS on the synthetic world; NOCS colours ``(o + 0.5) * 255``) and ``meshes/*.ply`` (canonical
   and a few deformed shapes, NOCS coordinates, vertex colours from the colour field);
4. on the synthetic world, measure occupancy IoU and exact-NOCS error of mean-z renderings on held-out
   val-split instances and on training instances (``eval_val`` / ``eval_train`` in the metrics).

Everything random draws from one ``torch.Generator`` on ``ctx.device`` seeded with ``cfg.run.seed``
(model initialization from a forked global RNG seeded likewise), so CPU runs are deterministic.

Under torchrun (``ctx.shard.group``, see :mod:`neurocs.train.collective`) every rank builds the same bank and
draws the same global batch; it computes the loss of its contiguous share of the instances
(:func:`stage1_shape.train.training_step_shard`, global denominators, world-scaled) through
``DistributedDataParallel``; the logged terms are all-reduced. Rank 0 alone writes checkpoints, metrics
and the artifact; a resumed run loads rank 0's checkpoint on every rank.
"""
from __future__ import annotations

import math
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch

from neurocs.train import collective as D
from neurocs.utils import seeds
from neurocs.utils.atomic import atomic_write_bytes
from neurocs.run.config import to_plain
from neurocs.data.dataset import KittiDataset
from neurocs.utils.progress import progress_bar
from neurocs.run.stage import DataReads, DataSource, StageContext, StageSpec, kitti_root_problems, split_file_problems
from neurocs.train.tb import open_board
from neurocs.train.training import MetricsWriter, ProgressHook, TrainingRun, global_terms
from stage1_shape import report
from stage1_shape import train as T
from stage1_shape.checkpoint import build_shape_model, save_shape_model
from stage1_shape.model import Latents, ShapeModel, extract_mesh, save_mesh_ply

__all__ = ["STAGE", "run", "train", "build_model", "section_loss_weights", "extract_records", "CHECKPOINT", "METRICS"]

CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.jsonl"


# ----------------------------------------------------------------------------------------------------
# Config -> objects
# ----------------------------------------------------------------------------------------------------
def model_kwargs_from_section(sec) -> dict:
    """The ShapeModel constructor's arguments, each the Stage1Config field of the same name (the model's
    signature is the list: a new model argument needs a config field, which the test checks)."""
    import inspect
    names = [n for n in inspect.signature(ShapeModel.__init__).parameters if n != "self"]
    kw = {n: getattr(sec, n) for n in names}
    kw["levels"] = list(kw["levels"])
    return kw


def build_model(sec, seed: int) -> ShapeModel:
    """The model of a Stage1Config, initialized from the global RNG forked and seeded with ``seed``
    (``neurocs.utils.seeds.stage1_seed``; the caller's global RNG state is left untouched)."""
    with seeds.torch_global_rng(seeds.stage1_seed(seed)):
        return build_shape_model(model_kwargs_from_section(sec))


def section_loss_weights(sec) -> T.LossWeights:
    return T.loss_weights(sec.variant, sec.w_occ, sec.w_rgb, sec.w_lidar, sec.w_depth, sec.kl, sec.w_kl,
                          sec.dense_prior, sec.w_prior)


def _make_optimizer(model: ShapeModel, sec) -> torch.optim.Adam:
    groups = [{"params": model.basis_parameters() + model.shared_parameters(), "lr": sec.lr, "name": "grids"},
              {"params": list(model.encoder.parameters()), "lr": sec.encoder_lr, "name": "encoder"}]
    # fused: one kernel per parameter for the whole Adam update (the grids hold millions of entries)
    return torch.optim.Adam([g for g in groups if g["params"]], fused=True)


def _set_lr(opt: torch.optim.Adam, sec, step: int) -> float:
    f = sec.lr_final_factor ** (step / max(sec.steps - 1, 1))
    for g in opt.param_groups:
        g["lr"] = (sec.lr if g["name"] == "grids" else sec.encoder_lr) * f
    return f


# ----------------------------------------------------------------------------------------------------
# Extraction
# ----------------------------------------------------------------------------------------------------
def extract_records(ds: KittiDataset, sec, progress: bool, desc: str, max_instances: int = 0
                    ) -> tuple[list[T.InstanceRecord], dict]:
    """Extract instances frame by frame (at most ``max_instances``; 0 = all). Returns (records,
    counts {"seen", "empty_mask", "no_ray"}); skipped instances are reported in one warning."""
    recs: list[T.InstanceRecord] = []
    counts = {"seen": 0, "empty_mask": 0, "no_ray": 0}
    skipped: list[str] = []
    bar = progress_bar(ds.frame_ids, desc=desc, disable=not progress, unit="frame")
    for fid in bar:
        frame = ds.frame(fid)
        for v in ds.frame_instances(frame, sec.box_enlarge):
            counts["seen"] += 1
            if not v.visible.any():
                counts["empty_mask"] += 1
                skipped.append(f"{fid}/{v.row}")
                continue
            rec = T.extract_instance(v, sec.crop_size, sec.ray_max_side, sec.hq_min_height, sec.hq_max_occlusion)
            if not T.usable(rec):
                counts["no_ray"] += 1
                skipped.append(f"{fid}/{v.row}")
                continue
            recs.append(rec)
            if max_instances and len(recs) >= max_instances:
                break
        bar.set_postfix(instances=len(recs))
        if max_instances and len(recs) >= max_instances:
            break
    bar.close()
    if skipped:
        warnings.warn(f"stage1 ({desc}, {ds.root}/{ds.split}): skipped {len(skipped)} of {counts['seen']} instances "
                      f"({counts['empty_mask']} with an empty visible mask, {counts['no_ray']} without a ray "
                      f"that hits the box), e.g. {', '.join(skipped[:5])}")
    return recs, counts


# ----------------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------------
def _checkpoint_state(model, opt, gen: torch.Generator, step: int, acc: dict, sec) -> dict:
    return {"step": step, "model": model.state_dict(), "optimizer": opt.state_dict(), "generator": gen.get_state(),
            "log_acc": acc, "section": to_plain(sec)}


def _restore(ck: dict, path: Path, model, opt, gen: torch.Generator, acc: dict, sec) -> int:
    if ck.get("section") != to_plain(sec):
        raise RuntimeError(f"{path}: checkpoint was written with another stage1 config; delete it to start over")
    model.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optimizer"])
    gen.set_state(ck["generator"].cpu())
    acc.clear()
    acc.update(ck["log_acc"])
    return int(ck["step"])


# ----------------------------------------------------------------------------------------------------
# Previews and meshes
# ----------------------------------------------------------------------------------------------------
def _tile(img: np.ndarray, height: int) -> np.ndarray:
    """[h, w, 3] float in [0, 1] -> uint8 [height, ~w * height / h, 3] (nearest, so pixels stay visible)."""
    h, w = img.shape[:2]
    W = max(1, int(round(w * height / h)))
    u8 = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return cv2.resize(u8, (W, height), interpolation=cv2.INTER_NEAREST)


def preview_panel(model: ShapeModel, bank: T.InstanceBank, i: int, n_samples: int, height: int = 128) -> np.ndarray:
    """uint8 RGB panel: crop | GT mask | occupancy | RGB | NOCS (| exact NOCS when available)."""
    out = T.render_full(model, bank, i, n_samples)
    h, w = (int(v) for v in bank.hw[i])
    sl = bank.pixels(i)
    grey = lambda a: np.repeat(a.reshape(h, w, 1), 3, -1)  # noqa: E731
    occ_t = bank.occ[sl].cpu().numpy().astype(np.float32)
    mask = np.where(occ_t < 0, 0.5, occ_t)
    occ = out.occupancy.cpu().numpy()
    nocs = ((out.nocs.cpu().numpy() + 0.5) * occ[:, None]).reshape(h, w, 3)
    tiles = [bank.rgb[sl].cpu().numpy().reshape(h, w, 3), grey(mask), grey(occ),
             out.rgb.cpu().numpy().reshape(h, w, 3), nocs]
    if bank.exact_valid[sl].any():
        ev = bank.exact_valid[sl].cpu().numpy()[:, None]
        tiles.append(((bank.exact_nocs[sl].cpu().numpy() + 0.5) * ev).reshape(h, w, 3))
    from neurocs.viz import titled_grid
    titles = ["crop", "GT mask", "occupancy", "rendered RGB", "rendered NOCS", "exact NOCS"]
    return titled_grid([[_tile(t, height) for t in tiles]], titles[:len(tiles)], pad=3)


def _preview_indices(n: int, k: int) -> list[int]:
    if k <= 0 or n == 0:
        return []
    return sorted(set(np.linspace(0, n - 1, min(k, n)).round().astype(int).tolist()))


def write_previews(model, bank, folder: Path, k: int, n_samples: int) -> list[str]:
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for j, i in enumerate(_preview_indices(bank.num_instances, k)):
        fid, row = bank.refs[i]
        name = f"{j:02d}_{fid}_{row:02d}.png"
        panel = preview_panel(model, bank, i, n_samples)
        ok, buf = cv2.imencode(".png", cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
        if not ok:
            raise OSError(f"could not encode preview {folder / name}")
        atomic_write_bytes(folder / name, buf.tobytes())
        names.append(name)
    return names


@torch.no_grad()
def _mesh_colors(model: ShapeModel, verts: np.ndarray, lat: Latents | None) -> np.ndarray:
    if len(verts) == 0:
        return np.zeros((0, 3))
    dev = next(model.parameters()).device
    pts = torch.as_tensor(verts, dtype=torch.float32, device=dev)[None]
    _, rgb = model.query(pts, lat)
    return rgb[0].cpu().double().numpy()


def write_meshes(model, bank, folder: Path, k: int, resolution: int, threshold: float) -> dict:
    """canonical.ply and k deformed meshes (mean z of preview instances). Returns {name: triangles}."""
    folder.mkdir(parents=True, exist_ok=True)
    model.eval()
    jobs: list[tuple[str, Latents | None]] = [("canonical", None)]
    for j, i in enumerate(_preview_indices(bank.num_instances, k)):
        fid, row = bank.refs[i]
        with torch.no_grad():
            jobs.append((f"instance_{j:02d}_{fid}_{row:02d}", model.encode(bank.crops[i:i + 1], sample=False)))
    out = {}
    for name, lat in jobs:
        v, t = extract_mesh(model, lat, resolution, threshold)
        out[name] = int(len(t))
        if len(t) == 0:      # nothing reaches the threshold (e.g. a very short run): no file, 0 triangles
            warnings.warn(f"stage1: the {name} density never exceeds {threshold}/m; no mesh written")
            continue
        save_mesh_ply(folder / f"{name}.ply", v, t, _mesh_colors(model, v, lat))
    model.train()
    return out


# ----------------------------------------------------------------------------------------------------
# The stage
# ----------------------------------------------------------------------------------------------------
def _eval_dict(r: T.EvalResult) -> dict:
    f = lambda x: None if x is None or (isinstance(x, float) and math.isnan(x)) else round(float(x), 4)  # noqa: E731
    return {"instances": r.instances, "mean_iou": f(r.mean_iou), "nocs_median_cm": f(r.nocs_median_cm),
            "nocs_p90_cm": f(r.nocs_p90_cm), "nocs_pixels": r.nocs_pixels}


def run(ctx: StageContext, *, on_progress: ProgressHook | None = None, writers: tuple[MetricsWriter, ...] = ()
        ) -> dict:
    """Train stage 1 in ctx.work_dir (resuming from its checkpoint if present), then write the model,
    previews and meshes and, on the synthetic world, the measurements. ``on_progress(step)`` runs after
    every completed step (tests raise from it to simulate a kill); ``writers`` receive every metrics record."""
    sec = ctx.section
    t0, c0 = time.time(), time.process_time()
    bank, counts = _train_bank(ctx)
    times = {"extract": (time.time() - t0, time.process_time() - c0)}
    shard = ctx.shard if ctx.shard.group else D.Shard()
    board = open_board(ctx.work_dir, enabled=shard.is_main)     # TensorBoard beside metrics.jsonl
    tr = TrainingRun(ctx.work_dir, shard, step_key="step", on_progress=on_progress, writers=(*writers, board))
    t1, c1 = time.time(), time.process_time()
    model, resumed_from, rays_done = train(ctx, bank, tr)
    times["train"] = (time.time() - t1, time.process_time() - c1)
    if not shard.is_main:       # rank 0 alone writes the model, previews, meshes and measurements
        return {"rank": shard.index, "train_seconds": round(times["train"][0], 2)}
    t2 = time.time()
    metrics = _write_outputs(ctx, model, bank, counts, resumed_from, tr)
    board.image_files("previews", sorted((Path(ctx.work_dir) / "previews").glob("*.png")), sec.steps)
    if ctx.data.synthetic:
        metrics["eval_train"] = _eval_dict(T.evaluate_bank(model, bank, sec.eval_n_samples, sec.eval_instances))
        del bank                 # free the training bank before the val split is extracted
        metrics.update(_measure_val(ctx, model))
        tr.log(sec.steps, {"eval_train": metrics["eval_train"], "eval_val": metrics.get("eval_val")})
    metrics["seconds"] = {"extract": round(times["extract"][0], 2), "train": round(times["train"][0], 2),
                          "export_eval": round(time.time() - t2, 2), "total": round(time.time() - t0, 2)}
    # CPU seconds of this process (all threads): on a shared machine, wall / CPU shows the contention
    metrics["cpu_seconds"] = {"extract": round(times["extract"][1], 2), "train": round(times["train"][1], 2),
                              "total": round(time.process_time() - c0, 2)}
    if times["train"][0] > 0 and resumed_from is None:
        metrics["train_rays_per_s"] = round(rays_done / times["train"][0], 1)
    tr.finish()        # the artifact keeps model.pt; the resumable state is not needed
    board.close()
    return metrics


def _train_bank(ctx: StageContext) -> tuple[T.InstanceBank, dict]:
    """1. Extract every usable instance of the train split into the in-memory bank."""
    sec = ctx.section
    weights = section_loss_weights(sec)
    uses_lidar, uses_depth = weights.lidar != 0.0, weights.depth != 0.0
    ds = KittiDataset(ctx.data.root, ctx.cfg.dataset.train_split, ctx.cfg.dataset,
                      load_lidar=uses_lidar, load_depth=uses_depth, synthetic=ctx.data.synthetic)
    recs, counts = extract_records(ds, sec, ctx.progress, "stage1 extract train")
    if not recs:
        raise RuntimeError(f"stage1: no usable instances in {ctx.data.root} split {ctx.cfg.dataset.train_split}")
    bank = T.pack_bank(recs, torch.device(ctx.device), use_lidar=uses_lidar, use_depth=uses_depth,
                       fg_weight=sec.fg_sample_weight, boundary_weight=sec.boundary_sample_weight,
                       point_weight=sec.point_sample_weight)
    # train-split instance rows with / without a mask, and why (KINS: neurocs.data.dataset.KittiDataset.mask_counts)
    counts["masks"] = ds.mask_counts() or {"format": "png", "rows": counts["seen"],
                                           "with_mask": counts["seen"] - counts["empty_mask"]}
    return bank, counts


def train(ctx: StageContext, bank: T.InstanceBank, tr: TrainingRun) -> tuple[ShapeModel, int | None, int]:
    """2. The training loop (one process = a world of one; under torchrun each rank computes its share of
    every global batch, :func:`stage1_shape.train.training_step_shard`). Returns (model, the step it
    resumed from or None, rays rendered by this call)."""
    sec, dev, seed = ctx.section, torch.device(ctx.device), int(ctx.cfg.run.seed)
    weights = section_loss_weights(sec)
    model = build_model(sec, seed).to(dev)
    opt = _make_optimizer(model, sec)
    gen = torch.Generator(device=dev).manual_seed(seeds.stage1_seed(seed))
    acc: dict = {"n": 0}
    resumed_from = tr.resume(lambda ck: _restore(ck, tr.checkpoint_path, model, opt, gen, acc, sec), map_location=dev)
    step = resumed_from or 0
    core = T.ShardStep(model, weights, sec.n_samples, sec.prior_d, tr.shard.count)
    step_fn = tr.wrap(core, dev)
    model.train()
    t1, rays_done = time.time(), 0
    bar = progress_bar(total=sec.steps, initial=step, desc="stage1 train", disable=not ctx.progress, unit="step")
    while step < sec.steps:
        f = _set_lr(opt, sec, step)
        loss_t, share, names, rays = T.training_step_shard(
            step_fn, core, bank, instances_per_batch=sec.instances_per_batch, rays_per_instance=sec.rays_per_instance,
            prior_points=sec.prior_points, generator=gen, rank=tr.shard.index)
        opt.zero_grad(set_to_none=True)
        loss_t.backward()
        opt.step()
        glob = global_terms(share, tr.shard)                 # the global weighted total and unweighted terms
        loss, terms = float(glob[0]), {k: float(v) for k, v in zip(names, glob[1:])}
        step += 1
        rays_done += rays
        if not math.isfinite(loss):
            raise FloatingPointError(f"stage1: loss is {loss} at step {step} (terms {terms})")
        acc["n"] = acc.get("n", 0) + 1
        acc["loss"] = acc.get("loss", 0.0) + loss
        for k, v in terms.items():
            acc[k] = acc.get(k, 0.0) + v
        if step % sec.log_every == 0 or step == sec.steps:
            n = acc.pop("n")
            el = time.time() - t1
            tr.log(step, {"lr_factor": round(f, 6), **{k: v / n for k, v in acc.items()},
                          "rays_per_s": round(rays_done / el, 1) if el > 0 else None})
            acc = {"n": 0}
        if step % sec.checkpoint_every == 0 or step == sec.steps:
            tr.save(_checkpoint_state(model, opt, gen, step, acc, sec))
        bar.update(1)
        if step % 5 == 0:
            bar.set_postfix(loss=f"{loss:.4f}", **{k: f"{v:.4f}" for k, v in terms.items() if k in ("occ", "rgb")})
        tr.progress(step)
    bar.close()
    return model, resumed_from, rays_done


def _write_outputs(ctx: StageContext, model: ShapeModel, bank: T.InstanceBank, counts: dict,
                   resumed_from: int | None, tr: TrainingRun) -> dict:
    """3. model.pt, previews and meshes; returns the artifact's metrics so far."""
    sec, work = ctx.section, Path(ctx.work_dir)
    model.eval()
    meta = {"crop_size": sec.crop_size, "box_enlarge": sec.box_enlarge, "n_samples": sec.eval_n_samples,
            "train_n_samples": sec.n_samples, "ray_max_side": sec.ray_max_side, "variant": sec.variant,
            "steps": sec.steps, "encoder_input": "stage1_shape.encoder_input.encoder_input (RGB/255 + visible mask)",
            "stage_key": ctx.key, "seed": int(ctx.cfg.run.seed)}
    save_shape_model(work / "model.pt", model, meta)
    previews = write_previews(model, bank, work / "previews", sec.preview_instances, sec.eval_n_samples)
    meshes = write_meshes(model, bank, work / "meshes", sec.mesh_instances, sec.mesh_resolution, sec.mesh_threshold)
    metrics: dict = {"instances": bank.num_instances, "pixels": bank.num_pixels,
                     "hq_instances": int(bank.hq.sum()), "skipped_empty_mask": counts["empty_mask"],
                     "skipped_no_ray": counts["no_ray"], "steps": sec.steps, "variant": sec.variant,
                     "active_losses": section_loss_weights(sec).active(), "resumed_from_step": resumed_from,
                     "previews": len(previews), "mesh_triangles": meshes, "masks": counts.get("masks")}
    if tr.shard.distributed:
        metrics["processes"] = tr.shard.count
    last = tr.records()
    if last:
        metrics["final"] = {k: v for k, v in last[-1].items() if k != "step"}
    return metrics


def _measure_val(ctx: StageContext, model: ShapeModel) -> dict:
    """4. On the synthetic world: occupancy IoU and exact-NOCS error on held-out val instances."""
    sec = ctx.section
    out = {}
    vds = KittiDataset(ctx.data.root, ctx.cfg.dataset.val_split, ctx.cfg.dataset, load_lidar=False,
                       load_depth=False, synthetic=True)
    vrecs, _ = extract_records(vds, sec, ctx.progress, "stage1 extract val", sec.eval_instances)
    if vrecs:
        vbank = T.pack_bank(vrecs, torch.device(ctx.device), use_lidar=False, use_depth=False)
        out["eval_val"] = _eval_dict(T.evaluate_bank(model, vbank, sec.eval_n_samples))
    return out


def data_reads(cfg) -> DataReads:
    """What stage 1 reads of the data (its cache key covers these files): the train split's images, labels,
    calibration and masks, and its Lidar / depth completion when the variant's losses use them (the val
    split only on the synthetic world, whose frames its identity names)."""
    w = section_loss_weights(cfg.stage1)
    parts = ("image", "label", "calib", "masks") + (("velodyne",) if w.lidar != 0.0 else ()) + (
        ("depth",) if w.depth != 0.0 else ())
    return DataReads(splits=(cfg.dataset.train_split,), frames=parts)


def check_inputs(cfg, data: DataSource) -> list[str]:
    """What stage 1 reads that is missing: the frames of the train split (with instance masks) and its list."""
    return kitti_root_problems(cfg, data, masks=True) + split_file_problems(data, (cfg.dataset.train_split,))


STAGE = StageSpec(name="stage1_shape", number=1, section="stage1", inputs=lambda cfg: (), run=run,
                  title="category shape model", scale="ddp", data_reads=data_reads, check_inputs=check_inputs,
                  report=report.section)
