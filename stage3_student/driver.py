"""Stage 3 driver: train the crop student on the stage-2 label HDF5; publish ``model.pt``.

Artifact (ctx.work_dir, renamed to the artifact folder on return):
  model.pt        {"kwargs", "state_dict", "meta": {crop_size, enlarge, mask_context, backbone, ...}}
                  (:func:`stage3_student.model.load_student`)
  holdout_frames.txt  the train-split frames held out of training (``holdout_fraction``; one id per line):
                  stage 4 measures the student's PnP errors there to calibrate ``pnp_fusion_ivw``
  metrics.jsonl   one line per epoch: losses, throughput, data-wait fraction, validation metrics
  checkpoint.pt   resumable state (model, optimizer, epoch, metrics), written atomically after each
                  epoch; a killed run resumes from it (the epoch order, augmentation and PnP randomness
                  are functions of (seed, epoch), so a resumed run repeats what the killed one would do)

Validation (every ``val_every`` epochs), on the val split's GT boxes (no jitter), flip TTA if ``val_tta``:
* against the *exact* NOCS of the synthetic world (``ctx.data.synthetic``), prefix ``exact_``;
* against ``labels_<dataset.val_split>.h5`` of the stage-2 artifact when it exists, prefix ``labels_``:
  NOCS error x size in cm over GT-mask pixels (median, p90), mask IoU (mean over instances, fg_prob > 0.5),
  and the Spearman correlation of the predicted score with the true 3D IoU of the PnP box (size
  perturbed by ``size_noise`` with a fixed seed).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from neurocs.train import collective as C
from neurocs import geometry as geo
from neurocs.utils import seeds
from neurocs.utils.atomic import atomic_torch_save, atomic_write_text
from neurocs.data.splits import HOLDOUT_FILE, holdout_text
from neurocs.data.dataset import KittiDataset, crop_resize, crop_window
from neurocs.data.labels_h5 import label_file_name
from neurocs.run.stage import (DataReads, DataSource, StageContext, StageSpec, kitti_root_problems,
                           split_file_problems)
from neurocs.train.tb import open_board
from neurocs.train.training import MetricsWriter, ProgressHook, TrainingRun, global_terms

from .data import BatchLoader, CropParams, ImageCache, LabelSet, amodal_target
from .losses import (LossTerms, PnPOptions, mask_loss, nocs_bins_loss, nocs_channel_weights, nocs_loss, pnp_on_batch,
                     score_loss, uncertainty_nll)
from neurocs.utils.hw import resolve_bf16

from .model import Student, load_pretrained_backbone
from . import report
from .panels import write_student_panels

__all__ = ["STAGE", "run", "train_student", "train_step", "evaluate_student", "exact_label_set", "TrainResult",
           "ShardLoss", "compute_losses", "loss_denominators"]


def build_student(sec, device: str = "cpu") -> Student:
    """The student of a stage-3 config; ``bf16: auto`` autocasts to bf16 only where ``device`` has native bf16
    (neurocs.utils.hw)."""
    m = Student(backbone=sec.backbone, crop_size=sec.crop_size, enlarge=sec.enlarge, mask_context=sec.mask_context,
                decoder_channels=sec.decoder_channels, score_channels=sec.score_channels,
                bf16=resolve_bf16(sec.bf16, device), backbone_width=sec.backbone_width,
                backbone_stages=sec.backbone_stages, box_context=sec.box_context, nocs_bins=sec.nocs_bins)
    m.meta["bf16"] = m.bf16
    if sec.pretrained:
        if sec.backbone_width != 64:
            raise ValueError(f"stage3.pretrained = {sec.pretrained}: a torchvision checkpoint has the stem width 64, "
                             f"but stage3.backbone_width = {sec.backbone_width}")
        missing, _ = load_pretrained_backbone(m.backbone, sec.pretrained)
        m.meta["pretrained_missing_keys"] = len(missing)
    return m


def make_optimizer(model: torch.nn.Module, sec) -> torch.optim.Optimizer:
    """AdamW of a stage-3 config, torch's fused kernel (one pass over all parameters: 15 vs 74 ms a step
    for ResNet-18 on 2 CPU cores, bench_student) where this torch has it, the per-parameter loop otherwise."""
    try:
        return torch.optim.AdamW(model.parameters(), lr=sec.lr, weight_decay=sec.weight_decay, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.AdamW(model.parameters(), lr=sec.lr, weight_decay=sec.weight_decay)


def pnp_options(sec) -> PnPOptions:
    return PnPOptions(stride=sec.pnp_stride, num_proposals=sec.pnp_proposals, num_iter=sec.pnp_iter,
                      huber_delta=sec.pnp_huber_delta)


def lr_factor(step: int, total: int, warmup_frac: float) -> float:
    """Linear warm-up over warmup_frac of the steps, then cosine decay to 0."""
    w = max(1, int(round(warmup_frac * total)))
    if step < w:
        return (step + 1) / w
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - w) / max(1, total - w))))


def loss_denominators(batch) -> tuple[float, float, float, float]:
    """The counts that :mod:`stage3_student.losses` average over, for ``batch``: (pixels, valid NOCS pixels
    (at least 1), the same, crops) — the mask loss is a mean over pixels, the NOCS and uncertainty losses
    over valid pixels, the score loss over crops."""
    valid = max(float(batch.nocs_valid.sum()), 1.0)
    return float(batch.mask.numel()), valid, valid, float(len(batch.mask))


class ShardLoss(torch.nn.Module):
    """The loss of one rank's rows of a global batch (the student wrapped so that DDP sees one forward);
    a single process is a rank of a world of one.

    ``forward(batch, normals, gen, dens)`` -> (world * this rank's share of the global total, shares [5] of
    (total, mask, nocs, unc, score)). Each term is the function of :mod:`stage3_student.losses` on the
    rank's rows times (the rank's count / the global count ``dens`` [4], see :func:`loss_denominators`):
    the shares of all ranks sum to the loss of the global batch, DDP's gradient average is its gradient,
    and for a world of one every factor is exactly 1. The PnP of the score targets runs on the rank's rows
    with the rank's rows of the global size-noise draws ``normals`` [rows, 3]."""

    def __init__(self, model: Student, sec, opts: PnPOptions, world: int):
        super().__init__()
        self.model, self.sec, self.opts, self.world = model, sec, opts, int(world)

    def terms(self, batch, normals, gen, dens, with_score: bool = True) -> tuple[LossTerms, object]:
        """(this rank's shares as LossTerms, the prediction). ``with_score`` False skips the score targets'
        PnP and the score loss (a step between ``sec.score_every``-th ones; its score term is 0)."""
        sec, model = self.sec, self.model
        pred = model(batch.crops)
        f = torch.tensor(loss_denominators(batch), dtype=dens.dtype, device=dens.device) / dens   # exactly 1 for one rank
        lm = mask_loss(pred.fg_prob, batch.mask, sec.mask_loss, pred.mask_logit) * f[0]
        cw = None if sec.nocs_weighting == "nocs" else nocs_channel_weights(
            torch.from_numpy(geo.dims_hwl_to_lhw(batch.box[:, :3].cpu().numpy())).to(pred.nocs.device), sec.nocs_weighting)
        if pred.nocs_logits is not None:
            ln = nocs_bins_loss(pred.nocs_logits, batch.nocs, batch.nocs_valid, cw) * f[1]
        else:
            ln = nocs_loss(pred.nocs, batch.nocs, batch.nocs_valid, sec.nocs_loss, cw) * f[1]
        lu = uncertainty_nll(pred.log_sigma, pred.nocs, batch.nocs, batch.nocs_valid) * f[2]
        ls = torch.zeros((), device=lm.device)
        if sec.score_head and with_score:
            tg = pnp_on_batch(pred, batch, sec.size_noise, None, self.opts, gen, normals=normals)
            ls = score_loss(model.predict_iou(pred, tg.jac_map), tg.iou) * f[3]
        total = sec.w_mask * lm + sec.w_nocs * ln + sec.w_unc * lu + sec.w_score * ls
        return LossTerms(total, lm, ln, lu, ls), pred

    def forward(self, batch, normals, gen, dens, with_score: bool = True):
        t, _ = self.terms(batch, normals, gen, dens, with_score)
        return self.world * t.total, torch.stack([t.total, t.mask, t.nocs, t.unc, t.score.to(t.total.dtype)]).detach()


