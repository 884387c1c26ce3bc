"""The paper's ablations on the synthetic world, side by side (``neurocs-pipeline ablate``).

Every row is the configured pipeline with a few config overrides; all rows share the config's run (and
its cache), so stages whose config and inputs did not change are reused — the reference row M is the
main run itself, and e.g. the "no score head" row reuses its stages 1–2. Each row reports Car AP40 3D Moderate on the val split for PnP only and with
scale fusion, and states whether the paper's direction holds here.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from neurocs.run.config import PipelineConfig, load_config
from neurocs.data.kitti import atomic_write_text


@dataclass(frozen=True)
class AblationRow:
    name: str                      # short id
    title: str                     # what the row is
    overrides: tuple[str, ...]     # --set style overrides on top of the base config
    variant: str = "pnp"           # stage-4 variant family read for "PnP only" (…_fusion for fusion)
    compare_to: str = ""           # row the paper's claim compares against
    claim: str = ""                # the paper's direction, e.g. "beats" / "worse than"


ROWS: tuple[AblationRow, ...] = (
    AblationRow("M", "NeurOCS-M (masks)", ()),
    AblationRow("ML", "NeurOCS-ML (+Lidar)", ("stage1.variant=ML",), compare_to="M", claim="at least as good as"),
    AblationRow("MC", "NeurOCS-MC (+completion)", ("stage1.variant=MC",), compare_to="M", claim="at least as good as"),
    AblationRow("MLC", "NeurOCS-MLC (+both)", ("stage1.variant=MLC",), compare_to="M", claim="at least as good as"),
    AblationRow("noKL", "without the KL term", ("stage1.kl=false",), compare_to="M", claim="worse than"),
    AblationRow("B0", "0 bases (canonical shape only)", ("stage1.num_bases=0",), compare_to="M", claim="worse than"),
    AblationRow("B64", "64 bases", ("stage1.num_bases=64",), compare_to="M", claim="at least as good as"),
    AblationRow("lidar_only", "student on Lidar NOCS, no shape model", ("stage2.label_source=lidar",),
                compare_to="M", claim="worse than"),
    AblationRow("completion_only", "student on completion NOCS, no shape model", ("stage2.label_source=completion",),
                compare_to="M", claim="worse than"),
    AblationRow("scene", "wider visual scope (crop enlarged 2x with context)", ("stage3.enlarge=2.0",),
                compare_to="M", claim="worse than"),
    AblationRow("noscore", "without score head and Jacobian (detector score)",
                ("stage3.score_head=false", "stage4.use_score_head=false"), variant="pnp", compare_to="M",
                claim="worse than"),
)


# the visual-scope row where the configured crop is already wider than the paper's (the synthetic default's
# stage3.enlarge = 1.5): the paper's tight crop, whose claim is then that it is at least as good as M
SCOPE_TIGHT = AblationRow("scene", "the paper's tight crop (enlarge 1.0; the config's crop is wider)",
                          ("stage3.enlarge=1.0",), compare_to="M", claim="at least as good as")


def resolve_row(row: AblationRow, base_cfg: PipelineConfig) -> AblationRow:
    """The row as run on ``base_cfg``: the visual-scope row compares the other scope with the configured
    one (a wider crop where the config crops tightly, the paper's tight crop where it crops wider)."""
    if row.name == "scene" and base_cfg.stage3.enlarge != 1.0:
        return SCOPE_TIGHT
    return row


def _ap(eval_json: dict, split: str, variant: str) -> float | None:
    try:
        return float(eval_json[split][variant]["AP40"]["3d"]["moderate"])
    except (KeyError, TypeError):
        return None


def _counts(eval_json: dict, split: str, variant: str) -> dict | None:
    """How many detections took the variant's own (PnP) box and how many kept the detector's, and why."""
    try:
        return dict(eval_json[split][variant]["counts"])
    except (KeyError, TypeError):
        return None


def _metrics(recs, stage: str) -> dict:
    """The metrics a stage's run record carries (the ones its manifest.json holds)."""
    return next((r.metrics for r in recs if r.name == stage), {}) or {}


def _label_and_student_quality(recs, train_split: str) -> dict:
    """The row's stage-2 labels (median NOCS error × size against the exact NOCS, share of mask pixels
    labelled; train split) and its student's median NOCS error on val — what the AP differences come from."""
    q: dict = {"labels_cm": None, "labels_coverage": None, "student_cm": None}
    lab = _metrics(recs, "stage2_labels").get("splits", {}).get(train_split, {})
    used = lab.get("quality_all", {}).get("rendered")          # "rendered" = the maps the label file holds
    if used:
        q["labels_cm"], q["labels_coverage"] = float(used["median_cm"]), float(used["coverage"])
    st = _metrics(recs, "stage3_student").get("exact_nocs_err_cm_median")
    if st is not None:
        q["student_cm"] = float(st)
    return q


def _replicate_name(seed: int) -> str:
    return f"M@seed{seed}"


def run_ablation(config_path: str | None, base_overrides: list[str], rows: list[str] | None = None,
                 log: Callable[[str], None] = print, on_row: Callable[[dict], None] | None = None,
                 ref_seeds: list[int] | tuple[int, ...] = ()) -> dict:
    """Run the rows (all by default) and return {row: {"pnp": ap, "pnp_fusion": ap, ...}}.

    ref_seeds: the reference row M is run again with each of these ``run.seed`` values (every stage
    retrained, stage 1 included) as rows "M@seed<s>"; their spread is the run-to-run noise the verdicts
    compare each difference with (see ``verdicts``). on_row(results so far) is called after every row
    (the CLI writes the table then, so a killed ablation keeps its finished rows; their stages are
    cached, so a re-run only runs the rest)."""
    from neurocs.run.pipeline import run_pipeline

    chosen = [r for r in ROWS if rows is None or r.name in rows]
    unknown = set(rows or []) - {r.name for r in ROWS}
    if unknown:
        raise ValueError(f"unknown ablation rows {sorted(unknown)} (rows: {[r.name for r in ROWS]})")
    ref = next(r for r in ROWS if r.name == "M")
    base_cfg = load_config(config_path, list(base_overrides))
    jobs = [(row.name, resolve_row(row, base_cfg), ()) for row in chosen]
    jobs += [(_replicate_name(int(sd)), ref, (f"run.seed={int(sd)}",)) for sd in ref_seeds]
    out: dict = {}
    for k, (name, row, extra) in enumerate(jobs, 1):
        t0 = time.time()
        cfg = load_config(config_path, list(base_overrides) + list(row.overrides) + list(extra))
        log(f"[ablate {k}/{len(jobs)}] {name}: {row.title} ({' '.join(row.overrides + extra) or 'defaults'})")
        recs = run_pipeline(cfg, "all")
        s4 = [r for r in recs if r.name == "stage4_localize"][0]
        ev = json.loads((s4.path / "eval.json").read_text())
        split = cfg.stage4.splits[0]
        out[name] = {
            "title": row.title if not extra else f"{row.title}, run.seed={cfg.run.seed}",
            "overrides": list(row.overrides + extra), "seed": cfg.run.seed, "claim": row.claim,
            "pnp": _ap(ev, split, row.variant), "pnp_fusion": _ap(ev, split, row.variant + "_fusion"),
            "base": _ap(ev, split, "base"), "oracle_pnp_fusion": _ap(ev, split, "oracle_pnp_fusion"),
            "hybrid_iou": _ap(ev, split, "hybrid_iou"), "pnp_counts": _counts(ev, split, row.variant),
            "hybrid_counts": _counts(ev, split, "hybrid_iou"),
            "pnp_fusion_ivw": _ap(ev, split, "pnp_fusion_ivw"), "base_student_score": _ap(ev, split, "base_student_score"),
            **_label_and_student_quality(recs, cfg.dataset.train_split),
            "seconds": round(time.time() - t0, 1), "stage4_key": s4.key,
        }
        if extra:
            out[name]["replicate_of"] = row.name
        if on_row is not None:
            on_row(dict(out))
    return out


def reference_stats(results: dict, ref: str = "M", field: str = "pnp_fusion") -> dict | None:
    """Mean, sample standard deviation, min, max and count of the reference row's AP over itself and its
    seed replicates ("M@seed<s>" rows); None with fewer than two runs."""
    vals = [float(r[field]) for n, r in results.items()
            if (n == ref or r.get("replicate_of") == ref) and r.get(field) is not None]
    if len(vals) < 2 or ref not in results:
        return None
    mean = sum(vals) / len(vals)
    sd = (sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)) ** 0.5
    return {"mean": mean, "sd": sd, "min": min(vals), "max": max(vals), "n": len(vals)}


