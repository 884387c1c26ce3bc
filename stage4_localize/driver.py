"""Stage 4 driver: NOCS correspondences -> batched 4-DoF PnP -> (score, scale fusion) -> KITTI results.

For every split of ``section.splits`` and every base-detector detection it gathers correspondences from
the NOCS source (``student``: the stage-3 crop student; ``oracle``: the synthetic world's exact NOCS),
solves all detections of the split in big batches, and writes side-by-side variants, each evaluated:

    variants/base/<split>/data/            the detector's own rows
    variants/pnp/<split>/data/             PnP pose (detector size), score (student: IoU head x det score)
    variants/pnp_fusion/<split>/data/      + scale fusion with the detector's direct depth
    variants/oracle_pnp[_fusion]/...       exact NOCS (synthetic world, oracle_reference, student source)
    variants/pnp_fusion_no_tta/...         student: no flip test-time augmentation
    variants/pnp_fusion_no_score/...       student: detector score only
    results/<split>/data/NNNNNN.txt        the primary variant (pnp_fusion if fusion else pnp)
    eval.json, eval_table.txt, pr_<split>.png, pictures/<split>_<fid>.png

Detections that cannot be solved keep the detector's row and are counted by reason (metrics).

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
from tqdm import tqdm

from neurocs import distributed as D
from neurocs import geometry as geo
from neurocs import kitti
from neurocs import viz
from neurocs.dataset import KittiDataset
from neurocs.pipeline import PipelineError, StageContext, StageSpec
from stage4_localize import localize as L

OTHER_CLASS = 6  # status of detections of another class: passed through untouched, not counted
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
    """Apply fn to every tensor field of a StudentPrediction (NamedTuple or dataclass)."""
    if hasattr(pred, "_fields"):
        return type(pred)(*[fn(v) if torch.is_tensor(v) else v for v in pred])
    if dataclasses.is_dataclass(pred):
        return dataclasses.replace(pred, **{f.name: fn(getattr(pred, f.name)) for f in dataclasses.fields(pred)
                                            if torch.is_tensor(getattr(pred, f.name))})
    raise TypeError(f"stage4: unexpected student prediction type {type(pred)}")


def _cat_preds(preds):
    if len(preds) == 1:
        return preds[0]
    first = preds[0]
    if hasattr(first, "_fields"):
        return type(first)(*[torch.cat([getattr(p, f) for p in preds]) if torch.is_tensor(getattr(first, f))
                             else getattr(first, f) for f in first._fields])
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


# ------------------------------------------------------------------------------------------ variants

def variant_rows(sd: SplitDetections, status, yaw, center, dims, score) -> dict[str, kitti.Labels]:
    """Result rows per frame from flat per-detection arrays (status != SOLVED keeps the detector's row)."""
    out = {}
    for fi, fid in enumerate(sd.frame_ids):
        idx = np.flatnonzero(sd.frame_of == fi)
        det = sd.dets[fid]
        order = np.argsort(sd.row_of[idx])
        idx = idx[order]
        out[fid] = L.result_labels(det, status[idx], yaw[idx], center[idx], dims[idx], score[idx])
    return out


def write_variant(rows: dict[str, kitti.Labels], out_dir: Path) -> None:
    """One KITTI result file per frame (an empty file for a frame without detections)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for fid, lab in rows.items():
        kitti.write_label(out_dir / f"{fid}.txt", lab, with_score=True)


def _seed(cfg, name: str) -> int:
    return int(cfg.run.seed) * 1_000_003 + sum((i + 1) * ord(c) for i, c in enumerate(name))


def _solve(corrs, pre, sd: SplitDetections, sec, seed, device) -> L.SolveOutput:
    out = L.solve_batched(corrs, sd.b, max_points=sec.max_points, num_proposals=sec.num_proposals,
                          points_per_proposal=sec.points_per_proposal, num_iter=sec.num_iter,
                          huber_delta=sec.huber_delta, seed=seed, device=device)
    out.status = np.where(pre != L.SOLVED, pre, out.status)
    return out


def _fused(sd: SplitDetections, sol: L.SolveOutput):
    ok = sol.status == L.SOLVED
    c, d, k = L.scale_fusion(np.where(ok[:, None], sol.center, sd.base_center), sd.dims, sd.depth, sd.b)
    return c, d, k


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


# ------------------------------------------------------------------------------------------ run

def _table(split: str, results: dict) -> str:
    head = f"{split}: AP40 @ IoU 0.7          3D  E / M / H             BEV  E / M / H"
    lines = [head]
    for name, r in results.items():
        a = r["AP40"]
        f = lambda m: " / ".join(f"{a[m][d]:6.2f}" if a[m][d] is not None else "   nan"
                                  for d in ("easy", "moderate", "hard"))
        lines.append(f"  {name:<22}  {f('3d')}    {f('bev')}")
    return "\n".join(lines)


def run(ctx: StageContext) -> dict:
    from neurocs.evaluation import evaluate_dirs, plot_pr_curves
    sec, cfg = ctx.section, ctx.cfg
    if not sec.splits:
        raise PipelineError("stage4.splits is empty")
    if sec.nocs_source not in ("student", "oracle"):
        raise PipelineError(f"stage4.nocs_source = {sec.nocs_source!r}: use student or oracle")
    if sec.nocs_source == "oracle" and not ctx.data.synthetic:
        raise PipelineError("stage4.nocs_source = oracle needs the synthetic world (exact NOCS); this dataset is real KITTI")
    classes = tuple(cfg.dataset.classes)
    use_student = sec.nocs_source == "student"
    want_oracle = ctx.data.synthetic and (sec.nocs_source == "oracle" or sec.oracle_reference)
    student = None
    if use_student:
        from stage3_student.model import jacobian_map, load_student
        student = load_student(ctx.inputs["stage3_student"] / "model.pt", ctx.device)
        student.eval()
    primary = "pnp_fusion" if sec.fusion else "pnp"
    work = ctx.work_dir
    shard = ctx.shard
    if shard.distributed and not shard.group:
        raise PipelineError("stage4 shards need a process group (the score head runs at the PnP solution of all "
                            "detections): run it under torchrun, e.g. neurocs-pipeline run --stages 4 --nproc N, or "
                            "several nodes with --nnodes / --print-command")
    label_dir = ctx.data.root / "training" / "label_2"
    all_eval, metrics, tables = {}, {"primary": primary, "nocs_source": sec.nocs_source}, []
    for split in sec.splits:
        t_split = time.perf_counter()
        ds = KittiDataset(ctx.data.root, split, cfg.dataset, load_lidar=False, load_depth=False)
        calibs = {fid: kitti.read_calib(ds.train_dir / "calib" / f"{fid}.txt").P2 for fid in ds.frame_ids}
        sd = read_detections(ctx.data.detections / split, ds.frame_ids, classes, calibs)
        N = len(sd.frame_of)
        corr = {"student": [], "student_no_tta": [], "oracle": []}
        pre = {k: np.zeros(N, np.int64) for k in corr}
        preds: dict[str, tuple] = {}          # frame id -> (student prediction, windows)
        preds_no_tta: dict[str, tuple] = {}
        pictures = set(pick_pictures(sd, sec.pictures))
        nocs_pics: dict[str, np.ndarray] = {}
        t_gather = time.perf_counter()
        lo, hi = shard.range(len(sd.frame_ids))      # this rank's block of frames (all of them unsharded)
        for fi, fid in enumerate(tqdm(sd.frame_ids, desc=f"stage4 {split}: correspondences", disable=not ctx.progress)):
            if not lo <= fi < hi:
                continue
            det = sd.dets[fid]
            idx = np.flatnonzero(sd.frame_of == fi)
            if len(det) == 0 and fid not in pictures:
                continue
            frame = ds.frame(fid)
            K, _ = geo.split_p2(frame.calib.P2)
            other = ~np.isin(det.type, classes)
            if want_oracle:
                c, p = oracle_frame(frame, det, classes)
                corr["oracle"].extend(L.subsample(x, sec.max_points) for x in c)   # bound memory early
                pre["oracle"][idx] = np.where(other, OTHER_CLASS, p)
            if use_student and len(det):
                pred, win = student_predict(student, frame.image, det.bbox, sec.tta_flip, ctx.device)
                preds[fid] = (pred, win)
                corr["student"].extend(L.subsample(x, sec.max_points)
                                       for x in student_correspondences(pred, win, det, K, sec.fg_threshold))
                pre["student"][idx] = np.where(other, OTHER_CLASS, 0)
                if sec.tta_flip:
                    pred2, win2 = student_predict(student, frame.image, det.bbox, False, ctx.device)
                    preds_no_tta[fid] = (pred2, win2)
                    corr["student_no_tta"].extend(L.subsample(x, sec.max_points) for x in
                                                  student_correspondences(pred2, win2, det, K, sec.fg_threshold))
                    pre["student_no_tta"][idx] = pre["student"][idx]
            if fid in pictures:
                if sec.nocs_source == "oracle" and frame.exact is not None:
                    g = np.isin(frame.exact.instance - 1, np.flatnonzero(np.isin(frame.labels.type, classes)))
                    nocs_pics[fid] = viz.nocs_to_rgb(frame.exact.nocs, g & (frame.exact.instance > 0))
                elif use_student and fid in preds:
                    nocs_pics[fid] = _paste_student_nocs(frame.image.shape[:2], *preds[fid], sec.fg_threshold)
        gather_s = time.perf_counter() - t_gather
        if shard.distributed:       # every rank gets all correspondences, in frame order
            corr, pre, nocs_pics = _merge_gathered(corr, pre, nocs_pics, sd, shard)

        # ---- solve
        variants: dict[str, dict[str, kitti.Labels]] = {}
        base_status = np.full(N, L.NO_MATCH, np.int64)
        variants["base"] = variant_rows(sd, base_status, sd.base_ry, sd.base_center, sd.dims, sd.score)
        sources = [("", "student" if use_student else "oracle")]
        if use_student and want_oracle:
            sources.append(("oracle_", "oracle"))
        split_metrics: dict = {"detections": int(N), "dropped_invalid": len(sd.dropped),
                               "frames": len(sd.frame_ids), "missing_result_files": sd.missing_files,
                               "gather_seconds": round(gather_s, 3)}
        primary_sol = None
        for prefix, src in sources:
            sol = _solve_on_main(corr[src], pre[src], sd, sec, _seed(cfg, f"{split}/{src}"), ctx.device, shard)
            ok = sol.status == L.SOLVED
            score = sd.score.copy()
            if src == "student" and sec.use_score_head:
                score = _shared_iou_scores(student, jacobian_map, preds, sd, sol, ctx.device, shard) * sd.score
            variants[f"{prefix}pnp"] = variant_rows(sd, sol.status, sol.yaw, sol.center, sd.dims, score)
            fc, fd, k = _fused(sd, sol)
            variants[f"{prefix}pnp_fusion"] = variant_rows(sd, sol.status, sol.yaw, fc, fd, score)
            if src == "student":
                variants["pnp_fusion_no_score"] = variant_rows(sd, sol.status, sol.yaw, fc, fd, sd.score)
            attempted = int(((sol.status == L.SOLVED) | (sol.status == L.NOT_CONVERGED) |
                             (sol.status == L.NON_FINITE) | (sol.status == L.BEHIND_CAMERA)).sum())
            counted = sol.status != OTHER_CLASS
            split_metrics[f"{prefix}solve"] = {
                **L.status_counts(sol.status[counted]), "attempted": attempted,
                "solve_seconds": round(sol.seconds, 4),
                "detections_per_s": round(attempted / sol.seconds, 1) if sol.seconds > 0 else None,
                "mean_points": round(float(sol.num_points[ok].mean()), 1) if ok.any() else 0.0,
                "fusion_k_median": round(float(np.median(k[ok])), 4) if ok.any() else None}
            if prefix == "":
                primary_sol = sol
        if use_student and sec.tta_flip:
            sol = _solve_on_main(corr["student_no_tta"], pre["student_no_tta"], sd, sec, _seed(cfg, f"{split}/no_tta"),
                                 ctx.device, shard)
            score = (_shared_iou_scores(student, jacobian_map, preds_no_tta, sd, sol, ctx.device, shard) * sd.score
                     if sec.use_score_head else sd.score.copy())
            fc, fd, _ = _fused(sd, sol)
            variants["pnp_fusion_no_tta"] = variant_rows(sd, sol.status, sol.yaw, fc, fd, score)
        if not shard.is_main:
            continue                # rank 0 alone writes, evaluates and draws

        # ---- write, evaluate
        split_eval = {}
        for name, rows in variants.items():
            vdir = work / "variants" / name / split / "data"
            write_variant(rows, vdir)
            split_eval[name] = evaluate_dirs(label_dir, vdir, frame_ids=sd.frame_ids, protocol=sec.eval_protocol)
        write_variant(variants[primary], work / "results" / split / "data")
        plot_pr_curves(split_eval[primary], work / f"pr_{split}.png")
        all_eval[split] = {n: r.to_json() for n, r in split_eval.items()}
        tables.append(_table(split, all_eval[split]))
        split_metrics["AP40"] = {n: {"3d_moderate": r["AP40"]["3d"]["moderate"], "bev_moderate": r["AP40"]["bev"]["moderate"]}
                                 for n, r in all_eval[split].items()}

        # ---- pictures
        for fid in sorted(pictures):
            frame = ds.frame(fid)
            fi = sd.frame_ids.index(fid)
            idx = np.flatnonzero(sd.frame_of == fi)
            idx = idx[np.argsort(sd.row_of[idx])]
            rows = variants[primary][fid]
            ok = primary_sol.status[idx] == L.SOLVED if len(idx) else np.zeros(0, bool)
            pic = draw_frame(frame, sd.dets[fid], rows, ok, nocs_pics.get(fid), classes,
                             f"{split} {fid}  {primary} ({sec.nocs_source})")
            kitti.write_png(work / "pictures" / f"{split}_{fid}.png", pic)
        split_metrics["seconds"] = round(time.perf_counter() - t_split, 3)
        metrics[split] = split_metrics
    if not shard.is_main:
        return {"rank": shard.index}
    if shard.distributed:
        metrics["processes"] = shard.count
    (work / "eval.json").write_text(json.dumps(all_eval, indent=1))
    table = "\n\n".join(tables)
    (work / "eval_table.txt").write_text(table + "\n")
    print(table, file=sys.stderr)
    return metrics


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


def _merge_gathered(corr: dict, pre: dict, nocs_pics: dict, sd: SplitDetections, shard: D.Shard):
    """All ranks' correspondences (each rank gathered a contiguous block of frames, so concatenating in rank
    order restores the frame order), pre-statuses (from the owner of each detection) and NOCS pictures."""
    parts = D.all_gather_object((corr, pre, nocs_pics), shard)
    nf = len(sd.frame_ids)
    out_corr = {k: [c for p in parts for c in p[0][k]] for k in corr}
    out_pre = {}
    for k in pre:
        arr = np.zeros_like(pre[k])
        for r, p in enumerate(parts):
            a, b = D.shard_range(nf, r, shard.count)
            own = (sd.frame_of >= a) & (sd.frame_of < b)
            arr[own] = p[1][k][own]
        out_pre[k] = arr
    pics = {}
    for p in parts:
        pics.update(p[2])
    return out_corr, out_pre, pics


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


STAGE = StageSpec(name="stage4_localize", number=4, section="stage4",
                  inputs=lambda cfg: ("stage3_student",) if cfg.stage4.nocs_source == "student" else (),
                  run=run, title="localize: PnP from NOCS, score, scale fusion, KITTI results", scale="shard")
