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

The parts: :mod:`stage4_localize.sources` (detections, correspondences, PnP solutions),
:mod:`stage4_localize.calibration` (what is measured where nothing trained, applied per detection),
:mod:`stage4_localize.variants` (each variant's boxes), :mod:`stage4_localize.pictures`,
:mod:`stage4_localize.analysis` (the error analysis) and here the run: its :class:`~stage4_localize.sources.Setup`,
the calibrations measured on other frames, each split's variants written and evaluated.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from neurocs import charts
from neurocs.data import kitti
from neurocs.utils.seeds import crossfit_halves
from neurocs.data.splits import read_holdout
from neurocs.run.stage import DataSource, PipelineError, StageContext, StageSpec, kitti_root_problems, split_file_problems
from stage4_localize import analysis as A
from stage4_localize import calibration as C
from stage4_localize import localize as L
from stage4_localize import report
from stage4_localize import sources as S
from stage4_localize import variants as V
from stage4_localize.matching import GTMatch, box_errors
from stage4_localize.pictures import draw_pictures, pick_pictures
from stage4_localize.sources import Setup, SplitDetections


# ------------------------------------------------------------------------------------------ setup

def make_setup(ctx: StageContext) -> Setup:
    """What every split of the run shares: the classes, the student, whether the oracle runs too, and the
    calibrations measured on other frames (a named split's detector profiles, the student's PnP on the
    frames stage 3 held out). Raises PipelineError for a config stage 4 cannot run."""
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
    setup = Setup(classes=tuple(cfg.dataset.classes),
                  want_oracle=ctx.data.synthetic and (sec.nocs_source == "oracle" or sec.oracle_reference))
    if sec.nocs_source == "student":
        from stage3_student.model import jacobian_map, load_student
        setup.student = load_student(ctx.inputs["stage3_student"] / "model.pt", ctx.device).eval()
        setup.jacobian_map = jacobian_map
        if sec.detector_calibration and sec.detector_calibration != "crossfit":
            setup.split_calibration = split_calibration(ctx, sec.detector_calibration)
        if sec.detector_calibration and (sec.detector_calibration == "crossfit" or setup.split_calibration):
            setup.pnp_calibration = pnp_calibration(ctx, setup)
    return setup


def primary_of(sec) -> str:
    """The published variant: ``stage4.primary``, else pnp_fusion with fusion on, else pnp."""
    return sec.primary or ("pnp_fusion" if sec.fusion else "pnp")


def split_calibration(ctx: StageContext, split: str) -> dict | None:
    """``detector_profiles`` of another split's detections (``stage4.detector_calibration`` = a split name)."""
    classes = tuple(ctx.cfg.dataset.classes)
    try:
        ds, sd = S.open_split(ctx, split, classes)
    except Exception as e:       # noqa: BLE001 -- a missing calibration split disables the variants, loudly
        warnings.warn(f"stage4: hybrid_iou and pnp_fusion_ivw disabled: calibration split {split!r} cannot be "
                      f"read ({e})")
        return None
    prof = C.detector_profiles(sd, S.match_gt(ds, sd, classes))
    prof["split"] = split
    return prof


def pnp_calibration(ctx: StageContext, setup: Setup) -> dict | None:
    """The student's PnP errors on the train frames stage 3 held out of training (its ``holdout_frames.txt``):
    the variance profile pnp_fusion_ivw weighs the PnP with. None (variant off, with a warning) without them."""
    path, ids = read_holdout(Path(ctx.inputs["stage3_student"]))
    if not ids:
        warnings.warn(f"stage4: pnp_fusion_ivw disabled: {path} lists no held-out frames (stage3.holdout_fraction = 0 "
                      f"or a student from before it)")
        return None
    sec, classes, split = ctx.section, setup.classes, ctx.cfg.dataset.train_split
    ds, sd = S.open_split(ctx, split, classes, ids, listed_in=path)
    gt = S.match_gt(ds, sd, classes)
    g = S.gather(ctx, dataclasses.replace(setup, want_oracle=False, pictures={"holdout": set()}), ds, sd, "holdout",
                 None, no_tta=False)
    sol = S.solve_on_main(g.corr["student"], g.pre["student"], sd, sec, S.solve_seed(ctx.cfg, "holdout/student"),
                          ctx.device, ctx.shard)
    ok = sol.status == L.SOLVED
    err = C.fusion_errors(np.where(ok[:, None], sol.center, np.nan), sol.yaw, sd.b, gt)
    prof = C.error_variance_profile(sd.depth, err)
    prof.update({"split": f"{split} frames held out of stage 3 ({len(ids)})", "frames": len(ids),
                 "matched_solved": int((ok & gt.matched).sum())})
    return prof


# ------------------------------------------------------------------------------------------ variants

def base_of(sd: SplitDetections) -> V.Base:
    return V.Base(center=sd.base_center, dims=sd.dims, yaw=sd.base_ry, score=sd.score, depth=sd.depth, b=sd.b,
                  in_class=sd.in_class)


def build_variants(ctx: StageContext, setup: Setup, sd: SplitDetections, sols: dict, gt: GTMatch | None,
                   cal: C.DetectorCalibration | None = None) -> dict:
    """name -> variants.Variant, in the order they are written and tabulated (``cal``: the detector's
    calibration for this split's detections; without it no hybrid_iou, base_rescored, pnp_fusion_ivw)."""
    base = base_of(sd)
    out = {"base": V.base_variant(base)}
    src = "student" if setup.student is not None else "oracle"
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
        if setup.pnp_calibration is not None and cal is not None:
            out["pnp_fusion_ivw"] = V.ivw_fusion_variant(
                base, out["pnp"], cal.variance, C.variance_at(setup.pnp_calibration, sd.depth),
                f"{setup.pnp_calibration['split']} (PnP) and {cal.source}")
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
        true_iou = box_errors(fused.center, fused.dims, fused.yaw, gt)["iou3d"]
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

ANALYSED = ("base", "pnp", "pnp_fusion", "pnp_fusion_ivw", "hybrid_iou", "base_pnp_yaw", "oracle_pnp", "oracle_pnp_fusion")


def error_analysis(ctx: StageContext, sd: SplitDetections, variants: dict, gt: GTMatch, g: S.Gathered,
                   split: str) -> dict:
    """analysis.json's entry of a split, and its PNGs under analysis/."""
    errs = {n: box_errors(v.center, v.dims, v.yaw, gt) for n, v in variants.items() if n in ANALYSED}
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
        fig, (ax,) = charts.figure(1, panel_size=(5.2, 3.2))
        charts.histograms(ax, {n: e[key] for n, e in errs.items()}, edges, f"{split}: {key} of matched detections", label)
        charts.save(fig, adir / f"{split}_{key}.png")
    if "student_nocs" in out:
        fig, (ax,) = charts.figure(1, panel_size=(3.4, 3.2))
        charts.reliability(ax, out["student_nocs"]["reliability"], f"{split}: |NOCS error| vs sigma")
        charts.save(fig, adir / f"{split}_nocs_reliability.png")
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


def localize_split(ctx: StageContext, setup: Setup, split: str) -> tuple[dict, dict | None, dict | None]:
    """One split: gather, solve, build variants; rank 0 writes, evaluates, analyses and draws.
    Returns (metrics, eval JSON or None off rank 0, analysis or None)."""
    t0 = time.perf_counter()
    sec, classes = ctx.section, setup.classes
    ds, sd = S.open_split(ctx, split, classes)
    setup.pictures[split] = set(pick_pictures(sd, sec.pictures))
    labelled = (ds.train_dir / "label_2").is_dir()
    need_gt = sec.analysis or (sec.detector_calibration == "crossfit" and setup.student is not None)
    gt = S.match_gt(ds, sd, classes) if need_gt and labelled else None
    cal = C.calibrate_detector(ctx, setup.split_calibration, sd, gt, split) if setup.student is not None else None
    g = S.gather(ctx, setup, ds, sd, split, gt if sec.analysis else None)
    gather_s = time.perf_counter() - t0
    sols = S.solve_sources(ctx, setup, g, sd, split)
    variants = build_variants(ctx, setup, sd, sols, gt if sec.analysis else None, cal)
    m = {"detections": int(len(sd.frame_of)), "dropped_invalid": len(sd.dropped), "frames": len(sd.frame_ids),
         "missing_result_files": sd.missing_files, "gather_seconds": round(gather_s, 3)}
    for src, (sol, _) in sols.items():
        name = {"student": "", "oracle": "" if setup.student is None else "oracle_", "student_no_tta": "no_tta_"}[src]
        pv = variants.get(f"{name}pnp_fusion") if src != "student_no_tta" else variants.get("pnp_fusion_no_tta")
        m[f"{name}solve"] = S.solve_metrics(sol, pv.extra.get("k", np.full(len(sol.status), np.nan)))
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


def run(ctx: StageContext) -> dict:
    sec = ctx.section
    setup = make_setup(ctx)
    metrics = {"primary": primary_of(sec), "nocs_source": sec.nocs_source}
    if setup.split_calibration is not None:
        metrics["detector_calibration"] = setup.split_calibration
    if setup.pnp_calibration is not None:
        metrics["pnp_calibration"] = setup.pnp_calibration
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
