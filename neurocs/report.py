"""``runs/<name>/report.md``: the results of a whole pipeline run, read back from its artifacts.

It reads only published artifacts (manifest.json, eval.json, quality.json, metrics) — never a stage's
code — and copies the pictures next to the report.
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from neurocs.config import PipelineConfig
from neurocs.kitti import atomic_write_text

VARIANT_TITLES = {
    "base": "base detector",
    "pnp": "NeurOCS PnP only",
    "pnp_fusion": "NeurOCS PnP + fusion",
    "pnp_fusion_no_tta": "NeurOCS PnP + fusion, no flip TTA",
    "pnp_fusion_no_score": "NeurOCS PnP + fusion, detector score only",
    "oracle_pnp": "oracle NOCS PnP",
    "oracle_pnp_fusion": "oracle NOCS PnP + fusion (bound)",
}


def _fmt(v) -> str:
    return "–" if v is None else f"{v:.2f}"


def ap_table(eval_json: dict, split: str) -> list[str]:
    """Markdown rows: AP40 3D and BEV (E/M/H) of every variant of one split."""
    rows = ["| method | 3D easy | 3D mod | 3D hard | BEV easy | BEV mod | BEV hard |",
            "|---|---|---|---|---|---|---|"]
    for name, res in eval_json.get(split, {}).items():
        ap = res.get("AP40", {})
        vals = [ap.get(m, {}).get(d) for m in ("3d", "bev") for d in ("easy", "moderate", "hard")]
        rows.append(f"| {VARIANT_TITLES.get(name, name)} | " + " | ".join(_fmt(v) for v in vals) + " |")
    return rows


def quality_table(quality: dict) -> list[str]:
    rows = ["| split | bucket | instances | source | median cm | p90 cm | coverage % |", "|---|---|---|---|---|---|---|"]
    for split, q in quality.items():
        for bucket, st in q.get("buckets", {}).items():
            for src, x in st.get("sources", {}).items():
                cov = x.get("coverage")
                rows.append(f"| {split} | {bucket} | {st.get('instances', '')} | {src} | {_fmt(x.get('median_cm'))} | "
                            f"{_fmt(x.get('p90_cm'))} | {_fmt(None if cov is None else 100 * cov)} |")
    return rows


def _flat_numbers(d: dict, prefix: str = "") -> dict[str, float]:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat_numbers(v, key + "."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[key] = v
    return out


def write_report(cfg: PipelineConfig, records) -> Path:
    """Write ``<runs_dir>/<name>/report.md`` (+ ``report_assets/``) from the records of a run."""
    root = Path(cfg.run.runs_dir) / cfg.run.name
    assets = root / "report_assets"
    if assets.exists():
        shutil.rmtree(assets)
    assets.mkdir(parents=True)
    by_name = {r.name: r for r in records}
    lines = [f"# neurocs run `{cfg.run.name}`", "",
             f"Written {time.strftime('%Y-%m-%d %H:%M:%S')}; dataset: {cfg.dataset.kind} ({cfg.dataset.root}).", ""]

    s4 = by_name.get("stage4_localize")
    if s4 and s4.path and (s4.path / "eval.json").exists():
        ev = json.loads((s4.path / "eval.json").read_text())
        for split in ev:
            lines += [f"## Car AP40 at IoU 0.7, split `{split}`", ""] + ap_table(ev, split) + [""]
    s2 = by_name.get("stage2_labels")
    if s2 and s2.path and (s2.path / "quality.json").exists():
        q = json.loads((s2.path / "quality.json").read_text())
        lines += ["## Stage-2 label quality against the exact NOCS (NOCS error × size)", ""] + quality_table(q) + [""]
    s3 = by_name.get("stage3_student")
    if s3 and s3.metrics:
        nums = _flat_numbers(s3.metrics)
        lines += ["## Student (stage 3)", "", "| metric | value |", "|---|---|"]
        lines += [f"| {k} | {v:.4g} |" for k, v in nums.items()] + [""]
    s1 = by_name.get("stage1_shape")
    if s1 and s1.metrics:
        nums = _flat_numbers(s1.metrics)
        lines += ["## Shape model (stage 1)", "", "| metric | value |", "|---|---|"]
        lines += [f"| {k} | {v:.4g} |" for k, v in nums.items()] + [""]

    lines += ["## Stages", "", "| stage | key | ran | wall s | peak RSS GB | artifact MB |", "|---|---|---|---|---|---|"]
    for r in records:
        m = {}
        if r.path and (r.path / "manifest.json").exists():
            m = json.loads((r.path / "manifest.json").read_text())
        lines.append(f"| {r.name} | {r.key} | {'yes' if r.ran else 'cached'} | {m.get('seconds', 0):.1f} | "
                     f"{m.get('peak_rss_bytes', 0) / 1e9:.2f} | {m.get('size_bytes', 0) / 1e6:.1f} |")
    lines.append("")

    pics = []
    for r in records:
        if not r.path:
            continue
        for pattern in ("pr_*.png", "pictures/*.png", "panels/*.png", "*panel*.png", "previews/*.png"):
            for p in sorted(r.path.glob(pattern))[:6]:
                dst = assets / f"{r.name}_{p.name}"
                if not dst.exists():
                    shutil.copy2(p, dst)
                    pics.append((r.name, dst))
    if pics:
        lines += ["## Pictures", ""]
        for stage, p in pics:
            lines += [f"**{stage}** — `{p.name}`", "", f"![{p.name}](report_assets/{p.name})", ""]
    out = root / "report.md"
    atomic_write_text(out, "\n".join(lines) + "\n")
    return out