def compute_losses(model: Student, batch, sec, rng: np.random.Generator, gen: torch.Generator,
                   opts: PnPOptions, with_score: bool = True) -> tuple[LossTerms, object]:
    """The loss terms of one whole batch in one process (:class:`ShardLoss` of a world of one) and the
    prediction; the score targets' size noise is drawn from rng (``with_score``: as :func:`train_step`)."""
    normals = rng.standard_normal((len(batch.mask), 3)) if sec.score_head else None
    dens = torch.tensor(loss_denominators(batch), device=batch.crops.device)
    return ShardLoss(model, sec, opts, 1).terms(batch, normals, gen, dens, with_score)


# ---------------------------------------------------------------------------------------------- evaluation

FEW_POINTS_MIN = 8   # stage 4's MIN_POINTS: fewer foreground pixels in a crop and its PnP is not attempted

def exact_label_set(ds: KittiDataset, enlarge: float, size: int, progress: bool = False,
                    amodal: bool = False) -> tuple[LabelSet, ImageCache]:
    """A LabelSet of the split's instances with the *exact* NOCS / visible mask of the synthetic world,
    sampled (nearest) at the crop pixel centres of ``crop_window(bbox, enlarge)`` at ``size`` — the windows
    evaluation crops use, so no resampling error enters the reference. ``amodal`` (a student of
    ``mask_target: amodal``): the mask is the exact amodal (unoccluded) mask and ``labelled`` the visible
    one, so the mask is judged against the amodal silhouette and the NOCS still on the visible pixels, the
    only ones whose exact NOCS is the instance's own. The set carries the labels' occlusion / truncation
    levels (``mask_target: amodal_occluded`` judges a car its label calls fully visible on its visible mask)."""
    from neurocs.utils.progress import progress_bar as tqdm  # tqdm on a terminal, a line every N s in a log
    fids, rows, wins, boxes, bboxes, P2s, nocs, masks, visible, occl, trunc = [], [], [], [], [], [], [], [], [], [], []
    imgs: dict[str, np.ndarray] = {}
    for fid in tqdm(ds.frame_ids, desc="exact val", disable=not progress, leave=False):
        fr = ds.frame(fid)
        if fr.exact is None:
            raise ValueError(f"frame {fid}: the synthetic world has no exact NOCS for it")
        rs = ds.instance_rows(fr.labels)
        if len(rs) == 0:
            continue
        imgs[fid] = fr.image
        L = fr.labels
        for r in rs:
            win = crop_window(L.bbox[r], enlarge)
            fids.append(fid)
            rows.append(r)
            wins.append(win)
            boxes.append(np.concatenate([L.dims[r], L.loc[r], [L.ry[r]]]))
            bboxes.append(L.bbox[r])
            occl.append(int(L.occluded[r]))
            trunc.append(float(L.truncated[r]))
            P2s.append(fr.calib.P2)
            nocs.append(crop_resize(fr.exact.nocs.astype(np.float32), win, (size, size), nearest=True).astype(np.float16))
            vis = crop_resize((fr.exact.instance == r + 1).astype(np.uint8), win, (size, size), nearest=True)
            if amodal:
                masks.append(np.maximum(vis, crop_resize(fr.exact.amodal[r].astype(np.uint8), win, (size, size),
                                                         nearest=True)))
                visible.append(vis.astype(bool))
            else:
                masks.append(vis)
    if not fids:
        raise ValueError(f"{ds.root}: split {ds.split} has no instances for the exact evaluation")
    ls = LabelSet(path=ds.root / "exact", frame_id=np.array(fids), row=np.array(rows), window=np.array(wins),
                  box=np.array(boxes), bbox=np.array(bboxes), P2=np.array(P2s), nocs=np.stack(nocs), mask=np.stack(masks),
                  labelled=np.stack(visible) if amodal else None, occluded=np.array(occl, np.int64),
                  truncated=np.array(trunc, np.float64))
    return ls, ImageCache.from_arrays(ds.train_dir / ds.cfg.image_dir, imgs)