def verdicts(results: dict) -> dict[str, str]:
    """Whether each row's paper direction holds here (on PnP + fusion, AP40 3D Moderate).

    With seed replicates of the reference row M, a row is compared with M's mean over its seeds and the
    difference is called within noise when it is smaller than twice M's seed standard deviation (each
    row is one seed, so its own draw carries about that noise); without replicates, with M itself."""
    by = {r.name: r for r in ROWS}
    stats = reference_stats(results)
    out = {}
    for name, res in results.items():
        if res.get("replicate_of"):
            out[name] = f"seed replicate of {res['replicate_of']}"
            continue
        row = by[name]
        claim = res.get("claim") or row.claim        # as run (resolve_row); older tables: the row's own
        ref = results.get(row.compare_to)
        if not row.compare_to or ref is None or res["pnp_fusion"] is None or ref["pnp_fusion"] is None:
            out[name] = "reference row" if not row.compare_to else "n/a (reference row not run)"
            continue
        a = res["pnp_fusion"]
        seeded = stats is not None and row.compare_to == "M"
        b = stats["mean"] if seeded else ref["pnp_fusion"]
        holds = a >= b if claim == "at least as good as" else a < b
        against = f"M's mean over {stats['n']} seeds" if seeded else row.compare_to
        text = f"paper: {claim} {row.compare_to} → {'holds' if holds else 'does NOT hold'} ({a:.2f} vs {b:.2f}, {against})"
        if seeded:
            band = 2.0 * stats["sd"]
            text += (f"; within noise (|Δ| {abs(a - b):.2f} < 2 sd {band:.2f})" if abs(a - b) < band
                     else f"; beyond noise (|Δ| {abs(a - b):.2f} ≥ 2 sd {band:.2f})")
        out[name] = text
    return out


