"""Stage 4's sources: the base detector's detections of a split, the 2D-3D correspondences of each NOCS source
(``student``: the stage-3 crop student, with and without flip TTA; ``oracle``: the synthetic world's exact
NOCS) and their batched PnP solutions, with the score head's predicted IoU at the solution.

Under torchrun (``ctx.shard.group``) each rank gathers the correspondences (student forward passes) of
its contiguous block of frames; the blocks are all-gathered in frame order, rank 0 solves every detection
with the one seeded generator of the unsharded run and broadcasts the solutions, and each rank runs the
score head on its own frames.
"""
from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from neurocs.train import collective as D
from neurocs import geometry as geo
from neurocs.data import kitti
from neurocs.data.dataset import KittiDataset
from neurocs.utils.progress import progress_bar as tqdm  # tqdm on a terminal, a line every N s in a log
from neurocs.utils.seeds import stage4_solve_seed
from neurocs.run.stage import PipelineError, StageContext
from stage4_localize import analysis as A
from stage4_localize import localize as L
from stage4_localize.matching import GTMatch, match_split
from stage4_localize.pictures import nocs_picture

OTHER_CLASS = int(L.OTHER_CLASS)  # detections of another class: passed through untouched, not counted
PRED_BATCH = 64  # crops per student forward pass


@dataclass
class Setup:
    """What every split of one stage-4 run shares (made once by :func:`stage4_localize.driver.make_setup`)."""
    classes: tuple[str, ...]                    # dataset.classes: the evaluated classes
    student: Any = None                         # the stage-3 student (nocs_source = student), else None
    jacobian_map: Callable | None = None        # stage3_student.model.jacobian_map, beside the student
    want_oracle: bool = False                   # also the exact-NOCS correspondences (synthetic world)
    pictures: dict[str, set[str]] = field(default_factory=dict)     # split -> the frames drawn
    split_calibration: dict | None = None       # the detector's profiles on stage4.detector_calibration's split
    pnp_calibration: dict | None = None         # the student's PnP error profile on stage 3's held-out frames


@dataclass
class SplitDetections:
    """All detections of one split, flattened in frame order."""
    frame_ids: list[str]                      # the split's frames (in order)
    dets: dict[str, kitti.Labels]             # frame id -> the detector's rows (sanitized)
    frame_of: np.ndarray                      # [N] index into frame_ids
    row_of: np.ndarray                        # [N] row in that frame's detections
    b: np.ndarray                             # [N, 3] camera-2 offset of the detection's frame
    dims: np.ndarray                          # [N, 3] detector h w l
    depth: np.ndarray                         # [N] detector direct depth d (location z)
    score: np.ndarray                         # [N] detector score
    base_center: np.ndarray                   # [N, 3] detector box centre
    base_ry: np.ndarray                       # [N]
    in_class: np.ndarray                      # [N] bool: type in dataset.classes
    dropped: list[str] = field(default_factory=list)   # sanitize_detections reasons
    missing_files: int = 0


