"""``docs/RESULTS.md`` written from the runs' artifacts, so that no figure in it is typed by hand.

``neurocs-pipeline results RUN_DIR ... [--bench FILE ...] [--ablation FILE ...] [--candidate RUN_DIR ...] --out docs/RESULTS.md`` reads each run's
``summary.json`` (written by ``neurocs-pipeline run``) and groups the runs by world (the synthetic world's
seed, or the dataset root of real KITTI). Per world it writes every variant of stage 4 with its AP40 3D
Moderate per seed (``run.seed``), the mean +- sample sd over the seeds, the ratio of the mean to the base
detector of that world, and its counts (PnP box / detector box, the first seed's), plus the student's NOCS
error and the labels' beside it. ``--bench`` adds the JSON of ``bench/bench_detector_budget.py`` (the
simulated detector's error budget beside the published figures) or of ``bench/bench_student.py`` (the
student's levers); ``--ablation`` the rows of a ``neurocs-pipeline ablate`` JSON with their verdicts;
``--candidate RUN_DIR`` a run of a candidate setting beside the published runs of its world (never mixed
into their seed statistics). Each table names the files it came from.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["load_runs", "results_markdown", "write_results"]

HEADLINE = ("base", "pnp", "pnp_fusion", "pnp_fusion_ivw", "base_student_score")


def _ap(v: dict | None, metric: str = "3d") -> float | None:
    x = ((v or {}).get("ap40") or {}).get(metric, {}).get("moderate")
    return float(x) if isinstance(x, (int, float)) and math.isfinite(float(x)) else None


def load_runs(run_dirs) -> list[dict]:
    """Each run's summary.json with its folder; a folder without one is an error naming it."""
    out = []
    for d in run_dirs:
        p = Path(d).expanduser() / "summary.json"
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no summary.json (run `neurocs-pipeline run` for this run first)")
        s = json.loads(p.read_text())
        s["_path"] = str(p)
        out.append(s)
    return out


def _world(s: dict) -> str:
    cfg = s.get("config", {})
    ds = cfg.get("dataset", {})
    if ds.get("kind") == "synthetic":
        return f"synthetic world, synth.seed={cfg.get('synth', {}).get('seed')}, {cfg.get('synth', {}).get('frames')} frames"
    return f"{ds.get('kind')} `{ds.get('root')}`"


def _split(s: dict) -> str | None:
    vs = s.get("variants") or {}
    sp = (s.get("headline") or {}).get("split")
    return sp if sp in vs else (next(iter(vs)) if vs else None)


def _fmt(x, nd=2) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}f}"


def _student_cm(s: dict) -> tuple[float | None, float | None]:
    """(the student's, the labels') median NOCS error against the exact NOCS, cm (from the headline record)."""
    h = s.get("headline") or {}
    return h.get("student_cm"), h.get("label_cm")


def world_table(runs: list[dict]) -> list[str]:
    runs = sorted(runs, key=lambda s: s.get("config", {}).get("run", {}).get("seed", 0))
    seeds = [s.get("config", {}).get("run", {}).get("seed") for s in runs]
    split = _split(runs[0])
    per = [(s.get("variants") or {}).get(split, {}) for s in runs]
    names = [n for n in per[0] if all(n in p for p in per)]
    base = [_ap(p.get("base")) for p in per]
    base_mean = float(np.mean(base)) if all(b is not None for b in base) else None
    lines = [f"Split `{split}`, Car AP40 at IoU 0.7, 3D Moderate; seeds (`run.seed`, every stage retrained) "
             f"{', '.join(str(x) for x in seeds)}; from " + ", ".join(f"`{s['_path']}`" for s in runs) + ".", "",
             "| variant | " + " / ".join(f"seed {x}" for x in seeds) + " | mean ± sd | vs base | PnP box / detector box "
             "(seed " + str(seeds[0]) + ") |", "|---|---|---|---|---|"]
    order = [n for n in HEADLINE if n in names] + [n for n in names if n not in HEADLINE]
    for n in order:
        vals = [_ap(p[n]) for p in per]
        ok = [v for v in vals if v is not None]
        mean = float(np.mean(ok)) if ok else None
        sd = float(np.std(ok, ddof=1)) if len(ok) > 1 else None
        c = per[0][n].get("counts") or {}
        oracle = " *(oracle)*" if "oracle" in n or n.startswith("swap_") else ""
        ratio = f"{mean / base_mean:.2f}×" if mean is not None and base_mean else "–"
        lines.append(f"| `{n}`{oracle} | " + " / ".join(_fmt(v) for v in vals) + f" | {_fmt(mean)} ± {_fmt(sd)} | "
                     f"{ratio} | {c.get('pnp', '–')} / {c.get('detector', '–')} |")
    halves = [((s.get("eval") or {}).get(split) or {}) for s in runs]
    named = [n for n in order if all("halves" in (h.get(n) or {}) for h in halves)]
    if named:
        lines += ["", "The detector's calibration cross-fitted (`stage4.detector_calibration: crossfit`): each half of "
                  "the split calibrated on the other; AP40 3D Moderate of each half apart, per seed (half 0 / half 1):", "",
                  "| variant | " + " | ".join(f"seed {x}" for x in seeds) + " |", "|---|" + "---|" * len(seeds)]
        for n in named:
            lines.append(f"| `{n}` | " + " | ".join(
                " / ".join(_fmt(h[n]["halves"][k]["3d_moderate"]) for k in ("0", "1")) for h in halves) + " |")
    st = [_student_cm(s) for s in runs]
    if any(a is not None for a, _ in st):
        lines += ["", "Student NOCS error (val, median, against the exact NOCS): "
                  + " / ".join(_fmt(a, 1) for a, _ in st) + " cm; its labels: " + " / ".join(_fmt(b, 1) for _, b in st)
                  + " cm (per seed)."]
    return lines


