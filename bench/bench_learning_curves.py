"""Learning curves of the student: val NOCS error and AP against training steps and training data.

Says whether compute, data or the recipe is the lever (issue: NeurOCS must beat its detector). For each
point it runs stages 3-4 of the configured pipeline (stages 1-2 come from the run's cache) with
``stage3.train_fraction`` (seeded whole-frame subsets of the train split) and/or ``stage3.epochs`` set,
and reads

* from stage 3: the val NOCS error against the exact NOCS (median, cm) at every validation epoch,
* from stage 4: AP40 3D Moderate of base / pnp / pnp_fusion / hybrid_iou / base_rescored with the counts
  of detections that took the PnP box.

    python bench/bench_learning_curves.py [--config pipeline.yaml] [--fractions 0.25,0.5,1] [--epochs 24]
                                          [--set KEY=VALUE ...] [--out bench_out/learning_curves]

Writes ``<out>.json``, ``<out>.md`` and ``<out>.png`` (error vs steps per fraction; AP vs instances).
Every point trains a student: on 2 CPU cores about 5 min per point of the default at fraction 1.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VARIANTS = ("base", "pnp", "pnp_fusion", "hybrid_iou", "base_rescored")


def _history(path: Path) -> list[dict]:
    return [json.loads(s) for s in (path / "metrics.jsonl").read_text().splitlines() if s.strip()]


def run_point(config: str | None, overrides: list[str]) -> dict:
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import run_pipeline
    cfg = load_config(config, overrides)
    t0 = time.time()
    recs = run_pipeline(cfg, "3-4")
    s3 = next(r for r in recs if r.name == "stage3_student")
    s4 = next(r for r in recs if r.name == "stage4_localize")
    ev = json.loads((s4.path / "eval.json").read_text())[cfg.stage4.splits[0]]
    hist = _history(s3.path)
    steps_per_epoch = None
    m3 = s3.metrics or json.loads((s3.path / "manifest.json").read_text()).get("metrics", {})
    n = int(m3.get("train_instances", 0))
    if n:
        steps_per_epoch = int(np.ceil(n / cfg.stage3.batch_size))
    curve = [(h["epoch"] * (steps_per_epoch or 1), h["exact_nocs_err_cm_median"]) for h in hist
             if "exact_nocs_err_cm_median" in h]
    return {"overrides": overrides, "train_instances": n, "epochs": cfg.stage3.epochs,
            "steps": cfg.stage3.epochs * (steps_per_epoch or 0), "val_err_curve": curve,
            "student_cm": m3.get("exact_nocs_err_cm_median"), "train_nocs_loss": hist[-1].get("nocs") if hist else None,
            "ap": {v: ev[v]["AP40"]["3d"]["moderate"] for v in VARIANTS if v in ev},
            "counts": {v: ev[v].get("counts") for v in VARIANTS if v in ev},
            "seconds": round(time.time() - t0, 1), "stage3_key": s3.key}


def plot(points: dict, out: Path) -> None:
    from neurocs import charts
    fig, (a, b) = charts.figure(2, panel_size=(4.4, 2.9))
    err = {name: ([c[0] for c in p["val_err_curve"]], [c[1] for c in p["val_err_curve"]]) for name, p in points.items()}
    charts.line_chart(a, err, "student val NOCS error vs training steps", "steps", "median cm")
    xs = [p["train_instances"] for p in points.values()]
    order = np.argsort(xs)
    ap = {v: (np.asarray(xs)[order], np.asarray([p["ap"].get(v, np.nan) for p in points.values()])[order])
          for v in ("base", "pnp", "pnp_fusion", "base_rescored")}
    charts.line_chart(b, ap, "AP40 3D Mod vs training instances", "train instances", "AP40")
    charts.save(fig, out.with_suffix(".png"))


def markdown(points: dict, env: str) -> str:
    lines = [f"Learning curves ({env})", "",
             "| point | train instances | epochs (steps) | student val cm | train NOCS loss | "
             "base | pnp (PnP/det) | pnp_fusion | hybrid_iou (PnP/det) | base_rescored | minutes |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    f = lambda x: "–" if x is None else f"{x:.2f}"  # noqa: E731
    for name, p in points.items():
        c, h = p["counts"].get("pnp") or {}, p["counts"].get("hybrid_iou") or {}
        lines.append(f"| {name} | {p['train_instances']} | {p['epochs']} ({p['steps']}) | {f(p['student_cm'])} | "
                     f"{f(p['train_nocs_loss'])} | {f(p['ap'].get('base'))} | {f(p['ap'].get('pnp'))} "
                     f"({c.get('pnp', '–')}/{c.get('detector', '–')}) | {f(p['ap'].get('pnp_fusion'))} | "
                     f"{f(p['ap'].get('hybrid_iou'))} ({h.get('pnp', '–')}/{h.get('detector', '–')}) | "
                     f"{f(p['ap'].get('base_rescored'))} | {p['seconds'] / 60:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "pipeline.yaml"))
    ap.add_argument("--fractions", default="0.25,0.5,1")
    ap.add_argument("--epochs", default="", help="comma list of stage3.epochs values (default: the config's)")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--out", default=str(ROOT / "bench_out" / "learning_curves"))
    a = ap.parse_args(argv)
    from neurocs.utils.hw import cpu_model
    from neurocs.reports.report import matmul_gflops
    env = f"{cpu_model()}, float32 matmul {matmul_gflops():.0f} GFLOP/s, {platform.python_version()}"
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    points = {}
    epochs = [e for e in a.epochs.split(",") if e] or [None]
    for fr in [float(x) for x in a.fractions.split(",") if x]:
        for ep in epochs:
            ov = list(a.overrides) + [f"stage3.train_fraction={fr}"] + ([f"stage3.epochs={ep}"] if ep else [])
            name = f"f{fr:g}" + (f"_e{ep}" if ep else "")
            print(f"[learning curves] {name}: {' '.join(ov)}", flush=True)
            points[name] = run_point(a.config, ov)
            out.with_suffix(".json").write_text(json.dumps({"env": env, "points": points}, indent=1))
            out.with_suffix(".md").write_text(markdown(points, env) + "\n")
    plot(points, out)
    print(markdown(points, env))
    return 0


if __name__ == "__main__":
    sys.exit(main())