@torch.no_grad()
def evaluate_student(model: Student, labels: LabelSet, images: ImageCache, sec, device: str, tta: bool,
                     seed: int = 0, batch_size: int = 64, per_instance: dict | None = None) -> dict:
    """Validation metrics on GT boxes (see the module docstring). Returns a flat dict of floats.

    ``few_points_frac``: the share of instances whose crop has fewer than ``FEW_POINTS_MIN`` pixels of
    fg_prob > 0.5 (the PnP of stage 4 leaves such a detection unsolved). ``per_instance`` (a dict) receives
    per-instance arrays in label order: ``nocs_err_cm_median`` (NaN without a valid pixel), ``mask_iou``,
    ``few_points`` (bool)."""
    from scipy.stats import spearmanr
    was = model.training
    model.eval()
    params = CropParams.from_config(sec, augment=False)
    loader = BatchLoader(images, labels, params, batch_size, augment=False, drop_last=False, prefetch=0)
    rng = seeds.rng(seed, 99)
    gen = torch.Generator().manual_seed(seeds.stage3_eval_pnp_seed(seed))
    errs, ious_mask, score_pred, score_true, inst_err, fg_count = [], [], [], [], [], []
    opts = pnp_options(sec)
    for batch in loader:
        b = batch.to(device)
        pred = model.predict(b.crops, tta_flip=tta)
        lhw = torch.from_numpy(geo.dims_hwl_to_lhw(batch.box[:, :3].numpy())).float().to(device)
        e = torch.linalg.vector_norm((pred.nocs - b.nocs) * lhw[:, None, None], dim=-1) * 100.0
        errs.append(e[b.nocs_valid].float().cpu().numpy())
        valid = b.nocs_valid.flatten(1)
        inst_err.append(torch.where(valid, e.flatten(1), torch.nan).nanmedian(1).values.float().cpu().numpy())
        pf = pred.fg_prob > 0.5
        fg_count.append(pf.flatten(1).sum(1).cpu().numpy())
        gt = b.mask > 0.5
        inter = (pf & gt).flatten(1).sum(1).float()
        union = (pf | gt).flatten(1).sum(1).float()
        ious_mask.append(torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(inter)).cpu().numpy())
        if sec.score_head:
            tg = pnp_on_batch(pred, batch, sec.size_noise, rng, opts, gen)
            score_pred.append(model.predict_iou(pred, tg.jac_map).float().cpu().numpy())
            score_true.append(tg.iou.cpu().numpy())
    model.train(was)
    err = np.concatenate(errs) if errs else np.zeros(0)
    few = np.concatenate(fg_count) < FEW_POINTS_MIN
    out = {"instances": float(len(labels)),
           "nocs_err_cm_median": float(np.median(err)) if len(err) else float("nan"),
           "nocs_err_cm_p90": float(np.percentile(err, 90)) if len(err) else float("nan"),
           "mask_iou": float(np.concatenate(ious_mask).mean()),
           "few_points_frac": float(few.mean())}
    if per_instance is not None:        # the per-instance figures behind the means (breakdowns)
        per_instance.update(nocs_err_cm_median=np.concatenate(inst_err), mask_iou=np.concatenate(ious_mask),
                            few_points=few)
    if score_pred:
        sp, st = np.concatenate(score_pred), np.concatenate(score_true)
        rho = spearmanr(sp, st).statistic if (sp.std() > 0 and st.std() > 0) else float("nan")
        out.update(score_spearman=float(rho), pnp_iou_mean=float(st.mean()), score_mean=float(sp.mean()))
    return out