def budget_tables(bench: dict, path: str) -> list[str]:
    """The detector's budget (bench/bench_detector_budget.py JSON) beside the published figures."""
    from neurocs.synth.budget import (MONODLE_ALL_BUT, PUBLISHED_DEPTH_MAE, TARGET_DEPTH_MAE, TARGET_LIFT,
                                      TARGET_LOCATION_OVER_DEPTH)
    lines = [f"From `{path}` (`bench/bench_detector_budget.py`): each world's actual detections, and the mean ± sd "
             f"over more draws of the same noise model. Published: MonoDLE (CVPR 2021) Table 1, MonoUNI (NeurIPS "
             f"2023) Table 7 (GUPNet {PUBLISHED_DEPTH_MAE['GUPNet']}, DEVIANT {PUBLISHED_DEPTH_MAE['DEVIANT']}).", ""]
    rows = [("AP40 3D Moderate (base)", ("ap3d_moderate",), "15–20"),
            ("lift: GT depth", ("swap_lift", "depth"), f"{TARGET_LIFT['depth']:.2f}"),
            ("lift: GT projected centre", ("swap_lift", "center"), f"{TARGET_LIFT['center']:.2f}"),
            ("GT location / GT depth", ("location_over_depth",), f"{TARGET_LOCATION_OVER_DEPTH:.2f}"),
            ("lift: GT 3D location", ("swap_lift", "location"), f"{TARGET_LIFT['location']:.2f} (cannot hold)"),
            ("lift: GT size", ("swap_lift", "size"), f"{TARGET_LIFT['size']:.2f}"),
            ("lift: GT orientation", ("swap_lift", "yaw"), f"{TARGET_LIFT['yaw']:.2f}"),
            ("all true but depth (AP)", ("all_but", "depth"), f"{MONODLE_ALL_BUT['depth']:.2f} (of 99.97)"),
            ("all true but centre (AP)", ("all_but", "center"), f"{MONODLE_ALL_BUT['center']:.2f} (of 99.97)"),
            ("depth MAE 0–20 m", ("depth_mae", "0-20"), f"{TARGET_DEPTH_MAE[0]:.3f}"),
            ("depth MAE 20–40 m", ("depth_mae", "20-40"), f"{TARGET_DEPTH_MAE[1]:.3f}"),
            ("depth MAE 40+ m", ("depth_mae", "40-inf"), f"{TARGET_DEPTH_MAE[2]:.3f}"),
            ("depth MAE all", ("depth_mae", "all"), f"{TARGET_DEPTH_MAE[3]:.3f}"),
            ("size median abs rel. err. h", ("size", "h", "median_abs_rel"), "order l > h > w"),
            ("size median abs rel. err. w", ("size", "w", "median_abs_rel"), ""),
            ("size median abs rel. err. l", ("size", "l", "median_abs_rel"), ""),
            ("Spearman(score, 3D IoU), all", ("score_iou_spearman",), "not published"),
            ("2D AP40 Moderate", ("ap_bbox_moderate",), ""),
            ("AOS Moderate", ("aos_moderate",), "")]

    def get(b, keys):
        for k in keys:
            b = b[k]
        return float(b)
    worlds = bench.get("worlds", {})
    head = "| quantity | " + " | ".join(f"world {w}: actual | draws mean ± sd" for w in worlds) + " | target |"
    lines += [head, "|---|" + "---|---|" * len(worlds) + "---|"]
    for label, keys, target in rows:
        cells = []
        for w, rec in worlds.items():
            a = get(rec["val"]["actual"], keys)
            d = np.array([get(b, keys) for b in rec["val"]["draws"]])
            cells.append(f"{a:.3f} | {d.mean():.3f} ± {d.std(ddof=1) if len(d) > 1 else 0:.3f}")
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {target} |")
    opt = [f"world {w}: depth MAE on train {rec['train_optimism']['depth_mae_all']:.2f}× val's, AP40 3D Mod "
           f"{rec['train_optimism']['ap3d_moderate']:.2f}× val's" for w, rec in worlds.items() if "train_optimism" in rec]
    if opt:
        lines += ["", "Train-split optimism (the frames the simulated detector 'trained' on): " + "; ".join(opt) + "."]
    return lines


