"""Stage 4's section of the run report and the report's headline, read from what stage 4 publishes:
``eval.json`` (the variants' AP and counts, :mod:`stage4_localize.variants`), ``analysis.json`` and its
pictures (:mod:`stage4_localize.analysis`), the PR curves and the pictures of boxes.

``eval.json`` is what :func:`stage4_localize.driver.write_and_evaluate` writes: ``{split: {variant: the
evaluator's EvalResult.to_json() ({"AP40": {"3d": {"easy": ..}, "bev": ..}, ...}) + "counts" ({"pnp": n,
"detector": n, "detector_why": {reason: n}}) + "description" + "oracle"}}``.

The headline sets NeurOCS against the base detector as a ratio, gives the oracle-NOCS bound and one
computed sentence on what limits the gap; it reads the figures of stages 2 and 3's sections
(``label_nocs_cm``, ``student_nocs_cm``: median NOCS errors against the exact NOCS).
"""
from __future__ import annotations

import math
from typing import Any

from neurocs.reports.reporting import ReportSection, SectionInput, add_pictures, artifact_link, fmt

__all__ = ["section", "collect_variants", "headline", "limit_sentence", "variants_table"]

DIFFS = ("easy", "moderate", "hard")


def _ap(variant: dict, metric: str = "3d", diff: str = "moderate") -> float | None:
    v = (variant.get("ap40") or {}).get(metric, {})
    x = v.get(diff) if isinstance(v, dict) else None
    return float(x) if isinstance(x, (int, float)) and math.isfinite(float(x)) else None


def _counts(c: Any) -> dict | None:
    """A variant's counts as the report shows them: ``{"pnp", "detector", "failed": {reason: n}}``."""
    if not isinstance(c, dict) or "pnp" not in c:
        return None
    why = c.get("detector_why") or {}
    return {"pnp": int(c["pnp"]), "detector": int(c.get("detector", 0)),
            "failed": {k: int(v) for k, v in why.items() if isinstance(v, (int, float))}}


def collect_variants(eval_json: Any) -> dict[str, dict[str, dict]]:
    """``{split: {variant: {"ap40": {...}, "counts": {...} | None, "description": str}}}`` from eval.json
    (module docstring); what is not in that shape is left out (a variant without an AP40 table, a split
    that is not a dict)."""
    out: dict[str, dict[str, dict]] = {}
    if not isinstance(eval_json, dict):
        return out
    for split, sv in eval_json.items():
        if not isinstance(sv, dict):
            continue
        res = {}
        for name, table in sv.items():
            ap = table.get("AP40") if isinstance(table, dict) else None
            if isinstance(ap, dict) and ap:
                oracle = " (oracle: uses ground truth)" if table.get("oracle") else ""
                res[name] = {"ap40": ap, "counts": _counts(table.get("counts")),
                             "description": (table.get("description") or name) + oracle}
        if res:
            out[split] = res
    return out


def _pick(variants: dict[str, dict], primary: str | None) -> tuple[str | None, str | None, str | None]:
    """(base, primary NeurOCS, oracle bound) variant names among ``variants``."""
    names = list(variants)
    base = "base" if "base" in variants else next((n for n in names if "base" in n or "detector" in n), None)
    oracles = [n for n in names if n.startswith("oracle")]
    oracle = max(oracles, key=lambda n: _ap(variants[n]) or -1.0) if oracles else None
    if primary not in variants:
        primary = next((n for n in ("pnp_fusion", "pnp") if n in variants), None) or \
            next((n for n in names if n not in (base, *oracles)), None)
    return base, primary, oracle


def _ratio(a: float | None, b: float | None) -> str:
    if a is None or b is None:
        return "–"
    return f"{a / b:.2f}×" if b > 0 else ("∞" if a > 0 else "–")


SWAPPED_INTO = {"depth": "pnp", "yaw": "pnp", "score": "pnp_fusion"}   # swap_true_<k> is <variant> with the true k