def read_detections(det_dir: Path, frame_ids: list[str], classes, calibs: dict[str, np.ndarray]) -> SplitDetections:
    """Read the base detector's result files of a split (16 columns; missing file = no detections)."""
    if not det_dir.is_dir():
        raise PipelineError(f"stage4: base-detector results {det_dir} not found (expected <detections>/<split>/NNNNNN.txt)")
    dets, dropped, missing = {}, [], 0
    cols = {k: [] for k in ("frame_of", "row_of", "b", "dims", "depth", "score", "center", "ry", "cls")}
    for fi, fid in enumerate(frame_ids):
        p = det_dir / f"{fid}.txt"
        if p.exists():
            d, why = kitti.sanitize_detections(kitti.read_label(p, result=True), p)
            dropped.extend(why)
        else:
            d, missing = kitti.Labels(), missing + 1
        dets[fid] = d
        _, b = geo.split_p2(calibs[fid])
        for r in range(len(d)):
            cols["frame_of"].append(fi)
            cols["row_of"].append(r)
            cols["b"].append(b)
            cols["dims"].append(d.dims[r])
            cols["depth"].append(d.loc[r, 2])
            cols["score"].append(d.score[r])
            cols["center"].append(geo.bottom_center_to_center(d.loc[r], d.dims[r]))
            cols["ry"].append(d.ry[r])
            cols["cls"].append(d.type[r] in classes)
    if missing:
        warnings.warn(f"stage4: {missing} of {len(frame_ids)} frames have no result file in {det_dir} "
                      f"(treated as frames without detections)")
    for w in dropped[:5]:
        warnings.warn(f"stage4: dropped detection {w}")
    n = len(cols["frame_of"])

    def arr(k, shape):
        return np.asarray(cols[k], np.float64).reshape(shape) if n else np.zeros(shape)
    return SplitDetections(frame_ids=list(frame_ids), dets=dets, frame_of=np.asarray(cols["frame_of"], np.int64),
                           row_of=np.asarray(cols["row_of"], np.int64), b=arr("b", (n, 3)), dims=arr("dims", (n, 3)),
                           depth=arr("depth", (n,)), score=arr("score", (n,)), base_center=arr("center", (n, 3)),
                           base_ry=arr("ry", (n,)), in_class=np.asarray(cols["cls"], bool).reshape(n),
                           dropped=dropped, missing_files=missing)


def open_split(ctx: StageContext, split: str, classes, frame_ids: list[str] | None = None,
               listed_in: Path | None = None) -> tuple[KittiDataset, SplitDetections]:
    """The split's dataset and the base detector's detections of its frames (or of ``frame_ids``, which must
    belong to the split: an error naming ``listed_in``, the file that lists them, otherwise)."""
    ds = KittiDataset(ctx.data.root, split, ctx.cfg.dataset, load_lidar=False, load_depth=False)
    ids = ds.frame_ids if frame_ids is None else list(frame_ids)
    unknown = sorted(set(ids) - set(ds.frame_ids))
    if unknown:
        raise PipelineError(f"{listed_in}: frames {unknown[:5]} are not in the {split} split")
    calibs = {fid: kitti.read_calib(ds.train_dir / "calib" / f"{fid}.txt").P2 for fid in ids}
    return ds, read_detections(ctx.data.detections / split, ids, classes, calibs)


def match_gt(ds: KittiDataset, sd: SplitDetections, classes) -> GTMatch:
    """Every detection's GT box (greedy 2D IoU >= MATCH_IOU over the label files of its frames)."""
    labels = {fid: kitti.read_label(ds.train_dir / "label_2" / f"{fid}.txt") for fid in sd.frame_ids}
    return match_split(sd.frame_of, sd.row_of, sd.frame_ids, {f: d.bbox for f, d in sd.dets.items()},
                         labels, classes, L.MATCH_IOU)


# ------------------------------------------------------------------------------------------ correspondences

def oracle_frame(frame, det: kitti.Labels, classes) -> tuple[list[L.Correspondences], np.ndarray]:
    """Exact-NOCS correspondences of one frame's detections and their pre-status (NO_MATCH where no GT
    row of the category overlaps by 2D IoU >= 0.5; greedy matching)."""
    ex = frame.exact
    if ex is None:
        raise PipelineError(f"stage4: frame {frame.frame_id} has no exact NOCS (nocs_source=oracle needs the synthetic world)")
    K, _ = geo.split_p2(frame.calib.P2)
    gt = frame.labels
    gt_rows = np.flatnonzero(np.isin(gt.type, classes))
    match = L.match_greedy(det.bbox, gt.bbox[gt_rows])
    corrs, pre = [], np.zeros(len(det), np.int64)
    for r in range(len(det)):
        if match[r] < 0:
            corrs.append(L.Correspondences.empty())
            pre[r] = L.NO_MATCH
            continue
        row = int(gt_rows[match[r]])
        corrs.append(L.oracle_correspondences(det.bbox[r], det.dims[r], ex.instance, ex.nocs, row + 1, K))
    return corrs, pre