README_BEGIN, README_END = "<!-- results:headline (neurocs-pipeline results --readme) -->", "<!-- /results:headline -->"
HEADLINE_TITLES = {"base": "the simulated base detector", "pnp": "NeurOCS PnP alone (student NOCS)",
                   "pnp_fusion": "PnP + the paper's 50/50 depth fusion", "pnp_fusion_ivw":
                   "PnP + calibrated per-parameter fusion (published)", "base_student_score":
                   "the detector's boxes with the student's score (the score alone)",
                   "oracle_pnp_fusion": "exact NOCS + fusion (the bound)"}


def _mean_sd(runs: list[dict], name: str) -> tuple[float | None, float | None, int]:
    vals = [_ap((s.get("variants") or {}).get(_split(s), {}).get(name)) for s in runs]
    vals = [v for v in vals if v is not None]
    if not vals:
        return None, None, 0
    return float(np.mean(vals)), (float(np.std(vals, ddof=1)) if len(vals) > 1 else None), len(vals)


def headline_block(runs: list[dict]) -> str:
    """README's headline table: per world the seed mean +- sd of the headline variants and the ratio to
    that world's detector (between README_BEGIN / README_END)."""
    groups: dict[str, list[dict]] = {}
    for s in runs:
        groups.setdefault(_world(s), []).append(s)
    worlds = list(groups)
    lines = [README_BEGIN, "", "| variant | " + " | ".join(f"{w} ({len(groups[w])} seed{'s' if len(groups[w]) != 1 else ''})" for w in worlds) + " |",
             "|---|" + "---|" * len(worlds)]
    for n, title in HEADLINE_TITLES.items():
        cells = []
        for w in worlds:
            m, sd, k = _mean_sd(groups[w], n)
            b, _, _ = _mean_sd(groups[w], "base")
            cells.append("–" if m is None else f"{m:.2f}" + (f" ± {sd:.2f}" if sd is not None else "")
                         + (f" ({m / b:.2f}×)" if b else ""))
        lines.append(f"| `{n}`: {title} | " + " | ".join(cells) + " |")
    lines += ["", "Car AP40 3D Moderate on each world's val split, mean ± sd over `run.seed` (every stage "
              "retrained), ratio to that world's detector; every figure from `docs/RESULTS.md`.", "", README_END]
    return "\n".join(lines)


def replace_block(text: str, block: str, path) -> str:
    if README_BEGIN not in text or README_END not in text:
        raise ValueError(f"{path}: no {README_BEGIN} ... {README_END} block to replace")
    a = text.index(README_BEGIN)
    b = text.index(README_END) + len(README_END)
    return text[:a] + block + text[b:]


def config_difference(run: dict, ref: dict) -> list[str]:
    """The ``key=value`` settings of ``run``'s config that differ from ``ref``'s (run name, seed and the
    progress display aside). A field one of the two summaries lacks (added to the code after that run) is
    taken at its built-in default, which is what that run used."""
    from neurocs.reports.report import _flat
    from neurocs.run.config import PipelineConfig, to_plain
    default = _flat(to_plain(PipelineConfig()))
    a, b = _flat(run.get("config", {})), _flat(ref.get("config", {}))
    skip = {"run.name", "run.seed", "run.progress"}
    get = lambda d, k: d.get(k, default.get(k))  # noqa: E731
    return [f"{k}={get(a, k)}" for k in sorted(set(a) | set(b)) if k not in skip and get(a, k) != get(b, k)]