def limit_sentence(ap: dict[str, float | None], label_cm: float | None, student_cm: float | None,
                   counts: dict | None, analysis: Any = None, swaps: dict[str, float | None] | None = None) -> str:
    """One sentence, computed from the figures, on what limits NeurOCS against its bound.

    ap: {"base", "primary", "oracle"} AP40 3D Moderate; label_cm / student_cm: median NOCS error (cm) of the
    stage-2 labels and of the student against the exact NOCS; counts: the primary variant's
    {"pnp", "detector", "failed"}; analysis: stage 4's analysis.json (a string under "limit", "finding",
    "headline" or "summary" is used as it is); swaps: {"depth": AP, "yaw": AP, ...} of the variants that
    swap one true value into NeurOCS's boxes (``swap_true_<what>``), the error-analysis evidence."""
    if isinstance(analysis, dict):
        for k in ("limit", "finding", "headline", "summary"):
            if isinstance(analysis.get(k), str) and analysis[k].strip():
                return analysis[k].strip()
    base, prim, orc = ap.get("base"), ap.get("primary"), ap.get("oracle")
    parts = []
    swaps = {k: v for k, v in (swaps or {}).items() if v is not None}
    onto = {k: v for k, v in swaps.items() if isinstance(v, tuple)}
    if onto:        # (AP with the truth, the variant it is swapped into, that variant's AP): ranked by lift
        lift = {k: a / b if b else float("inf") for k, (a, _, b) in onto.items()}
        best = max(lift, key=lambda k: lift[k])
        a, on, b = onto[best]
        others = ", ".join(f"true {k} on `{o}`: {y:.2f} → {x:.2f}" for k, (x, o, y) in onto.items() if k != best)
        parts.append(f"the {best} error limits it most: the true {best} lifts `{on}` from {b:.2f} to {a:.2f} "
                     f"({lift[best]:.2f}×)" + (f" ({others})" if others else ""))
        swaps = {}
    if swaps and prim is not None:
        best = max(swaps, key=lambda k: swaps[k])
        others = ", ".join(f"true {k}: {v:.2f}" for k, v in swaps.items() if k != best)
        if swaps[best] > prim:
            parts.append(f"the {best} error limits it most: with the true {best} swapped in, NeurOCS reaches "
                         f"{swaps[best]:.2f} instead of {prim:.2f}" + (f" ({others})" if others else ""))
        else:
            parts.append("no single swapped-in true value (" + ", ".join(f"{k}: {v:.2f}" for k, v in swaps.items())
                         + f") lifts NeurOCS above {prim:.2f}: the errors compound")
    if orc is not None and base is not None and orc <= base:
        parts.append(f"even exact NOCS (oracle {orc:.2f}) does not beat the base detector ({base:.2f}), so the limit "
                     f"is downstream of the NOCS (PnP, score and fusion on these detections), not the student")
    elif student_cm is not None and label_cm is not None:
        if student_cm > 1.5 * label_cm:
            parts.append(f"the student is the limit: its NOCS is {student_cm:.1f} cm off (median, against the exact "
                         f"NOCS) where the labels it learns from are {label_cm:.1f} cm off")
        else:
            parts.append(f"the labels are the limit: the student ({student_cm:.1f} cm median NOCS error) is about as "
                         f"close to the exact NOCS as its labels ({label_cm:.1f} cm)")
        if orc is not None and prim is not None:
            parts[-1] += f"; exact NOCS would give {orc:.2f} instead of {prim:.2f}"
    elif orc is not None and prim is not None:
        parts.append(f"exact NOCS gives {orc:.2f} against {prim:.2f} with the student's NOCS, so the NOCS quality "
                     f"is the limit (no exact NOCS here to say whether labels or student)")
    if counts and counts.get("pnp") is not None and counts.get("detector") is not None:
        n = counts["pnp"] + counts["detector"]
        if n and counts["detector"] / n > 0.25:
            why = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in sorted((counts.get("failed") or {}).items(),
                                                                             key=lambda kv: -kv[1]) if v)
            parts.append(f"{counts['detector']} of {n} detections ({100 * counts['detector'] / n:.0f} %) were not "
                         f"solved and kept the detector's box" + (f" ({why})" if why else ""))
    if not parts:
        return "Not enough figures in this run to say what limits the gap."
    s = "; and ".join(parts)
    return s[0].upper() + s[1:] + "."