# ---------------------------------------------------------------------------------------------- training

@dataclass
class TrainResult:
    model: Student
    history: list[dict]       # one dict per epoch (what metrics.jsonl holds)
    seconds: float            # training wall time of this call (excluding resumed epochs)
    resumed_from: int         # epochs already done when this call started
    training: TrainingRun | None = None   # its resumable state: ``finish()`` once the artifact is written


def train_student(sec, labels: LabelSet, images: ImageCache, work_dir: Path, *, device: str = "cpu", seed: int = 0,
                  progress: bool = False, val_sets: dict | None = None, shard: C.Shard = C.Shard(),
                  on_progress: ProgressHook | None = None, writers: tuple[MetricsWriter, ...] = ()) -> TrainResult:
    """Train (or resume) the student. val_sets: {prefix: (LabelSet, ImageCache)} evaluated each
    ``val_every`` epochs. on_progress(epoch) runs after each saved epoch (tests raise from it to simulate
    a kill); writers receive every metrics record (:class:`neurocs.train.training.TrainingRun`).

    One loop for one process and for torchrun (``shard.group``): every rank builds only its rows of each
    global batch of ``sec.batch_size`` crops and computes its share of the loss (:class:`ShardLoss`, through
    DistributedDataParallel when there are several ranks). BatchNorm is synchronized (SyncBatchNorm) on
    CUDA; on CPU torch has no SyncBatchNorm, so each rank normalizes over its own rows. Rank 0 alone
    validates and writes checkpoint and metrics; all ranks resume from them."""
    from neurocs.utils.progress import progress_bar as tqdm  # tqdm on a terminal, a line every N s in a log
    shard = shard if shard.group else C.Shard()
    tr = TrainingRun(work_dir, shard, step_key="epoch", on_progress=on_progress, writers=writers)
    torch.manual_seed(seeds.stage3_init_seed(seed))
    model = build_student(sec, device).to(device).to(memory_format=torch.channels_last)
    if shard.distributed and torch.device(device).type == "cuda":
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    opt = make_optimizer(model, sec)
    ema = weight_average(model, sec)
    steps_per_epoch = max(1, len(labels) // sec.batch_size) if len(labels) >= sec.batch_size else 1
    history: list[dict] = []

    def load(ck: dict) -> int:
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        if ema is not None:
            ema.load_state_dict(ck["ema"])
        history[:] = list(ck["history"])
        return int(ck["epoch"])

    start = tr.resume(load) or 0
    if min(sec.batch_size, len(labels)) < shard.count:
        raise ValueError(f"stage 3: a batch of {min(sec.batch_size, len(labels))} crops cannot be shared by "
                         f"{shard.count} processes")
    loss_fn = tr.wrap(ShardLoss(model, sec, pnp_options(sec), shard.count), device)
    val_sets = (val_sets or {}) if shard.is_main else {}          # rank 0 alone validates
    t_start = time.perf_counter()
    bar = tqdm(total=steps_per_epoch * sec.epochs, initial=start * steps_per_epoch, desc="stage3 train",
               disable=not progress)
    for epoch in range(start, sec.epochs):
        rec = _train_epoch(loss_fn, opt, images, labels, sec, epoch, steps_per_epoch, seed, shard, device, bar, ema)
        if shard.is_main and ((epoch + 1) % max(1, sec.val_every) == 0 or epoch + 1 == sec.epochs):
            judged = model if ema is None else ema.module
            for prefix, (vl, vi) in val_sets.items():
                for k2, v in evaluate_student(judged, vl, vi, sec, device, sec.val_tta, seed).items():
                    rec[f"{prefix}_{k2}"] = float(v)
        history.append(rec)
        tr.log(epoch + 1, {k: v for k, v in rec.items() if k != "epoch"})
        state = {"model": model.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch + 1, "history": history}
        if ema is not None:
            state["ema"] = ema.state_dict()
        tr.save(state)
        tr.progress(epoch + 1)
    bar.close()
    if ema is not None:                       # the published student is the weight average
        model.load_state_dict(ema.module.state_dict())
    model.eval()
    return TrainResult(model, history, time.perf_counter() - t_start, start, tr)


def weight_average(model: Student, sec):
    """The exponential moving average of the weights (and BatchNorm statistics) with decay
    ``sec.ema_decay`` per step, or None when it is 0 (:class:`torch.optim.swa_utils.AveragedModel`)."""
    if not sec.ema_decay:
        return None
    if not 0.0 < sec.ema_decay < 1.0:
        raise ValueError(f"stage3.ema_decay = {sec.ema_decay}: must be in [0, 1)")
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(sec.ema_decay), use_buffers=True)