CANDIDATE_VARIANTS = ("pnp", "pnp_fusion", "pnp_fusion_ivw", "base_student_score")


def candidate_table(cands: list[dict], runs: list[dict]) -> list[str]:
    """Runs of a candidate setting beside the published runs of their world: each candidate's difference in
    config from them, its AP40 3D Moderate per headline variant against the world's seed mean ± sd (and
    the same seed's run), the PnP-box counts and the student's error."""
    groups: dict[str, list[dict]] = {}
    for r in runs:
        groups.setdefault(_world(r), []).append(r)
    lines = ["Each row one run of a candidate setting (every stage after the changed one retrained, the rest "
             "from the cache), beside the published runs of its world: their mean ± sd over seeds, and in "
             "brackets the published run of the candidate's own seed.", "",
             "| candidate run | world | setting (vs the published runs) | seed | "
             + " | ".join(f"`{v}`" for v in CANDIDATE_VARIANTS)
             + " | PnP box / detector box | student cm (published) |",
             "|---|---|---|---|" + "---|" * len(CANDIDATE_VARIANTS) + "---|---|"]
    for c in cands:
        world = _world(c)
        ref = groups.get(world, [])
        seed = c.get("config", {}).get("run", {}).get("seed")
        same = next((r for r in ref if r.get("config", {}).get("run", {}).get("seed") == seed), None)
        diff = config_difference(c, same or ref[0]) if ref else ["(no published run of this world given)"]
        split = _split(c)
        v = (c.get("variants") or {}).get(split, {})
        cells = []
        for n in CANDIDATE_VARIANTS:
            m, sd, k = _mean_sd(ref, n)
            own = _ap(((same or {}).get("variants") or {}).get(_split(same), {}).get(n)) if same else None
            ref_txt = "" if m is None else f" vs {m:.2f}" + (f" ± {sd:.2f}" if sd is not None else "") + \
                (f" [{own:.2f}]" if own is not None else "")
            cells.append(_fmt(_ap(v.get(n))) + ref_txt)
        cnt = (v.get("pnp") or {}).get("counts") or {}
        st = _student_cm(c)[0]
        ref_st = [x for x in (_student_cm(r)[0] for r in ref) if x is not None]
        st_txt = _fmt(st, 1) + (f" ({np.mean(ref_st):.1f})" if ref_st else "")
        lines.append(f"| `{c['_path']}` | {world} | {' '.join(f'`{d}`' for d in diff) or '(none)'} | {seed} | "
                     + " | ".join(cells) + f" | {cnt.get('pnp', '–')} / {cnt.get('detector', '–')} | {st_txt} |")
    return lines


def _stage4_key(s: dict) -> str | None:
    return ((s.get("stages") or {}).get("stage4_localize") or {}).get("key")


def ablation_base(results: dict, runs: list[dict], candidates: list[dict]) -> str:
    """Which run row M of an ablation is (by its stage-4 key): a published run, a candidate run, or neither."""
    key = (results.get("M") or {}).get("stage4_key")
    if not key:
        return "Row M's run is not recorded in the file."
    for r in runs:
        if _stage4_key(r) == key:
            return f"Row M is the published run `{r['_path']}`."
    for c in candidates:
        if _stage4_key(c) == key:
            world = [r for r in runs if _world(r) == _world(c)]
            diff = config_difference(c, world[0]) if world else []
            return (f"Row M is the candidate run `{c['_path']}`, **not** the published setting: it differs from the "
                    f"published runs by {' '.join(f'`{d}`' for d in diff) or '(nothing)'}; its rows are measured on that setting.")
    return f"Row M (stage-4 key {key}) is none of the runs tabled here."


def ablation_section(results: dict, path: str, runs: list[dict] = (), candidates: list[dict] = ()) -> list[str]:
    """The rows of one ``neurocs-pipeline ablate`` JSON (its own table and verdicts, :mod:`neurocs.run.ablate`)."""
    from neurocs.run.ablate import format_markdown
    seeds = sorted({int(r["seed"]) for r in results.values() if r.get("seed") is not None})
    return [f"From `{path}` (`neurocs-pipeline ablate`): {len(results)} rows, every row one run of the whole "
            f"pipeline (stages whose config did not change reused from the cache) on the same world and val split; "
            f"run seeds {', '.join(map(str, seeds)) or '–'}. {ablation_base(results, list(runs), list(candidates))} "
            "Labels: train split, median NOCS error × size against "
            "the exact NOCS (share of GT-mask pixels labelled); student: val, median against the exact NOCS. The "
            "verdict column reads the paper's 50/50 `pnp_fusion`, as the paper's ablation does.", "",
            format_markdown(results)]


