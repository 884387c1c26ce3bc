"""The student's learning per CPU-second: candidates trained for the same wall-clock budget, float32.

Each candidate is a set of ``stage3.*`` overrides on the configured pipeline. For every candidate the bench
1. measures its FLOPs per crop (forward + backward of the network, ``torch.utils.flop_counter``) and its
   training throughput (crops/s of whole optimizer steps, score head and PnP included, after warm-up);
2. turns the budget (``--budget`` seconds of training) into epochs at that throughput (or takes the
   candidate's own ``stage3.epochs``), then trains it like stage 3 does on the cached stage-2 labels of
   the run (the same held-out frames, seed, loader and schedule: :func:`stage3_student.driver.train_student`),
   validating on the val split's *exact* NOCS at four points along the way;
3. prints / plots val NOCS error (median cm, against the exact NOCS), mask IoU and the few-points share
   (crops with fewer than 8 foreground pixels: stage 4's PnP leaves them unsolved) against cumulative
   training seconds (validation excluded; its seconds are reported beside), and the final model's
   breakdown by distance, occlusion, truncation and 2D box height.

float32 is forced (``stage3.bf16=false``) so that a curve means the same on every machine; the CPU model
and its float32 matmul rate are printed and recorded. Run it with nothing else on the cores.

    .venv/bin/python bench/bench_student.py --set run.name=w0_s0 --budget 210 \\
        --cand base: --cand w32:stage3.backbone_width=32 [--cand NAME:KEY=VAL,KEY=VAL ...] \\
        [--out runs/bench/student]

Needs stages 1-2 of the run in its cache (``neurocs-pipeline run --stages 1-2`` with the same --set).
Writes ``<out>.json`` (every figure), ``<out>.md`` (the table) and ``<out>.png`` (the curves).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from neurocs.run.config import load_config  # noqa: E402

BINS = {"distance": ((0, 20, "0-20m"), (20, 40, "20-40m"), (40, 1e9, ">40m")),
        "box_height": ((0, 25, "<25px"), (25, 40, "25-40px"), (40, 1e9, ">=40px")),
        "truncation": ((-1, 0.01, "0"), (0.01, 0.3, "0.01-0.3"), (0.3, 2, ">0.3"))}


def parse_candidate(text: str) -> tuple[str, list[str]]:
    """``NAME:KEY=VAL,KEY=VAL`` -> (NAME, ["KEY=VAL", ...]); keys without a section get ``stage3.``."""
    if ":" not in text:
        raise SystemExit(f"--cand {text!r}: expected NAME:KEY=VAL,... (NAME: for the configured default)")
    name, rest = text.split(":", 1)
    sets = []
    for kv in filter(None, (s.strip() for s in rest.split(","))):
        if "=" not in kv:
            raise SystemExit(f"--cand {text!r}: {kv!r} is not KEY=VAL")
        sets.append(kv if "." in kv.split("=", 1)[0] else f"stage3.{kv}")
    return name.strip(), sets


def stage2_artifact(cfg) -> tuple[object, Path]:
    """(the data source, the published stage-2 artifact folder of ``cfg``) — an error if it is not cached."""
    from neurocs.run.cache import ArtifactStore
    from neurocs.run.pipeline import discover_stages, prepare_data, stage_data_inputs, stage_keys
    data = prepare_data(cfg, generate=False, progress=False)
    stages = discover_stages()
    keys = stage_keys(cfg, stages, data.identity, data.detections_identity, stage_data_inputs(cfg, stages, data.root))
    ref = ArtifactStore(cfg.run.runs_dir, cfg.run.name).ref("stage2_labels", keys["stage2_labels"])
    if not ref.is_complete():
        raise SystemExit(f"stage 2 of run {cfg.run.name!r} is not cached (key {ref.key}): run "
                         f"`neurocs-pipeline run --stages 1-2` with the same --set first")
    return data, ref.path


def flops_per_crop(sec) -> float:
    """FLOPs of one crop's forward + backward through the network (mask / NOCS / uncertainty maps and the
    score head's convolutions, the latter on every ``stage3.score_every``-th step: 1/k of them per crop),
    counted by torch on a batch of 4."""
    from torch.utils.flop_counter import FlopCounterMode
    from stage3_student.driver import build_student
    m = build_student(sec).train()
    x = torch.rand(4, m.in_channels, sec.crop_size, sec.crop_size)

    def count(score: bool) -> float:
        with FlopCounterMode(display=False) as fc:
            p = m(x)
            jac = torch.zeros(4, 4, sec.crop_size, sec.crop_size)
            loss = p.fg_prob.mean() + p.nocs.mean() + p.log_sigma.mean()
            if score:
                loss = loss + m.predict_iou(p, jac).mean()
            loss.backward()
        return fc.get_total_flops() / 4.0
    plain = count(False)
    return plain + (count(True) - plain) / sec.score_every if sec.score_head else plain


def throughput(sec, labels, images, steps: int = 6, warmup: int = 2, seed: int = 0) -> float:
    """Training crops/s of whole steps (forward, losses, score-head PnP, backward, optimizer step); the
    timed steps are a whole number of ``stage3.score_every`` cycles, starting on a step with the score head."""
    from stage3_student.data import BatchLoader, CropParams
    from stage3_student.driver import build_student, compute_losses, make_optimizer, pnp_options, score_step
    steps = -(-steps // sec.score_every) * sec.score_every
    torch.manual_seed(seed)
    m = build_student(sec).to(memory_format=torch.channels_last).train()
    opt = make_optimizer(m, sec)
    rng, gen, opts = np.random.default_rng(seed), torch.Generator().manual_seed(seed), pnp_options(sec)
    idx = np.resize(np.arange(len(labels)), (steps + warmup) * sec.batch_size)
    loader = BatchLoader(images, labels, CropParams.from_config(sec, augment=True), sec.batch_size, seed=seed,
                         epoch=0, indices=idx, prefetch=sec.prefetch)
    t0 = 0.0
    for k, b in enumerate(loader):
        if k == warmup:
            t0 = time.perf_counter()
        terms, _ = compute_losses(m, b, sec, rng, gen, opts, score_step(sec, k - warmup))
        opt.zero_grad(set_to_none=True)
        terms.total.backward()
        opt.step()
    return steps * sec.batch_size / (time.perf_counter() - t0)


def breakdown(per: dict, strata: dict) -> dict:
    """{stratum: {bin: {n, nocs_err_cm_median (median over instances), mask_iou, few_points_frac}}}."""
    out = {}
    for name, values in strata.items():
        out[name] = {}
        bins = BINS.get(name)
        levels = [(v, v, str(v)) for v in sorted(set(values.tolist()))] if bins is None else bins
        for lo, hi, label in levels:
            sel = (values == lo) if bins is None else (values >= lo) & (values < hi)
            if not sel.any():
                continue
            e = per["nocs_err_cm_median"][sel]
            out[name][label] = {"n": int(sel.sum()),
                                "nocs_err_cm_median": float(np.nanmedian(e)) if np.isfinite(e).any() else None,
                                "mask_iou": float(per["mask_iou"][sel].mean()),
                                "few_points_frac": float(per["few_points"][sel].mean())}
    return out


def val_strata(ds, labels) -> dict:
    """Per val instance (label order): camera distance (z of the box), KITTI occlusion level, truncation,
    2D box height (px)."""
    occ, trunc = np.zeros(len(labels), np.int64), np.zeros(len(labels))
    cache = {}
    for i, (fid, r) in enumerate(zip(labels.frame_id, labels.row)):
        if fid not in cache:
            cache[fid] = ds.frame(fid).labels
        occ[i], trunc[i] = cache[fid].occluded[r], cache[fid].truncated[r]
    return {"distance": labels.box[:, 5].astype(np.float64), "occlusion": occ, "truncation": trunc,
            "box_height": (labels.bbox[:, 3] - labels.bbox[:, 1]).astype(np.float64)}


def run_candidate(name: str, sets: list[str], args, base_sets: list[str], train, val, strata) -> dict:
    from stage3_student.driver import evaluate_student, train_student
    labels, images = train
    cfg = load_config(args.config, base_sets + sets + ["stage3.bf16=false"])
    sec = cfg.stage3
    flops = flops_per_crop(sec)
    cps = throughput(sec, labels, images, seed=cfg.run.seed)
    spe = max(1, len(labels) // sec.batch_size)
    explicit = any(s.startswith("stage3.epochs=") for s in sets)
    epochs = sec.epochs if explicit else max(2, int(round(args.budget * cps / (spe * sec.batch_size))))
    val_every = max(1, epochs // 4)
    cfg = load_config(args.config, base_sets + sets + ["stage3.bf16=false", f"stage3.epochs={epochs}",
                                                       f"stage3.val_every={val_every}"])
    sec = cfg.stage3
    print(f"[{name}] {' '.join(sets) or '(default)'}: {flops / 1e9:.2f} GFLOP/crop, {cps:.1f} crops/s -> "
          f"{epochs} epochs ({epochs * spe} steps)", flush=True)
    with tempfile.TemporaryDirectory() as td:
        t0 = time.perf_counter()
        res = train_student(sec, labels, images, Path(td), seed=cfg.run.seed, progress=args.progress,
                            val_sets={"exact": val})
        wall = time.perf_counter() - t0
    train_s = float(np.sum([h["seconds"] for h in res.history]))
    cum = np.cumsum([h["seconds"] for h in res.history])
    curve = [{"seconds": float(c), "epoch": h["epoch"], "steps": h["epoch"] * spe,
              "nocs_err_cm_median": h["exact_nocs_err_cm_median"], "mask_iou": h["exact_mask_iou"],
              "few_points_frac": h.get("exact_few_points_frac"), "score_spearman": h.get("exact_score_spearman")}
             for c, h in zip(cum, res.history) if "exact_nocs_err_cm_median" in h]
    per: dict = {}
    fin = evaluate_student(res.model, val[0], val[1], sec, "cpu", sec.val_tta, cfg.run.seed, per_instance=per)
    last = curve[-1]
    row = {"name": name, "overrides": sets, "gflop_per_crop": flops / 1e9, "crops_per_s_probe": cps,
           "crops_per_s_train": len(labels) // sec.batch_size * sec.batch_size * epochs / train_s,
           "epochs": epochs, "steps": epochs * spe, "train_seconds": train_s,
           "validation_seconds": wall - train_s, "validations": len(curve),
           "nocs_err_cm_median": last["nocs_err_cm_median"], "nocs_err_cm_p90": fin["nocs_err_cm_p90"],
           "mask_iou": last["mask_iou"], "few_points_frac": fin["few_points_frac"],
           "score_spearman": fin.get("score_spearman"), "curve": curve, "breakdown": breakdown(per, strata)}
    print(f"[{name}] {train_s:.0f} s training (+{wall - train_s:.0f} s validation): NOCS {row['nocs_err_cm_median']:.2f} cm "
          f"(p90 {row['nocs_err_cm_p90']:.1f}), mask IoU {row['mask_iou']:.3f}, few points "
          f"{100 * row['few_points_frac']:.1f} %, score rho {row['score_spearman'] or float('nan'):.3f}", flush=True)
    return row


DEFAULT_CELL = "(the config's default)"


def write_outputs(out: Path, result: dict) -> None:
    from neurocs import charts
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.partial")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(out.with_suffix(".json"))
    env = result["environment"]
    lines = [f"# Student learning per CPU-second ({result['run']}, budget {result['budget_s']:.0f} s, float32)", "",
             f"CPU {env['cpu']}, {env['threads']} threads, float32 matmul {env['matmul_gflops']:.0f} GFLOP/s "
             f"({'alone' if env['alone'] else 'shared: ' + env['shared']}). Val split, exact NOCS, GT boxes, flip TTA.", "",
             "| candidate | overrides | GFLOP/crop | crops/s | epochs (steps) | train s | val s | NOCS cm median | p90 | "
             "mask IoU | few points | score rho |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["candidates"]:
        lines.append(f"| {r['name']} | {' '.join(r['overrides']) or DEFAULT_CELL} | {r['gflop_per_crop']:.2f} | "
                     f"{r['crops_per_s_train']:.1f} | {r['epochs']} ({r['steps']}) | {r['train_seconds']:.0f} | "
                     f"{r['validation_seconds']:.0f} | {r['nocs_err_cm_median']:.2f} | {r['nocs_err_cm_p90']:.1f} | "
                     f"{r['mask_iou']:.3f} | {100 * r['few_points_frac']:.1f} % | {r['score_spearman'] or float('nan'):.3f} |")
    for r in result["candidates"]:
        lines += ["", f"## {r['name']}: final model by stratum", "",
                  "| stratum | bin | n | NOCS cm (median of instances) | mask IoU | few points |", "|---|---|---|---|---|---|"]
        for s, bins in r["breakdown"].items():
            for b, v in bins.items():
                e = "n/a" if v["nocs_err_cm_median"] is None else f"{v['nocs_err_cm_median']:.2f}"
                lines.append(f"| {s} | {b} | {v['n']} | {e} | {v['mask_iou']:.3f} | {100 * v['few_points_frac']:.1f} % |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    fig, (a, b) = charts.figure(2, panel_size=(5.0, 3.0))
    charts.line_chart(a, {r["name"]: ([c["seconds"] for c in r["curve"]], [c["nocs_err_cm_median"] for c in r["curve"]])
                          for r in result["candidates"]},
                      "val NOCS error vs training seconds (float32)", "training s", "cm (median)", log_y=True)
    charts.line_chart(b, {r["name"]: ([c["seconds"] for c in r["curve"]], [c["mask_iou"] for c in r["curve"]])
                          for r in result["candidates"]}, "val mask IoU vs training seconds", "training s", "mask IoU")
    charts.save(fig, out.with_suffix(".png"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=str(ROOT / "pipeline.yaml"))
    ap.add_argument("--set", action="append", default=[], help="pipeline override for every candidate")
    ap.add_argument("--cand", action="append", default=[], help="NAME:KEY=VAL,KEY=VAL (stage3. implied)")
    ap.add_argument("--budget", type=float, default=210.0, help="training seconds per candidate (float32)")
    ap.add_argument("--budget-at-160", type=float, default=None,
                    help="the budget in seconds on a machine of 160 GFLOP/s float32, scaled by this one's "
                         "measured rate (replaces --budget)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "bench" / "student")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--probe-only", action="store_true",
                    help="only FLOPs per crop and training crops/s per candidate (no training): cost shares")
    ap.add_argument("--shared", default="", help="say how the cores were shared (recorded, printed)")
    a = ap.parse_args(argv)
    from neurocs.data.dataset import KittiDataset
    from neurocs.utils.hw import cpu_model
    from neurocs.reports.report import matmul_gflops
    from stage3_student.data import ImageCache, LabelSet, amodal_target
    from stage3_student.driver import exact_label_set
    torch.set_num_threads(a.threads)
    cands = [parse_candidate(c) for c in (a.cand or ["default:"])]
    cfg = load_config(a.config, a.set)
    data, s2 = stage2_artifact(cfg)
    labels, _ = LabelSet.load(s2 / f"labels_{cfg.dataset.train_split}.h5").holdout(cfg.stage3.holdout_fraction, cfg.run.seed)
    ds_train = KittiDataset(data.root, cfg.dataset.train_split, cfg.dataset, load_lidar=False, load_depth=False)
    images = ImageCache(ds_train.train_dir / cfg.dataset.image_dir, labels.frame_id)
    ds_val = KittiDataset(data.root, cfg.dataset.val_split, cfg.dataset, load_lidar=False, load_depth=False, synthetic=True)
    env = {"cpu": cpu_model(), "threads": torch.get_num_threads(), "matmul_gflops": matmul_gflops(), "alone": not a.shared, "shared": a.shared,
           "torch": torch.__version__}
    if a.budget_at_160 is not None:
        a.budget = a.budget_at_160 * 160.0 / env["matmul_gflops"]
        env["budget_at_160_s"] = a.budget_at_160
    print(f"CPU {env['cpu']}, {env['threads']} threads, float32 matmul {env['matmul_gflops']:.0f} GFLOP/s; budget "
          f"{a.budget:.0f} s; "
          f"{len(labels)} train instances (run {cfg.run.name}, seed {cfg.run.seed})", flush=True)
    if a.probe_only:
        for name, sets in cands:
            sec = load_config(a.config, a.set + sets + ["stage3.bf16=false"]).stage3
            cps = [throughput(sec, labels, images, steps=8, seed=cfg.run.seed) for _ in range(2)]
            print(f"[{name}] {' '.join(sets) or '(default)'}: {flops_per_crop(sec) / 1e9:.2f} GFLOP/crop, "
                  f"{max(cps):.1f} crops/s (best of 2 probes of 8 steps)", flush=True)
        return 0
    vals = {}
    rows = []
    for name, sets in cands:
        c = load_config(a.config, a.set + sets).stage3
        k = (c.enlarge, c.crop_size, c.mask_target)
        if k not in vals:
            vl, vi = exact_label_set(ds_val, c.enlarge, c.crop_size, amodal=amodal_target(c.mask_target))
            vals[k] = ((vl, vi), val_strata(ds_val, vl))
        rows.append(run_candidate(name, sets, a, a.set, (labels, images), vals[k][0], vals[k][1]))
        write_outputs(a.out, {"run": cfg.run.name, "budget_s": a.budget, "environment": env, "candidates": rows})
    print(f"wrote {a.out.with_suffix('.json')}, .md, .png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
