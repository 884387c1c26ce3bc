"""Stage 4 driver: NOCS correspondences -> batched 4-DoF PnP -> variants (score, fusion, selection) -> KITTI
results, evaluation and an error analysis.

For every split of ``section.splits`` and every base-detector detection it gathers correspondences from
the NOCS source (``student``: the stage-3 crop student; ``oracle``: the synthetic world's exact NOCS),
solves all detections of the split in big batches, and writes side-by-side variants
(:mod:`stage4_localize.variants` defines each), each evaluated and each with its counts of detections that
took the PnP box and that kept the detector's, and why:

    variants/<name>/<split>/data/         base, pnp, pnp_fusion, pnp_fusion_ivw, base_student_score, hybrid_iou,
                                          base_rescored, base_pnp_yaw, pnp_fusion_no_tta, pnp_fusion_no_score,
                                          oracle_pnp[_fusion], swap_* (oracle swaps)
    results/<split>/data/NNNNNN.txt       the primary variant (stage4.primary; pipeline.yaml: pnp_fusion_ivw;
                                          unset: pnp_fusion, or pnp without fusion)
    eval.json                             {split: {variant: AP tables + "counts" + "description" + "oracle"}}
    eval_table.txt, pr_<split>.png, pictures/<split>_<fid>.png
    analysis.json, analysis/*.png         error analysis (stage4_localize.analysis)

Calibration: the student's PnP errors on the train frames stage 3 held out of training (``holdout_frames.txt``
of its artifact), and the detector's errors (its expected IoU by depth for hybrid_iou, its error variances
for pnp_fusion_ivw) where it did not train: ``stage4.detector_calibration = crossfit`` (default) cuts the
evaluated split into two seeded halves of whole frames and calibrates each half on the other (AP per half
in eval.json); a split name calibrates on that split (optimistic on the split a detector trained on). No
calibration is ever measured on the detections it is applied to.

A PnP variant takes the PnP box for every detection with a solution; only true failures (too few
correspondences, non-finite, behind the camera or beyond 200 m; oracle: no matching GT) keep the detector's row.

Under torchrun (``ctx.shard.group``) each rank gathers the correspondences (student forward passes) of
its contiguous block of frames; the blocks are all-gathered in frame order, rank 0 solves every detection
with the one seeded generator of the unsharded run and broadcasts the solutions, each rank runs the score
head on its own frames, and rank 0 writes, evaluates and draws -- the same files as one process.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from neurocs.progress import progress_bar as tqdm  # tqdm on a terminal, a line every N s in a log

from neurocs import collective as D
from neurocs import geometry as geo
from neurocs import kitti
from neurocs import viz
from neurocs.dataset import KittiDataset
from neurocs.seeds import crossfit_halves, stage4_solve_seed
from neurocs.splits import read_holdout
from neurocs.stage import DataSource, PipelineError, StageContext, StageSpec, kitti_root_problems, split_file_problems
from stage4_localize import analysis as A
from stage4_localize import localize as L
from stage4_localize import report
from stage4_localize import variants as V

OTHER_CLASS = int(L.OTHER_CLASS)  # detections of another class: passed through untouched, not counted
PRED_BATCH = 64  # crops per student forward pass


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



# ------------------------------------------------------------------------------------------ sources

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



# ------------------------------------------------------------------------------------------ gather

@dataclass
class Gathered:
    """Everything stage 4 collects per detection before solving (flat over a split)."""
    corr: dict                      # source -> [N] Correspondences ("student", "student_no_tta", "oracle")
    pre: dict                       # source -> [N] pre-status (OTHER_CLASS, NO_MATCH or SOLVED)
    preds: dict                     # frame id -> (student prediction, windows)
    preds_no_tta: dict
    nocs_pics: dict                 # frame id -> NOCS picture
    nocs_records: dict              # detection index -> analysis.nocs_error_record (synthetic world, student)


def _student_nocs_records(frame, idx, pred, windows, gt: A.GTMatch, fg_threshold) -> dict:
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


def gather(ctx: StageContext, setup: dict, ds: KittiDataset, sd: SplitDetections, split: str,
           gt: A.GTMatch | None = None, no_tta: bool = True) -> Gathered:
    """Correspondences of every detection of this rank's frames from each NOCS source (merged over ranks);
    with the split's GT match ``gt`` on the synthetic world also the student's NOCS records."""
    sec, classes, student = ctx.section, setup["classes"], setup["student"]
    N = len(sd.frame_of)
    g = Gathered({"student": [], "student_no_tta": [], "oracle": []}, {}, {}, {}, {}, {})
    g.pre = {k: np.zeros(N, np.int64) for k in g.corr}
    pictures = setup["pictures"][split]
    lo, hi = ctx.shard.range(len(sd.frame_ids))      # this rank's block of frames (all of them unsharded)
    for fi, fid in enumerate(tqdm(sd.frame_ids, desc=f"stage4 {split}: correspondences", disable=not ctx.progress)):
        det = sd.dets[fid]
        if not lo <= fi < hi or (len(det) == 0 and fid not in pictures):
            continue
        idx = np.flatnonzero(sd.frame_of == fi)
        frame = ds.frame(fid)
        K, _ = geo.split_p2(frame.calib.P2)
        other = ~np.isin(det.type, classes)
        if setup["want_oracle"]:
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
            g.nocs_pics[fid] = _nocs_picture(frame, sec, classes, g.preds.get(fid))
    if ctx.shard.distributed:       # every rank gets all correspondences, in frame order
        g = _merge_gathered(g, sd, ctx.shard)
    return g


def _nocs_picture(frame, sec, classes, pred_win):
    if sec.nocs_source == "oracle" and frame.exact is not None:
        g = np.isin(frame.exact.instance - 1, np.flatnonzero(np.isin(frame.labels.type, classes)))
        return viz.nocs_to_rgb(frame.exact.nocs, g & (frame.exact.instance > 0))
    if pred_win is not None:
        return _paste_student_nocs(frame.image.shape[:2], *pred_win, sec.fg_threshold)
    return None


# ------------------------------------------------------------------------------------------ solve

def _seed(cfg, name: str) -> int:
    return stage4_solve_seed(cfg.run.seed, name)


def _solve(corrs, pre, sd: SplitDetections, sec, seed, device) -> L.SolveOutput:
    out = L.solve_batched(corrs, sd.b, max_points=sec.max_points, num_proposals=sec.num_proposals,
                          points_per_proposal=sec.points_per_proposal, num_iter=sec.num_iter,
                          huber_delta=sec.huber_delta, seed=seed, device=device)
    out.status = np.where(pre != L.SOLVED, pre, out.status)
    return out


def solve_sources(ctx: StageContext, setup: dict, g: Gathered, sd: SplitDetections, split: str) -> dict:
    """source -> (SolveOutput, predicted IoU [N] or None). Sources: student (and student_no_tta) and/or oracle."""
    out = {}
    names = (["student"] + (["student_no_tta"] if ctx.section.tta_flip else [])) if setup["student"] else []
    names += ["oracle"] if setup["want_oracle"] else []
    for src in names:
        seed = _seed(ctx.cfg, f"{split}/{'no_tta' if src == 'student_no_tta' else src}")
        sol = _solve_on_main(g.corr[src], g.pre[src], sd, ctx.section, seed, ctx.device, ctx.shard)
        iou = None
        if src.startswith("student") and ctx.section.use_score_head:
            preds = g.preds if src == "student" else g.preds_no_tta
            iou = _shared_iou_scores(setup["student"], setup["jacobian_map"], preds, sd, sol, ctx.device, ctx.shard)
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


# ------------------------------------------------------------------------------------------ variants

def base_of(sd: SplitDetections) -> V.Base:
    return V.Base(center=sd.base_center, dims=sd.dims, yaw=sd.base_ry, score=sd.score, depth=sd.depth, b=sd.b,
                  in_class=sd.in_class)


def build_variants(ctx: StageContext, setup: dict, sd: SplitDetections, sols: dict, gt: A.GTMatch | None,
                   cal: DetectorCalibration | None = None) -> dict:
    """name -> variants.Variant, in the order they are written and tabulated (``cal``: the detector's
    calibration for this split's detections; without it no hybrid_iou, base_rescored, pnp_fusion_ivw)."""
    base = base_of(sd)
    out = {"base": V.base_variant(base)}
    src = "student" if setup["student"] is not None else "oracle"
    for prefix, name in (("", src), ("oracle_", "oracle")):
        if name not in sols or (prefix == "oracle_" and src == "oracle"):
            continue
        sol, iou = sols[name]
        score = iou * sd.score if iou is not None else sd.score
        what = "student NOCS" if name == "student" else "exact NOCS"
        pnp = V.pnp_variant(base, sol, score, f"PnP box ({what}, detector size) wherever solved")
        out[f"{prefix}pnp"] = pnp
        out[f"{prefix}pnp_fusion"] = V.fusion_variant(base, pnp, f"{prefix}pnp + scale fusion with the detector depth")
        if prefix == "":
            out["base_pnp_yaw"] = V.base_pnp_yaw_variant(base, sol)
    if "student" in sols:
        sol, iou = sols["student"]
        fused = out["pnp_fusion"]
        out["pnp_fusion_no_score"] = V._take(base, fused.own, fused.center, fused.dims, fused.yaw, sd.score, fused.why,
                                             "pnp_fusion scored by the detector score only")
        if setup["pnp_calibration"] is not None and cal is not None:
            out["pnp_fusion_ivw"] = V.ivw_fusion_variant(
                base, out["pnp"], cal.variance, A.variance_at(setup["pnp_calibration"], sd.depth),
                f"{setup['pnp_calibration']['split']} (PnP) and {cal.source}")
            out["base_student_score"] = V.base_student_score_variant(base, out["pnp"])
        if iou is not None and cal is not None:
            out["hybrid_iou"] = V.hybrid_variant(base, fused, iou, cal.expected_iou, cal.source)
            out["base_rescored"] = V.base_rescored_variant(base, cal.expected_iou, cal.source)
    if "student_no_tta" in sols:
        sol, iou = sols["student_no_tta"]
        p = V.pnp_variant(base, sol, iou * sd.score if iou is not None else sd.score, "")
        out["pnp_fusion_no_tta"] = V.fusion_variant(base, p, "pnp_fusion without flip test-time augmentation")
    if gt is not None and gt.matched.any():
        fused = out["pnp_fusion"]
        true_iou = A.box_errors(fused.center, fused.dims, fused.yaw, gt)["iou3d"]
        out.update(V.swap_variants(base, out["pnp"], fused, gt, np.nan_to_num(true_iou)))
    return out


def variant_rows(sd: SplitDetections, own, yaw, center, dims, score) -> dict[str, kitti.Labels]:
    """Result rows per frame from flat per-detection arrays (rows without ``own`` keep the detector's box)."""
    out = {}
    for fi, fid in enumerate(sd.frame_ids):
        idx = np.flatnonzero(sd.frame_of == fi)
        out[fid] = L.result_labels(sd.dets[fid], own[idx], yaw[idx], center[idx], dims[idx], score[idx])
    return out


def write_variant(rows: dict[str, kitti.Labels], out_dir: Path) -> None:
    """One KITTI result file per frame (an empty file for a frame without detections)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for fid, lab in rows.items():
        kitti.write_label(out_dir / f"{fid}.txt", lab, with_score=True)


HALF_EVALUATED = ("base", "pnp", "pnp_fusion", "pnp_fusion_ivw", "base_student_score", "hybrid_iou", "base_rescored")


def write_and_evaluate(ctx: StageContext, sd: SplitDetections, variants: dict, split: str, primary: str,
                       half: np.ndarray | None = None) -> dict:
    """Write every variant's result files, evaluate each; name -> JSON (AP tables + counts + description).
    With the cross-fitting halves ``half`` ([N] per detection) the variants of HALF_EVALUATED are also
    evaluated on each half's frames apart (``"halves"``: AP40 3D / BEV Moderate per half)."""
    from neurocs.evaluation import evaluate_dirs, plot_pr_curves
    work, label_dir = ctx.work_dir, ctx.data.root / "training" / "label_2"
    out, results = {}, {}
    frame_half = crossfit_halves(ctx.cfg.run.seed, sd.frame_ids) if half is not None else None
    for name, v in variants.items():
        vdir = work / "variants" / name / split / "data"
        rows = variant_rows(sd, v.own, v.yaw, v.center, v.dims, v.score)
        write_variant(rows, vdir)
        if name == primary:
            write_variant(rows, work / "results" / split / "data")
        results[name] = evaluate_dirs(label_dir, vdir, frame_ids=sd.frame_ids, protocol=ctx.section.eval_protocol)
        out[name] = {**results[name].to_json(), "counts": V.counts(v, sd.in_class), "description": v.description,
                     "oracle": v.oracle, **({"fusion": v.extra["summary"]} if "summary" in v.extra else {})}
        if frame_half is not None and name in HALF_EVALUATED:
            out[name]["halves"] = {}
            for h in (0, 1):
                ids = [f for f, k in zip(sd.frame_ids, frame_half) if k == h]
                r = evaluate_dirs(label_dir, vdir, frame_ids=ids, protocol=ctx.section.eval_protocol).to_json()
                out[name]["halves"][str(h)] = {"frames": len(ids), "3d_moderate": r["AP40"]["3d"]["moderate"],
                                               "bev_moderate": r["AP40"]["bev"]["moderate"]}
    plot_pr_curves(results[primary], work / f"pr_{split}.png")
    return out


# ------------------------------------------------------------------------------------------ analysis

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


def match_gt(ds: KittiDataset, sd: SplitDetections, classes) -> A.GTMatch:
    """Every detection's GT box (greedy 2D IoU >= MATCH_IOU over the label files of its frames)."""
    labels = {fid: kitti.read_label(ds.train_dir / "label_2" / f"{fid}.txt") for fid in sd.frame_ids}
    return A.match_split(sd.frame_of, sd.row_of, sd.frame_ids, {f: d.bbox for f, d in sd.dets.items()},
                         labels, classes, L.MATCH_IOU)


@dataclass
class DetectorCalibration:
    """The detector's calibration as applied to the detections of one evaluated split (per detection)."""
    variance: dict                  # FUSION_PARAMS -> [N] the detector's error variance at its depth
    expected_iou: np.ndarray        # [N] the detector's expected 3D IoU at its depth (hybrid_iou's rule)
    source: str                     # where it was measured, in words (variant descriptions)
    record: dict                    # the profiles, for the stage's metrics
    half: np.ndarray | None = None  # [N] 0 / 1 the cross-fitting half of each detection's frame (None: a split)


def detector_profiles(sd: SplitDetections, gt: A.GTMatch, sel: np.ndarray | None = None) -> dict:
    """The detector's mean 3D IoU of its true positives per depth bin (hybrid_iou's rule) and its error
    variance profile (pnp_fusion_ivw) over the detections ``sel`` (all when None)."""
    sel = np.ones(len(sd.frame_of), bool) if sel is None else sel
    e = A.box_errors(sd.base_center, sd.dims, sd.base_ry, gt)
    m = gt.matched & sel
    prof = A.detector_iou_profile(sd.depth[m], e["iou3d"][m])
    err = {k: np.where(sel, v, np.nan) for k, v in A.fusion_errors(sd.base_center, sd.base_ry, sd.b, gt).items()}
    prof["fusion_profile"] = A.error_variance_profile(sd.depth, err)
    prof["detections"] = int(sel.sum())
    return prof


def split_calibration(ctx: StageContext, split: str) -> dict | None:
    """``detector_profiles`` of another split's detections (``stage4.detector_calibration`` = a split name)."""
    classes = tuple(ctx.cfg.dataset.classes)
    try:
        ds, sd = open_split(ctx, split, classes)
    except Exception as e:       # noqa: BLE001 -- a missing calibration split disables the variants, loudly
        warnings.warn(f"stage4: hybrid_iou and pnp_fusion_ivw disabled: calibration split {split!r} cannot be "
                      f"read ({e})")
        return None
    prof = detector_profiles(sd, match_gt(ds, sd, classes))
    prof["split"] = split
    return prof


def calibrate_detector(ctx: StageContext, setup: dict, sd: SplitDetections, gt: A.GTMatch | None,
                       split: str) -> DetectorCalibration | None:
    """The detector's calibration for the detections of the evaluated ``split``. ``crossfit``: the split's
    frames in two seeded halves (``neurocs.seeds.crossfit_halves``), each half's detections calibrated on the
    other half's errors -- frames the detector did not train on, and never the frames a calibration is
    applied to; a split name: that split's profiles (computed once, in ``setup``)."""
    mode = ctx.section.detector_calibration
    if not mode:
        return None
    if mode != "crossfit":
        prof = setup["split_calibration"]
        if prof is None:
            return None
        return DetectorCalibration(A.variance_at(prof["fusion_profile"], sd.depth),
                                   A.expected_detector_iou(prof, sd.depth), f"{prof['split']} (detector)", prof)
    if gt is None:
        warnings.warn(f"stage4: hybrid_iou and pnp_fusion_ivw disabled on {split}: detector_calibration = "
                      f"crossfit needs the split's labels")
        return None
    frame_half = crossfit_halves(ctx.cfg.run.seed, sd.frame_ids)
    half = frame_half[sd.frame_of] if len(sd.frame_of) else np.zeros(0, np.int64)
    profs = [detector_profiles(sd, gt, half == h) for h in (0, 1)]
    if not all(np.isfinite(v).all() for pr in profs for v in pr["fusion_profile"]["variance"].values()):
        warnings.warn(f"stage4: hybrid_iou and pnp_fusion_ivw disabled on {split}: a cross-fitting half has no "
                      f"detection matched to a GT car to calibrate the other on")
        return None
    other = [profs[1], profs[0]]                     # half h is calibrated on the other half
    var = {p: np.where(half == 0, A.variance_at(other[0]["fusion_profile"], sd.depth)[p],
                       A.variance_at(other[1]["fusion_profile"], sd.depth)[p]) for p in A.FUSION_PARAMS}
    exp_iou = np.where(half == 0, A.expected_detector_iou(other[0], sd.depth),
                       A.expected_detector_iou(other[1], sd.depth))
    record = {"mode": "crossfit", "split": split, "frames": [int((frame_half == h).sum()) for h in (0, 1)],
              "halves": profs}
    return DetectorCalibration(var, exp_iou, f"the other half of {split} (detector, cross-fitted)", record, half)


def pnp_calibration(ctx: StageContext, setup: dict) -> dict | None:
    """The student's PnP errors on the train frames stage 3 held out of training (its ``holdout_frames.txt``):
    the variance profile pnp_fusion_ivw weighs the PnP with. None (variant off, with a warning) without them."""
    path, ids = read_holdout(Path(ctx.inputs["stage3_student"]))
    if not ids:
        warnings.warn(f"stage4: pnp_fusion_ivw disabled: {path} lists no held-out frames (stage3.holdout_fraction = 0 "
                      f"or a student from before it)")
        return None
    sec, classes, split = ctx.section, setup["classes"], ctx.cfg.dataset.train_split
    ds, sd = open_split(ctx, split, classes, ids, listed_in=path)
    gt = match_gt(ds, sd, classes)
    g = gather(ctx, {**setup, "want_oracle": False, "pictures": {"holdout": set()}}, ds, sd, "holdout", None,
               no_tta=False)
    sol = _solve_on_main(g.corr["student"], g.pre["student"], sd, sec, _seed(ctx.cfg, "holdout/student"), ctx.device,
                         ctx.shard)
    ok = sol.status == L.SOLVED
    err = A.fusion_errors(np.where(ok[:, None], sol.center, np.nan), sol.yaw, sd.b, gt)
    prof = A.error_variance_profile(sd.depth, err)
    prof.update({"split": f"{split} frames held out of stage 3 ({len(ids)})", "frames": len(ids),
                 "matched_solved": int((ok & gt.matched).sum())})
    return prof


ANALYSED = ("base", "pnp", "pnp_fusion", "pnp_fusion_ivw", "hybrid_iou", "base_pnp_yaw", "oracle_pnp", "oracle_pnp_fusion")


def error_analysis(ctx: StageContext, sd: SplitDetections, variants: dict, gt: A.GTMatch, g: Gathered,
                   split: str) -> dict:
    """analysis.json's entry of a split, and its PNGs under analysis/."""
    errs = {n: A.box_errors(v.center, v.dims, v.yaw, gt) for n, v in variants.items() if n in ANALYSED}
    out = {"matched": int(gt.matched.sum()), "detections": int(sd.in_class.sum()),
           "variants": {n: A.summarize_errors(e, gt) for n, e in errs.items()}}
    if g.nocs_records:
        idx = np.asarray(sorted(g.nocs_records), np.int64)
        out["student_nocs"] = A.summarize_nocs(np.stack([g.nocs_records[i] for i in idx]), gt, idx)
    adir = ctx.work_dir / "analysis"
    adir.mkdir(parents=True, exist_ok=True)
    for key, edges, label in (("depth_rel", np.linspace(-0.3, 0.3, 31), "(z - z_gt) / z_gt"),
                              ("lateral", np.linspace(-1.5, 1.5, 31), "x - x_gt (m)"),
                              ("yaw_err", np.linspace(0, 180, 37), "|yaw error| (deg)"),
                              ("iou3d", np.linspace(0, 1, 21), "3D IoU with GT")):
        pic = A.histogram_png({n: e[key] for n, e in errs.items()}, edges, f"{split}: {key} of matched detections", label)
        kitti.write_png(adir / f"{split}_{key}.png", pic)
    if "student_nocs" in out:
        kitti.write_png(adir / f"{split}_nocs_reliability.png",
                        A.reliability_png(out["student_nocs"]["reliability"], f"{split}: |NOCS error| vs sigma"))
    return out


# ------------------------------------------------------------------------------------------ run

def _table(split: str, results: dict) -> str:
    head = (f"{split}: AP40 @ IoU 0.7          3D  E / M / H             BEV  E / M / H          "
            f"PnP box / detector box")
    lines = [head]
    for name, r in results.items():
        a = r["AP40"]
        f = lambda m: " / ".join(f"{a[m][d]:6.2f}" if a[m][d] is not None else "   nan"
                                  for d in ("easy", "moderate", "hard"))
        c = r.get("counts", {})
        lines.append(f"  {name:<22}  {f('3d')}    {f('bev')}    {c.get('pnp', 0):5d} / {c.get('detector', 0):5d}"
                     + ("   (oracle)" if r.get("oracle") else ""))
    return "\n".join(lines)


def _setup(ctx: StageContext) -> dict:
    sec, cfg = ctx.section, ctx.cfg
    if not sec.splits:
        raise PipelineError("stage4.splits is empty")
    if sec.nocs_source not in ("student", "oracle"):
        raise PipelineError(f"stage4.nocs_source = {sec.nocs_source!r}: use student or oracle")
    if sec.nocs_source == "oracle" and not ctx.data.synthetic:
        raise PipelineError("stage4.nocs_source = oracle needs the synthetic world (exact NOCS); this dataset is real KITTI")
    if ctx.shard.distributed and not ctx.shard.group:
        raise PipelineError("stage4 shards need a process group (the score head runs at the PnP solution of all "
                            "detections): run it under torchrun, e.g. neurocs-pipeline run --stages 4 --nproc N, or "
                            "several nodes with --nnodes / --print-command")
    setup = {"classes": tuple(cfg.dataset.classes), "student": None, "jacobian_map": None,
             "want_oracle": ctx.data.synthetic and (sec.nocs_source == "oracle" or sec.oracle_reference),
             "pictures": {}, "split_calibration": None, "pnp_calibration": None}
    if sec.nocs_source == "student":
        from stage3_student.model import jacobian_map, load_student
        setup["student"] = load_student(ctx.inputs["stage3_student"] / "model.pt", ctx.device).eval()
        setup["jacobian_map"] = jacobian_map
        if sec.detector_calibration and sec.detector_calibration != "crossfit":
            setup["split_calibration"] = split_calibration(ctx, sec.detector_calibration)
        if sec.detector_calibration and (sec.detector_calibration == "crossfit" or setup["split_calibration"]):
            setup["pnp_calibration"] = pnp_calibration(ctx, setup)
    return setup


def primary_of(sec) -> str:
    """The published variant: ``stage4.primary``, else pnp_fusion with fusion on, else pnp."""
    return sec.primary or ("pnp_fusion" if sec.fusion else "pnp")


def localize_split(ctx: StageContext, setup: dict, split: str) -> tuple[dict, dict | None, dict | None]:
    """One split: gather, solve, build variants; rank 0 writes, evaluates, analyses and draws.
    Returns (metrics, eval JSON or None off rank 0, analysis or None)."""
    t0 = time.perf_counter()
    sec, classes = ctx.section, setup["classes"]
    ds, sd = open_split(ctx, split, classes)
    setup["pictures"][split] = set(pick_pictures(sd, sec.pictures))
    labelled = (ds.train_dir / "label_2").is_dir()
    need_gt = sec.analysis or (sec.detector_calibration == "crossfit" and setup["student"] is not None)
    gt = match_gt(ds, sd, classes) if need_gt and labelled else None
    cal = calibrate_detector(ctx, setup, sd, gt, split) if setup["student"] is not None else None
    g = gather(ctx, setup, ds, sd, split, gt if sec.analysis else None)
    gather_s = time.perf_counter() - t0
    sols = solve_sources(ctx, setup, g, sd, split)
    variants = build_variants(ctx, setup, sd, sols, gt if sec.analysis else None, cal)
    m = {"detections": int(len(sd.frame_of)), "dropped_invalid": len(sd.dropped), "frames": len(sd.frame_ids),
         "missing_result_files": sd.missing_files, "gather_seconds": round(gather_s, 3)}
    for src, (sol, _) in sols.items():
        name = {"student": "", "oracle": "" if setup["student"] is None else "oracle_", "student_no_tta": "no_tta_"}[src]
        pv = variants.get(f"{name}pnp_fusion") if src != "student_no_tta" else variants.get("pnp_fusion_no_tta")
        m[f"{name}solve"] = solve_metrics(sol, pv.extra.get("k", np.full(len(sol.status), np.nan)))
    if not ctx.shard.is_main:
        return m, None, None
    primary = primary_of(sec)
    if primary not in variants:
        need = (" (it needs the student's held-out train frames, stage3.holdout_fraction > 0, and a detector "
                "calibration, stage4.detector_calibration)" if primary in ("pnp_fusion_ivw", "base_student_score")
                else "")
        raise PipelineError(f"stage4.primary = {primary!r} is not a variant of this run{need}; this run has: "
                            f"{', '.join(variants)}")
    ev = write_and_evaluate(ctx, sd, variants, split, primary, cal.half if cal is not None else None)
    if cal is not None:
        m["detector_calibration"] = cal.record
    m["AP40"] = {n: {"3d_moderate": r["AP40"]["3d"]["moderate"], "bev_moderate": r["AP40"]["bev"]["moderate"]}
                 for n, r in ev.items()}
    m["counts"] = {n: r["counts"] for n, r in ev.items()}
    an = error_analysis(ctx, sd, variants, gt, g, split) if gt is not None else None
    draw_pictures(ctx, setup, ds, sd, variants[primary], g.nocs_pics, split, primary)
    m["seconds"] = round(time.perf_counter() - t0, 3)
    return m, ev, an


def draw_pictures(ctx, setup, ds, sd: SplitDetections, v: V.Variant, nocs_pics: dict, split: str, primary: str):
    for fid in sorted(setup["pictures"][split]):
        frame = ds.frame(fid)
        idx = np.flatnonzero(sd.frame_of == sd.frame_ids.index(fid))
        rows = L.result_labels(sd.dets[fid], v.own[idx], v.yaw[idx], v.center[idx], v.dims[idx], v.score[idx])
        pic = draw_frame(frame, sd.dets[fid], rows, v.own[idx], nocs_pics.get(fid), setup["classes"],
                         f"{split} {fid}  {primary} ({ctx.section.nocs_source})")
        kitti.write_png(ctx.work_dir / "pictures" / f"{split}_{fid}.png", pic)


def run(ctx: StageContext) -> dict:
    sec = ctx.section
    setup = _setup(ctx)
    metrics = {"primary": primary_of(sec), "nocs_source": sec.nocs_source}
    if setup["split_calibration"] is not None:
        metrics["detector_calibration"] = setup["split_calibration"]
    if setup["pnp_calibration"] is not None:
        metrics["pnp_calibration"] = setup["pnp_calibration"]
    all_eval, analysis, tables = {}, {}, []
    for split in sec.splits:
        m, ev, an = localize_split(ctx, setup, split)
        metrics[split] = m
        if ev is not None:
            all_eval[split] = ev
            tables.append(_table(split, ev))
        if an is not None:
            analysis[split] = an
    if not ctx.shard.is_main:
        return {"rank": ctx.shard.index}
    if ctx.shard.distributed:
        metrics["processes"] = ctx.shard.count
    (ctx.work_dir / "eval.json").write_text(json.dumps(all_eval, indent=1))
    if analysis:
        (ctx.work_dir / "analysis.json").write_text(json.dumps(analysis, indent=1))
    table = "\n\n".join(tables)
    (ctx.work_dir / "eval_table.txt").write_text(table + "\n")
    print(table, file=sys.stderr)
    return metrics


# ------------------------------------------------------------------------------------------ pictures

def draw_frame(frame, det: kitti.Labels, solved: kitti.Labels, solved_ok: np.ndarray, nocs_rgb: np.ndarray | None,
               classes, title: str) -> np.ndarray:
    """Image with GT / base / solved boxes, a bird's-eye view, and (optional) the NOCS map used."""
    P2 = frame.calib.P2
    gt = frame.labels
    g = np.flatnonzero(np.isin(gt.type, classes))
    s = np.flatnonzero(solved_ok)
    img = viz.draw_boxes_3d(frame.image, gt.loc[g], gt.dims[g], gt.ry[g], P2, viz.COLORS["gt"], 2)
    img = viz.draw_boxes_3d(img, det.loc, det.dims, det.ry, P2, viz.COLORS["base"], 1)
    img = viz.draw_boxes_3d(img, solved.loc[s], solved.dims[s], solved.ry[s], P2, viz.COLORS["solved"], 2,
                            labels=[f"{v:.2f}" for v in solved.score[s]])
    viz.legend(img, [("GT", viz.COLORS["gt"]), ("base detector", viz.COLORS["base"]),
                     ("PnP (score)", viz.COLORS["solved"])])
    viz.put_label(img, title, (img.shape[1] - 9 * len(title) - 10, 20), viz.COLORS["text"], 0.5)
    zmax = float(max(40.0, np.nanmax(np.concatenate([gt.loc[g, 2], det.loc[:, 2], [0.0]])) + 5.0))
    bev = viz.bev_image([(viz.COLORS["gt"], gt.loc[g], gt.dims[g], gt.ry[g]),
                         (viz.COLORS["base"], det.loc, det.dims, det.ry),
                         (viz.COLORS["solved"], solved.loc[s], solved.dims[s], solved.ry[s])],
                        x_range=(-25.0, 25.0), z_range=(0.0, min(zmax, 80.0)), px_per_m=img.shape[0] * 2 / 80.0)
    left = [img] if nocs_rgb is None else [img, nocs_rgb]
    left_img = viz.mosaic(left, cols=1, pad=0)
    return viz.mosaic([left_img, bev], cols=2, pad=4, background=(255, 255, 255))


def pick_pictures(sd: SplitDetections, n: int) -> list[str]:
    """n frames spread evenly over the split's frames that have detections."""
    with_det = [fid for fid in sd.frame_ids if len(sd.dets[fid])]
    if n <= 0 or not with_det:
        return []
    idx = np.unique(np.round(np.linspace(0, len(with_det) - 1, min(n, len(with_det)))).astype(int))
    return [with_det[i] for i in idx]



def _paste_student_nocs(shape, pred, windows, fg_threshold: float) -> np.ndarray:
    """The student's NOCS predictions pasted back into the image (farther boxes first)."""
    import cv2
    H, W = shape
    out = np.zeros((H, W, 3), np.uint8)
    fg, nocs = pred.fg_prob.numpy(), pred.nocs.numpy()
    areas = [(w[2] - w[0]) * (w[3] - w[1]) for w in windows]
    for r in np.argsort(areas):
        x0, y0, x1, y1 = [int(v) for v in windows[r]]
        rgb = viz.nocs_to_rgb(nocs[r], fg[r] > fg_threshold)
        m = (fg[r] > fg_threshold).astype(np.uint8)
        rgb = cv2.resize(rgb, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
        m = cv2.resize(m, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST).astype(bool)
        sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        if sx1 <= sx0 or sy1 <= sy0:
            continue
        sub_m = m[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0]
        out[sy0:sy1, sx0:sx1][sub_m] = rgb[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0][sub_m]
    return out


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


def _solve_on_main(corrs, pre, sd: SplitDetections, sec, seed, device, shard: D.Shard) -> L.SolveOutput:
    """:func:`_solve` on rank 0 (one generator over all detections in order, as unsharded), broadcast."""
    if not shard.distributed:
        return _solve(corrs, pre, sd, sec, seed, device)
    return D.broadcast_object(_solve(corrs, pre, sd, sec, seed, device) if shard.is_main else None, shard)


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


def check_inputs(cfg, data: DataSource) -> list[str]:
    """What stage 4 reads that is missing: the frames and lists of the val split and of the splits it
    localizes, and the base detector's results of those splits."""
    bad = kitti_root_problems(cfg, data) + split_file_problems(data, (cfg.dataset.val_split, *cfg.stage4.splits))
    for sp in cfg.stage4.splits:
        d = Path(data.detections) / sp
        if not d.is_dir():
            bad.append(f"{d}: base-detector results not found (dataset.detections = {cfg.dataset.detections!r}; "
                       f"expected <detections>/<split>/NNNNNN.txt)")
    return bad


STAGE = StageSpec(name="stage4_localize", number=4, section="stage4",
                  inputs=lambda cfg: ("stage3_student",) if cfg.stage4.nocs_source == "student" else (),
                  run=run, title="localization (PnP, score, fusion)", scale="shard", reads_detections=True,
                  check_inputs=check_inputs, report=report.section)