def _train_epoch(loss_fn, opt, images: ImageCache, labels: LabelSet, sec, epoch: int, steps_per_epoch: int,
                 seed: int, shard: C.Shard, device: str, bar, ema=None) -> dict:
    """One epoch of this rank's rows; returns the epoch record (mean global terms, lr, throughput).
    The epoch order, augmentation and size noise are functions of (seed, epoch); the PnP proposals of rank
    r come from a generator of their own."""
    loss_fn.train()
    loader = BatchLoader(images, labels, CropParams.from_config(sec, augment=True), sec.batch_size, seed=seed,
                         epoch=epoch, augment=True, drop_last=True, num_workers=sec.num_workers,
                         prefetch=sec.prefetch, shard=(shard.index, shard.count))
    rng = seeds.rng(seed, epoch, 11)
    gen = torch.Generator().manual_seed(seeds.stage3_pnp_seed(seed, epoch, shard.index))
    total = steps_per_epoch * sec.epochs
    sums, n, n_score = np.zeros(5), 0, 0
    t0 = time.perf_counter()
    for k, batch in enumerate(loader):
        step = epoch * steps_per_epoch + k
        for g in opt.param_groups:
            g["lr"] = sec.lr * lr_factor(step, total, sec.warmup_frac)
        scored = score_step(sec, step)
        vals = train_step(loss_fn, opt, batch.to(device), loader.global_sizes[k], rng, gen, sec, shard, scored)
        if ema is not None:
            ema.update_parameters(ema_source(loss_fn))
        if not np.isfinite(vals[0]):
            raise FloatingPointError(f"stage 3: non-finite loss at epoch {epoch} step {k}: {vals.tolist()}")
        sums += vals
        n += 1
        n_score += int(scored)
        bar.update(1)
        bar.set_postfix(loss=f"{sums[0] / n:.4f}")
    dt = time.perf_counter() - t0
    avg = sums / max(n, 1)
    avg[4] = sums[4] / max(n_score, 1)        # the score term averages over the steps that trained it
    rec = {"epoch": epoch + 1, "loss": float(avg[0]), "mask": float(avg[1]), "nocs": float(avg[2]),
           "unc": float(avg[3]), "score": float(avg[4]), "lr": float(opt.param_groups[0]["lr"]), "seconds": dt,
           "crops_per_s": n * sec.batch_size / max(dt, 1e-9), "data_wait_frac": loader.wait_s / max(dt, 1e-9)}
    if shard.distributed:
        rec["processes"] = shard.count
    return rec