def results_markdown(runs: list[dict], benches: list[tuple[str, dict]] = (),
                     ablations: list[tuple[str, dict]] = (), candidates: list[dict] = ()) -> str:
    lines = ["# Results", "", "Written by `neurocs-pipeline results` from the runs' `summary.json` and the benches' "
             "JSON named beside each table: regenerate it, never edit a figure by hand.", ""]
    groups: dict[str, list[dict]] = {}
    for s in runs:
        groups.setdefault(_world(s), []).append(s)
    for world, rs in groups.items():
        lines += [f"## {world}", ""] + world_table(rs) + [""]
    if candidates:
        lines += ["## Candidate settings run through the whole pipeline", ""] + candidate_table(list(candidates), runs) + [""]
    for path, b in benches:
        if "candidates" in b:
            lines += [f"## The student's learning per CPU-second (levers): `{Path(path).name}`", ""] \
                + student_bench_table(b, path) + [""]
        else:
            lines += ["## The simulated base detector's error budget", ""] + budget_tables(b, path) + [""]
    for path, a in ablations:
        lines += [f"## The paper's ablation rows: `{Path(path).name}`", ""] + ablation_section(a, path, runs, candidates) + [""]
    return "\n".join(lines)


DEFAULT_CELL = "(the config's default when benched)"


def student_bench_table(bench: dict, path: str) -> list[str]:
    """One row per candidate of bench/bench_student.py's JSON: cost, throughput, val error at the budget."""
    env = bench["environment"]
    shared = "nothing else on the cores" if env.get("alone", True) else f"shared: {env.get('shared', 'yes')}"
    lines = [f"From `{path}` (`bench/bench_student.py`, run `{bench['run']}`): every candidate trained for "
             f"a budget of {bench['budget_s']:.0f} s of float32 training (epochs set from its probed throughput unless it "
             f"sets `stage3.epochs`; compare by the train-seconds column) on "
             f"{env['cpu']}, {env['threads']} threads, float32 matmul {env['matmul_gflops']:.0f} GFLOP/s ({shared}). "
             "Val split, GT boxes, exact NOCS, flip TTA; few points = crops with < 8 foreground pixels.", "",
             "| candidate | overrides | GFLOP/crop | crops/s | steps | train s | NOCS cm median | p90 | mask IoU | "
             "few points | score ρ |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in bench["candidates"]:
        lines.append(f"| {r['name']} | {' '.join(f'`{o}`' for o in r['overrides']) or DEFAULT_CELL} | "
                     f"{r['gflop_per_crop']:.2f} | {r['crops_per_s_train']:.1f} | {r['steps']} | {r['train_seconds']:.0f} | "
                     f"{r['nocs_err_cm_median']:.2f} | {r['nocs_err_cm_p90']:.1f} | {r['mask_iou']:.3f} | "
                     f"{100 * r['few_points_frac']:.1f} % | {_fmt(r.get('score_spearman'), 3)} |")
    return lines


def write_results(run_dirs, out: Path, bench_files=(), readme: Path | None = None, ablation_files=(),
                  candidate_dirs=()) -> Path:
    """Write the results document; with ``readme`` also its headline block (README_BEGIN .. README_END)."""
    from neurocs.run.ablate import written_by_ablate
    from neurocs.utils.atomic import atomic_write_text
    benches = [(str(p), json.loads(Path(p).expanduser().read_text())) for p in bench_files]
    ablations = []
    for p in ablation_files:
        if not written_by_ablate(Path(p).expanduser()):
            raise ValueError(f"{p}: not an ablation table of `neurocs-pipeline ablate` (its .json)")
        ablations.append((str(p), json.loads(Path(p).expanduser().read_text())))
    runs = load_runs(run_dirs)
    out = Path(out).expanduser()
    atomic_write_text(out, results_markdown(runs, benches, ablations, load_runs(candidate_dirs)) + "\n")
    if readme is not None:
        readme = Path(readme).expanduser()
        atomic_write_text(readme, replace_block(readme.read_text(), headline_block(runs), readme))
    return out