def headline(variants: dict[str, dict], primary: str | None, label_cm, student_cm, analysis=None) -> tuple[list[str], dict]:
    """Markdown lines of the headline and its figures (for summary.json)."""
    base, prim, orc = _pick(variants, primary)
    ap = {"base": _ap(variants[base]) if base else None, "primary": _ap(variants[prim]) if prim else None,
          "oracle": _ap(variants[orc]) if orc else None}
    fig = {"variants": {"base": base, "primary": prim, "oracle": orc}, "ap40_3d_moderate": ap,
           "ratio_primary_to_base": (ap["primary"] / ap["base"]) if ap["primary"] is not None and ap["base"] else None,
           "ratio_oracle_to_base": (ap["oracle"] / ap["base"]) if ap["oracle"] is not None and ap["base"] else None}
    counts = variants[prim].get("counts") if prim else None
    swaps = {n[len("swap_true_"):]: _ap(v) for n, v in variants.items() if n.startswith("swap_true_")}
    fig["swaps_ap40_3d_moderate"] = swaps
    # each swap against the variant it is swapped into (stage4_localize.variants.swap_variants)
    on = {k: SWAPPED_INTO.get(k) for k in swaps}
    if swaps and all(o in variants and _ap(variants[o]) is not None and swaps[k] is not None for k, o in on.items()):
        swaps = {k: (swaps[k], on[k], _ap(variants[on[k]])) for k in swaps}
    fig["limit"] = limit_sentence(ap, label_cm, student_cm, counts, analysis, swaps)
    lines = []
    if prim and base and ap["primary"] is not None and ap["base"] is not None:
        verdict = "beats" if ap["primary"] > ap["base"] else "does not beat"
        lines.append(f"**NeurOCS (`{prim}`) {verdict} its base detector: "
                     f"{ap['primary']:.2f} vs {ap['base']:.2f} AP40 3D Moderate, {_ratio(ap['primary'], ap['base'])}"
                     f" the detector.**")
    parts = [(n, _ap(variants[n])) for n in ("pnp", "pnp_fusion", "base_student_score") if n in variants and n != prim]
    parts = [(n, a) for n, a in parts if a is not None]
    if parts and ap["base"] is not None:
        what = {"pnp": "PnP boxes alone", "pnp_fusion": "the paper's 50/50 depth fusion",
                "base_student_score": "the detector's boxes with the student's score (the score alone)"}
        lines.append("Beside it: " + "; ".join(f"{what[n]} (`{n}`) {a:.2f} ({_ratio(a, ap['base'])})" for n, a in parts)
                     + ".")
        fig["beside"] = dict(parts)
    if orc and ap["oracle"] is not None:
        lines.append(f"With exact NOCS (the oracle bound, `{orc}`) the same PnP, score and fusion reach "
                     f"{ap['oracle']:.2f} ({_ratio(ap['oracle'], ap['base'])} the detector).")
    lines.append(fig["limit"])
    return lines, fig