def ema_source(loss_fn) -> Student:
    """The student inside the (possibly DDP-wrapped) ShardLoss."""
    inner = getattr(loss_fn, "module", loss_fn)
    return inner.model


def score_step(sec, step: int) -> bool:
    """Whether global step ``step`` trains the score head: every ``sec.score_every``-th step (0, k, 2k, …)
    when it is on. The same on every rank (a function of the step alone), so DDP's ranks agree on which
    parameters take part (``stage3.score_every`` >= 1: the config's range check)."""
    return bool(sec.score_head) and step % sec.score_every == 0


def train_step(loss_fn, opt, batch, global_size: int, rng: np.random.Generator, gen: torch.Generator, sec,
               shard: C.Shard, with_score: bool = True) -> np.ndarray:
    """One optimizer step on this rank's rows of a global batch of ``global_size`` crops. Every rank draws
    the global batch's size noise (same rng; drawn on every step, so the stream does not depend on
    ``sec.score_every``) and keeps its rows. ``with_score`` False skips the score targets' PnP and the
    score loss (the score head's parameters get no gradient and AdamW leaves them as they are). Returns the
    global (total, mask, nocs, unc, score): the sum of the ranks' shares."""
    a, b = C.shard_range(global_size, shard.index, shard.count)
    normals = rng.standard_normal((global_size, 3))[a:b] if sec.score_head else None
    pixels = float(global_size * batch.mask.shape[1] * batch.mask.shape[2])
    valid = float(C.all_reduce_sum(batch.nocs_valid.sum().double().cpu().reshape(1), shard)[0])
    dens = torch.tensor([pixels, max(valid, 1.0), max(valid, 1.0), float(global_size)], device=batch.crops.device)
    loss, share = loss_fn(batch, normals, gen, dens, with_score)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return global_terms(share, shard)