def format_markdown(results: dict) -> str:
    v = verdicts(results)
    lines = ["| row | setting | labels: median cm (mask labelled) | student: median cm | "
             "AP40 3D Mod, PnP only | AP40 3D Mod, PnP + fusion | pnp_fusion_ivw | student score alone "
             "(base_student_score) | PnP box / detector box | hybrid_iou (PnP box / detector box) | "
             "paper's direction here (PnP + fusion) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    f = lambda x: "–" if x is None else f"{x:.2f}"  # noqa: E731
    cnt = lambda c: "–" if not c else f"{c['pnp']} / {c['detector']}"  # noqa: E731
    for name, r in results.items():
        lab = "–" if r.get("labels_cm") is None else f"{r['labels_cm']:.1f} ({100 * r['labels_coverage']:.0f} %)"
        stu = "–" if r.get("student_cm") is None else f"{r['student_cm']:.1f}"
        hyb = "–" if r.get("hybrid_iou") is None else f"{r['hybrid_iou']:.2f} ({cnt(r.get('hybrid_counts'))})"
        lines.append(f"| {name} | {r['title']} | {lab} | {stu} | {f(r['pnp'])} | {f(r['pnp_fusion'])} | "
                     f"{f(r.get('pnp_fusion_ivw'))} | {f(r.get('base_student_score'))} | "
                     f"{cnt(r.get('pnp_counts'))} | {hyb} | {v[name]} |")
    any_row = next(iter(results.values()), None)
    if any_row:
        lines.append(f"\nBase detector: {f(any_row['base'])}; oracle-NOCS PnP + fusion (bound): "
                     f"{f(any_row['oracle_pnp_fusion'])} (AP40 3D Moderate, same val split).")
    st, sp = reference_stats(results), reference_stats(results, field="pnp")
    if st is not None and sp is not None:
        extra = ""
        for field, what in (("labels_cm", "labels"), ("student_cm", "student")):
            q = reference_stats(results, field=field)
            if q is not None:
                extra += f", {what} {q['mean']:.1f} ± {q['sd']:.1f} cm ({q['min']:.1f}–{q['max']:.1f})"
        iv = reference_stats(results, field="pnp_fusion_ivw")
        if iv is not None:
            extra = f", pnp_fusion_ivw {iv['mean']:.2f} ± {iv['sd']:.2f}" + extra
        lines.append(f"Row M over {st['n']} seeds: PnP + fusion {st['mean']:.2f} ± {st['sd']:.2f} "
                     f"(min {st['min']:.2f}, max {st['max']:.2f}), PnP only {sp['mean']:.2f} ± {sp['sd']:.2f}"
                     f"{extra} (mean ± sample sd). Every other row is one seed (run.seed of the config).")
    else:
        lines.append("Every row is one seed: run with --ref-seeds to see which differences are noise.")
    return "\n".join(lines)


def write_results(results: dict, out: Path) -> None:
    atomic_write_text(out.with_suffix(".json"), json.dumps(results, indent=2))
    atomic_write_text(out.with_suffix(".md"), format_markdown(results) + "\n")


def written_by_ablate(path: Path) -> bool:
    """True when ``path`` is a table :func:`write_results` wrote (ablate replaces only its own files)."""
    path = Path(path)
    if path.suffix == ".md":
        with open(path, encoding="utf-8") as f:
            return f.readline().startswith("| row | setting |")
    if path.suffix == ".json":
        data = json.loads(path.read_text(encoding="utf-8"))
        return isinstance(data, dict) and all(isinstance(v, dict) and "title" in v and "pnp_fusion" in v
                                              for v in data.values())
    return False