def _map_pred(pred, fn):
    """Apply fn to every tensor field of a StudentPrediction (a dataclass)."""
    return dataclasses.replace(pred, **{f.name: fn(getattr(pred, f.name)) for f in dataclasses.fields(pred)
                                        if torch.is_tensor(getattr(pred, f.name))})


def _cat_preds(preds):
    if len(preds) == 1:
        return preds[0]
    first = preds[0]
    return dataclasses.replace(first, **{f.name: torch.cat([getattr(p, f.name) for p in preds])
                                         for f in dataclasses.fields(first) if torch.is_tensor(getattr(first, f.name))})


@torch.inference_mode()
def student_predict(student, image: np.ndarray, boxes: np.ndarray, tta_flip: bool, device: str):
    """Crops and predictions of one frame's boxes [B, 4] -> (prediction on CPU, windows [B, 4])."""
    crops, windows = student.make_crops(image, boxes)
    preds = []
    for s in range(0, len(crops), PRED_BATCH):
        p = student.predict(crops[s:s + PRED_BATCH].to(device), tta_flip)
        preds.append(_map_pred(p, lambda t: t.detach().float().cpu()))
    return _cat_preds(preds), np.asarray(windows)


def student_correspondences(pred, windows, det: kitti.Labels, K, fg_threshold: float) -> list[L.Correspondences]:
    fg, nocs, w = pred.fg_prob.numpy(), pred.nocs.numpy(), pred.weight.numpy()
    return [L.crop_correspondences(nocs[r], fg[r], w[r], windows[r], det.dims[r], K, fg_threshold)
            for r in range(len(det))]


@dataclass
class Gathered:
    """Everything stage 4 collects per detection before solving (flat over a split)."""
    corr: dict                      # source -> [N] Correspondences ("student", "student_no_tta", "oracle")
    pre: dict                       # source -> [N] pre-status (OTHER_CLASS, NO_MATCH or SOLVED)
    preds: dict                     # frame id -> (student prediction, windows)
    preds_no_tta: dict
    nocs_pics: dict                 # frame id -> NOCS picture
    nocs_records: dict              # detection index -> analysis.nocs_error_record (synthetic world, student)


def _student_nocs_records(frame, idx, pred, windows, gt: GTMatch, fg_threshold) -> dict:
    """Per matched detection of one frame (idx: its flat detection indices): its NOCS record against the
    exact NOCS (analysis module), on the split's GT match."""
    ex, labels = frame.exact, frame.labels
    out = {}
    fg, nocs, ls = pred.fg_prob.numpy(), pred.nocs.numpy(), pred.log_sigma.numpy()
    for r in np.flatnonzero(gt.matched[idx]):
        g = int(gt.row[idx[r]])
        rec = A.nocs_error_record(nocs[r], fg[r], ls[r], windows[r], ex.nocs, ex.instance, g + 1, labels.dims[g],
                                  fg_threshold)
        if rec is not None:
            out[int(idx[r])] = rec
    return out