def run(ctx: StageContext) -> dict:
    sec = ctx.section
    cfg = ctx.cfg
    lab_dir = Path(ctx.inputs["stage2_labels"])
    train_path = lab_dir / label_file_name(cfg.dataset.train_split)
    if not train_path.is_file():
        have = sorted(p.name for p in lab_dir.glob("labels_*.h5"))
        raise FileNotFoundError(f"{train_path}: stage 3 trains on dataset.train_split = {cfg.dataset.train_split!r}, "
                                f"but the stage-2 artifact holds {have or 'no label files'} (stage2.splits "
                                f"{list(cfg.stage2.splits)}: list 'train' there)")
    labels, holdout = LabelSet.load(train_path).holdout(sec.holdout_fraction, cfg.run.seed)
    labels = labels.frame_fraction(sec.train_fraction, cfg.run.seed)
    ds_train = KittiDataset(ctx.data.root, cfg.dataset.train_split, cfg.dataset, load_lidar=False, load_depth=False)
    images = ImageCache(ds_train.train_dir / cfg.dataset.image_dir, labels.frame_id, progress=ctx.progress)
    val_sets = {}
    val_path = lab_dir / label_file_name(cfg.dataset.val_split)
    if val_path.exists():
        vl = LabelSet.load(val_path)
        val_sets["labels"] = (vl, ImageCache(ds_train.train_dir / cfg.dataset.image_dir, vl.frame_id))
    if ctx.data.synthetic and ctx.shard.is_main:
        ds_val = KittiDataset(ctx.data.root, cfg.dataset.val_split, cfg.dataset, load_lidar=False, load_depth=False,
                              synthetic=True)
        val_sets["exact"] = exact_label_set(ds_val, sec.enlarge, sec.crop_size, ctx.progress,
                                            amodal=amodal_target(sec.mask_target))
    shard = ctx.shard
    board = open_board(ctx.work_dir, enabled=shard.is_main)     # TensorBoard beside metrics.jsonl
    res = train_student(sec, labels, images, ctx.work_dir, device=ctx.device, seed=cfg.run.seed,
                        progress=ctx.progress, val_sets=val_sets, shard=shard, writers=(board,))
    if not shard.is_main:
        return {"rank": shard.index, "train_seconds": round(res.seconds, 2)}
    meta = {"crop_size": sec.crop_size, "enlarge": sec.enlarge, "mask_context": sec.mask_context,
            "backbone": sec.backbone, "train_instances": len(labels), "epochs": sec.epochs,
            "labels_file": train_path.name, "key": ctx.key, "holdout_frames": len(holdout), **res.model.meta}
    res.model.meta = meta
    # the held-out train frames (never trained on): stage 4 measures the student's PnP errors there
    atomic_write_text(Path(ctx.work_dir) / HOLDOUT_FILE, holdout_text(holdout))
    atomic_torch_save(res.model.checkpoint(meta), Path(ctx.work_dir) / "model.pt")
    res.training.finish()
    panels = write_student_panels(res.model, val_sets, sec, ctx.device, Path(ctx.work_dir))   # student vs labels
    board.image_files("student", panels, sec.epochs)
    board.close()
    last = res.history[-1] if res.history else {}
    out = {"train_instances": len(labels), "holdout_frames": len(holdout), "epochs": sec.epochs,
           "train_seconds": round(res.seconds, 2), "resumed_from_epoch": res.resumed_from}
    if shard.distributed:
        out["processes"] = shard.count
    out.update({k: (round(v, 5) if isinstance(v, float) else v) for k, v in last.items() if k != "epoch"})
    return out


def check_inputs(cfg, data: DataSource) -> list[str]:
    """What stage 3 reads that is missing: the frames of the train and val splits, their lists and the
    pretrained backbone weights (``stage3.pretrained``)."""
    bad = kitti_root_problems(cfg, data) + split_file_problems(data, (cfg.dataset.train_split, cfg.dataset.val_split))
    if cfg.stage3.pretrained and not Path(cfg.stage3.pretrained).is_file():
        bad.append(f"{cfg.stage3.pretrained}: stage3.pretrained weights not found")
    return bad


def data_reads(cfg) -> DataReads:
    """What stage 3 reads of the data besides the label HDF5: the frames of the train and val splits
    (images; labels, calibration and masks counted too, so that a reader added later is covered) and the
    pretrained backbone weights."""
    return DataReads(splits=(cfg.dataset.train_split, cfg.dataset.val_split),
                     frames=("image", "label", "calib", "masks"), files=(cfg.stage3.pretrained,))


STAGE = StageSpec(name="stage3_student", number=3, section="stage3", inputs=lambda cfg: ("stage2_labels",), run=run,
                  data_reads=data_reads, check_inputs=check_inputs, report=report.section,
                  title="crop NOCS student", scale="ddp")