def variants_table(variants: dict[str, dict]) -> list[str]:
    rows = ["| variant | what it is | 3D E | 3D M | 3D H | BEV E | BEV M | BEV H | PnP box | detector box | failed (why) |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, v in variants.items():
        vals = [fmt(_ap(v, m, d)) for m in ("3d", "bev") for d in DIFFS]
        c = v.get("counts") or {}
        failed = c.get("failed") or {}
        why = ", ".join(f"{k} {n}" for k, n in sorted(failed.items(), key=lambda kv: -kv[1]) if n) or "–"
        rows.append(f"| `{name}` | {v.get('description', '')} | " + " | ".join(vals) +
                    f" | {fmt(c.get('pnp'))} | {fmt(c.get('detector'))} | {why if c else '–'} |")
    return rows


def _stage4_lines(inp: SectionInput, variants: dict[str, dict[str, dict]]) -> list[str]:
    s, root, assets = inp.stage, inp.root, inp.assets
    lines = [f"## {inp.heading}", "",
             "Car AP40 (%) at IoU 0.7 per variant, easy / moderate / hard; *PnP box* = detections whose box comes "
             "from the PnP solution, *detector box* = detections that kept the detector's box (why: failed).", ""]
    for split, vs in variants.items():
        lines += [f"Split `{split}`:", ""] + variants_table(vs) + [""]
    m = s.metrics
    for split in variants:
        sm = m.get(split) if isinstance(m.get(split), dict) else {}
        sol = sm.get("solve") or {}
        if sol:
            lines += [f"PnP on `{split}`: {fmt(sol.get('attempted'))} detections attempted, {fmt(sol.get('solved'))} solved "
                      f"({fmt(sol.get('detections_per_s'), 0)} detections/s, mean {fmt(sol.get('mean_points'), 0)} points); "
                      f"median fusion factor k = {fmt(sol.get('fusion_k_median'), 3)}.", ""]
    lines += [f"Artifact: {artifact_link(root, s)}; {artifact_link(root, s, 'eval.json')}.", ""]
    add_pictures(lines, assets, s, ["pr_*.png"], "Precision–recall curves of the primary variant", 4)
    add_pictures(lines, assets, s, ["pictures/*.png"],
                 "Boxes on the image (green GT, orange detector, blue PnP with score), NOCS used, bird's-eye view", 4)
    an = s.json("analysis.json")
    if an is not None or (s.path and any(s.path.glob("analysis/*.png"))):
        lines += ["### Error analysis", ""]
        if isinstance(an, dict):
            lines += _analysis_tables(an) + _breakdown_tables(an)
            flat = [(k, v) for k, v in an.items() if isinstance(v, (str, int, float)) and not isinstance(v, bool)]
            if flat:
                lines += ["| item | value |", "|---|---|"]
                lines += [f"| {k} | {fmt(v, 3) if isinstance(v, float) else v} |" for k, v in flat[:30]] + [""]
            lines += [f"Full analysis: {artifact_link(root, s, 'analysis.json')}.", ""]
        add_pictures(lines, assets, s, ["analysis/*.png"], "Error analysis", 1000)
    return lines


ANALYSIS_COLUMNS = {  # key in analysis.json's per-variant "all" dict -> (title, format)
    "n": ("matched cars", "{:.0f}"), "abs_depth_rel_median": ("abs. depth err, median", "{:.1%}"),
    "abs_lateral_m_median": ("abs. lateral err, median m", "{:.2f}"), "yaw_err_deg_median": ("yaw err, median °", "{:.1f}"),
    "flip_rate": ("flipped (>90°)", "{:.0%}"), "iou3d_mean": ("3D IoU mean", "{:.3f}"),
    "iou3d_ge_0.7": ("3D IoU ≥ 0.7", "{:.0%}"), "iou3d_ge_0.5": ("3D IoU ≥ 0.5", "{:.0%}"),
}


def _analysis_tables(an: dict) -> list[str]:
    """Per split, one row per variant of the matched cars' pose errors (``<split>.variants.<v>.all``)."""
    out = []
    for split, sa in an.items():
        vs = sa.get("variants") if isinstance(sa, dict) else None
        if not isinstance(vs, dict):
            continue
        alls = {n: v.get("all") for n, v in vs.items() if isinstance(v, dict) and isinstance(v.get("all"), dict)}
        cols = [k for k in ANALYSIS_COLUMNS if any(k in a for a in alls.values())]
        if not alls or not cols:
            continue
        out += [f"Pose errors of the detections matched to a GT car, split `{split}`"
                + (f" ({sa['matched']} of {sa['detections']} detections matched)" if "matched" in sa and
                   "detections" in sa else "") + ":", "",
                "| variant | " + " | ".join(ANALYSIS_COLUMNS[c][0] for c in cols) + " |",
                "|---|" + "---|" * len(cols)]
        for n, a in alls.items():
            cells = []
            for c in cols:
                v = a.get(c)
                cells.append(ANALYSIS_COLUMNS[c][1].format(v) if isinstance(v, (int, float)) and
                             math.isfinite(float(v)) else "–")
            out.append(f"| `{n}` | " + " | ".join(cells) + " |")
        out.append("")
    return out


BREAKDOWNS = (("by_distance", "distance"), ("by_occlusion", "occlusion"), ("by_truncation", "truncation"),
              ("by_box_height", "box height"))


def _breakdown_tables(an: dict, variant: str = "pnp") -> list[str]:
    """Per split, where the student and its PnP fail: ``variant``'s pose errors and the student's NOCS
    (``student_nocs``) per distance / occlusion / truncation / box-height bin of the matched cars."""
    out = []
    for split, sa in an.items():
        if not isinstance(sa, dict):
            continue
        v = (sa.get("variants") or {}).get(variant)
        st = sa.get("student_nocs")
        if not isinstance(v, dict) or not isinstance(st, dict):
            continue
        out += [f"Where `{variant}` and the student fail, split `{split}` (matched cars; NOCS: median over "
                "instances, cm):", "",
                "| stratum | bin | cars | abs. depth err | abs. lateral m | yaw ° | flipped | 3D IoU ≥ 0.7 | "
                "student NOCS cm | mask recall |", "|---|---|---|---|---|---|---|---|---|---|"]
        f = lambda x, spec: spec.format(x) if isinstance(x, (int, float)) and math.isfinite(float(x)) else "–"  # noqa: E731
        for key, title in BREAKDOWNS:
            for b, e in (v.get(key) or {}).items():
                n = (st.get(key) or {}).get(b) or {}
                out.append(f"| {title} | {b} | {e.get('n', 0)} | {f(e.get('abs_depth_rel_median'), '{:.1%}')} | "
                           f"{f(e.get('abs_lateral_m_median'), '{:.2f}')} | {f(e.get('yaw_err_deg_median'), '{:.1f}')} | "
                           f"{f(e.get('flip_rate'), '{:.0%}')} | {f(e.get('iou3d_ge_0.7'), '{:.0%}')} | "
                           f"{f(n.get('err_cm_median_of_instances'), '{:.1f}')} | {f(n.get('mask_recall'), '{:.2f}')} |")
        out.append("")
    return out


def section(inp: SectionInput) -> ReportSection:
    """The section (placed first: it holds the run's result) and the report's headline."""
    s, cfg = inp.stage, inp.cfg
    ev = s.json("eval.json")
    variants = collect_variants(ev)
    out = ReportSection(_stage4_lines(inp, variants), lead=True,
                        summary={"variants": variants, "eval": ev, "analysis": s.json("analysis.json")})
    if variants:
        split = cfg.dataset.val_split if cfg.dataset.val_split in variants else next(iter(variants))
        label_cm, student_cm = inp.figures.get("label_nocs_cm"), inp.figures.get("student_nocs_cm")
        hl, head = headline(variants[split], s.metrics.get("primary"), label_cm, student_cm, s.json("analysis.json"))
        head["split"] = split
        head["label_cm"], head["student_cm"] = label_cm, student_cm      # NOCS error vs exact (neurocs.reports.results)
        out.headline = [f"Car AP40 at IoU 0.7, 3D Moderate, split `{split}`:", ""] + [f"- {h}" for h in hl] + [""]
        out.headline_figures = head
    return out