def gather(ctx: StageContext, setup: Setup, ds: KittiDataset, sd: SplitDetections, split: str,
           gt: GTMatch | None = None, no_tta: bool = True) -> Gathered:
    """Correspondences of every detection of this rank's frames from each NOCS source (merged over ranks);
    with the split's GT match ``gt`` on the synthetic world also the student's NOCS records."""
    sec, classes, student = ctx.section, setup.classes, setup.student
    N = len(sd.frame_of)
    g = Gathered({"student": [], "student_no_tta": [], "oracle": []}, {}, {}, {}, {}, {})
    g.pre = {k: np.zeros(N, np.int64) for k in g.corr}
    pictures = setup.pictures[split]
    lo, hi = ctx.shard.range(len(sd.frame_ids))      # this rank's block of frames (all of them unsharded)
    for fi, fid in enumerate(tqdm(sd.frame_ids, desc=f"stage4 {split}: correspondences", disable=not ctx.progress)):
        det = sd.dets[fid]
        if not lo <= fi < hi or (len(det) == 0 and fid not in pictures):
            continue
        idx = np.flatnonzero(sd.frame_of == fi)
        frame = ds.frame(fid)
        K, _ = geo.split_p2(frame.calib.P2)
        other = ~np.isin(det.type, classes)
        if setup.want_oracle:
            c, p = oracle_frame(frame, det, classes)
            g.corr["oracle"].extend(L.subsample(x, sec.max_points) for x in c)   # bound memory early
            g.pre["oracle"][idx] = np.where(other, OTHER_CLASS, p)
        if student is not None and len(det):
            for key, tta, store in (("student", sec.tta_flip, g.preds), ("student_no_tta", False, g.preds_no_tta)):
                if key == "student_no_tta" and not (sec.tta_flip and no_tta):
                    continue
                pred, win = student_predict(student, frame.image, det.bbox, tta, ctx.device)
                store[fid] = (pred, win)
                g.corr[key].extend(L.subsample(x, sec.max_points)
                                   for x in student_correspondences(pred, win, det, K, sec.fg_threshold))
                g.pre[key][idx] = np.where(other, OTHER_CLASS, 0)
            if frame.exact is not None and gt is not None:
                g.nocs_records.update(_student_nocs_records(frame, idx, *g.preds[fid], gt, sec.fg_threshold))
        if fid in pictures:
            g.nocs_pics[fid] = nocs_picture(frame, sec, classes, g.preds.get(fid))
    if ctx.shard.distributed:       # every rank gets all correspondences, in frame order
        g = _merge_gathered(g, sd, ctx.shard)
    return g


def _merge_gathered(g: Gathered, sd: SplitDetections, shard: D.Shard) -> Gathered:
    """All ranks' correspondences (each rank gathered a contiguous block of frames, so concatenating in rank
    order restores the frame order), pre-statuses (from the owner of each detection), NOCS pictures and
    NOCS records. Student predictions stay on their rank (the score head runs there)."""
    parts = D.all_gather_object((g.corr, g.pre, g.nocs_pics, g.nocs_records), shard)
    nf = len(sd.frame_ids)
    corr = {k: [c for p in parts for c in p[0][k]] for k in g.corr}
    pre = {}
    for k in g.pre:
        arr = np.zeros_like(g.pre[k])
        for r, p in enumerate(parts):
            a, b = D.shard_range(nf, r, shard.count)
            own = (sd.frame_of >= a) & (sd.frame_of < b)
            arr[own] = p[1][k][own]
        pre[k] = arr
    pics, recs = {}, {}
    for p in parts:
        pics.update(p[2])
        recs.update(p[3])
    return Gathered(corr, pre, g.preds, g.preds_no_tta, pics, recs)


# ------------------------------------------------------------------------------------------ solve

def solve_seed(cfg, name: str) -> int:
    """The seed of the PnP proposals of one source of one split (``name`` e.g. ``"val/student"``)."""
    return stage4_solve_seed(cfg.run.seed, name)


def _solve(corrs, pre, sd: SplitDetections, sec, seed, device) -> L.SolveOutput:
    out = L.solve_batched(corrs, sd.b, max_points=sec.max_points, num_proposals=sec.num_proposals,
                          points_per_proposal=sec.points_per_proposal, num_iter=sec.num_iter,
                          huber_delta=sec.huber_delta, seed=seed, device=device)
    out.status = np.where(pre != L.SOLVED, pre, out.status)
    return out


def solve_on_main(corrs, pre, sd: SplitDetections, sec, seed, device, shard: D.Shard) -> L.SolveOutput:
    """:func:`_solve` on rank 0 (one generator over all detections in order, as unsharded), broadcast."""
    if not shard.distributed:
        return _solve(corrs, pre, sd, sec, seed, device)
    return D.broadcast_object(_solve(corrs, pre, sd, sec, seed, device) if shard.is_main else None, shard)


def solve_sources(ctx: StageContext, setup: Setup, g: Gathered, sd: SplitDetections, split: str) -> dict:
    """source -> (SolveOutput, predicted IoU [N] or None). Sources: student (and student_no_tta) and/or oracle."""
    out = {}
    names = (["student"] + (["student_no_tta"] if ctx.section.tta_flip else [])) if setup.student else []
    names += ["oracle"] if setup.want_oracle else []
    for src in names:
        seed = solve_seed(ctx.cfg, f"{split}/{'no_tta' if src == 'student_no_tta' else src}")
        sol = solve_on_main(g.corr[src], g.pre[src], sd, ctx.section, seed, ctx.device, ctx.shard)
        iou = None
        if src.startswith("student") and ctx.section.use_score_head:
            preds = g.preds if src == "student" else g.preds_no_tta
            iou = _shared_iou_scores(setup.student, setup.jacobian_map, preds, sd, sol, ctx.device, ctx.shard)
        out[src] = (sol, iou)
    return out


def solve_metrics(sol: L.SolveOutput, k: np.ndarray) -> dict:
    ok = sol.status == L.SOLVED
    counted = sol.status != OTHER_CLASS
    attempted = int((counted & (sol.status != L.FEW_POINTS) & (sol.status != L.NO_MATCH)).sum())
    return {**L.status_counts(sol.status), "attempted": attempted,
            "lm_hit_iteration_cap": int((ok & ~sol.converged).sum()),
            "solve_seconds": round(sol.seconds, 4),
            "detections_per_s": round(attempted / sol.seconds, 1) if sol.seconds > 0 else None,
            "mean_points": round(float(sol.num_points[ok].mean()), 1) if ok.any() else 0.0,
            "fusion_k_median": round(float(np.nanmedian(k[ok])), 4) if ok.any() else None}


@torch.inference_mode()
def _iou_scores(student, jacobian_map, preds, sd: SplitDetections, sol: L.SolveOutput, device: str) -> np.ndarray:
    """Predicted 3D IoU per detection from the score head at the PnP solution (1 where unsolved or not
    predicted: the detector's score is kept there). preds: frame id -> (prediction, windows)."""
    out = np.ones(len(sd.frame_of))
    dev = torch.device(device)
    for fi, fid in enumerate(sd.frame_ids):
        if fid not in preds:
            continue
        idx = np.flatnonzero(sd.frame_of == fi)
        idx = idx[np.argsort(sd.row_of[idx])]
        ok = sol.status[idx] == L.SOLVED
        if not ok.any():
            continue
        sel = idx[ok]
        rows = torch.as_tensor(np.flatnonzero(ok))
        p = _map_pred(preds[fid][0], lambda t: t[rows].to(dev))

        def f32(a):
            return torch.as_tensor(np.asarray(a, np.float32), device=dev)
        jac = jacobian_map(p.nocs, f32(geo.dims_hwl_to_lhw(sd.dims[sel])), f32(sol.yaw[sel]), f32(sol.center[sel]),
                           f32(sd.b[sel]))
        iou = student.predict_iou(p, jac).float().cpu().numpy()
        out[sel] = np.clip(iou, 0.0, 1.0)
    return out


def _shared_iou_scores(student, jacobian_map, preds, sd: SplitDetections, sol: L.SolveOutput, device: str,
                       shard: D.Shard) -> np.ndarray:
    """:func:`_iou_scores` of each rank's own frames (1 elsewhere), multiplied over ranks (exact: x * 1 = x)."""
    own = _iou_scores(student, jacobian_map, preds, sd, sol, device)
    if not shard.distributed:
        return own
    out = np.ones_like(own)
    for p in D.all_gather_object(own, shard):
        out = out * p
    return out
