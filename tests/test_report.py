"""Issue 16: the run report (report.md + summary.json) of the tiny run, stage 4's eval.json,
the computed headline, TensorBoard event files of stages 1 and 3, titled panels, and progress lines for logs."""
from __future__ import annotations

import io
import json
import re
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from neurocs import viz
from neurocs.run.config import load_config
from neurocs.utils.progress import LineProgress, progress_bar
from neurocs.reports.report import config_differences, write_report
from stage4_localize.report import collect_variants, headline, limit_sentence

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "tiny.yaml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _cfg(tmp: Path, runs: str = "runs", extra=()):
    return load_config(TINY, [f"run.runs_dir={tmp / runs}", f"dataset.root={tmp / 'data'}", "run.progress=false",
                              *extra])


def _links(md: str) -> tuple[list[str], list[str]]:
    """(image targets, other link targets) of a markdown text."""
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    links = [t for t in re.findall(r"(?<!!)\[[^\]]*\]\(([^)]+)\)", md)]
    return images, links


# ------------------------------------------------------------------------------------------ the tiny run

@pytest.fixture(scope="module")
def tiny_report(tiny_run):
    tmp, _ = tiny_run
    cfg = _cfg(tmp)
    path = write_report(cfg)            # records taken from the config's published artifacts
    return tmp, cfg, path, path.read_text(), json.loads((path.parent / "summary.json").read_text())


def test_tiny_report_has_its_sections_in_order(tiny_report):
    _, _, _, md, _ = tiny_report
    heads = [l for l in md.splitlines() if l.startswith("## ")]
    want = ["## Headline", "## Stage 4", "## Stage 1", "## Stage 2", "## Stage 3", "## Environment",
            "## Configuration", "## Stages"]
    pos = [next((i for i, h in enumerate(heads) if h.startswith(w)), None) for w in want]
    assert None not in pos, f"missing sections: {[w for w, p in zip(want, pos) if p is None]} in {heads}"
    assert pos == sorted(pos), heads
    # curated, not a dump of every metric key
    for dumped in ("mesh_triangles", "resumed_from_epoch", "cpu_seconds", "final.prior"):
        assert dumped not in md, dumped
    # units on the per-stage tables
    assert "| figure | value | unit |" in md and "| cm |" in md and "crops/s" in md and "rays/s" in md


def test_tiny_report_pictures_and_links_exist(tiny_report):
    tmp, cfg, path, md, summary = tiny_report
    root = path.parent
    images, links = _links(md)
    assert images and links
    for rel in images:
        p = root / rel
        assert p.is_file(), f"picture {rel} missing"
        assert p.read_bytes()[:8] == PNG_MAGIC and p.stat().st_size > 500, rel
    for rel in links:
        assert (root / rel).exists(), f"link {rel} points nowhere"
    names = " ".join(images)
    for what in ("stage1_curves.png", "stage3_curves.png", "stage1_shape_previews_", "stage2_labels_quality_train",
                 "stage3_student_panels_", "stage4_localize_pr_", "stage4_localize_pictures_"):
        assert what in names, f"no {what} picture among {images}"
    assert sorted(p.name for p in (root / "report_assets").iterdir()) == sorted(summary["pictures"])


def test_tiny_headline_is_computed_from_eval_json(tiny_report):
    tmp, cfg, path, md, summary = tiny_report
    key = summary["stages"]["stage4_localize"]["key"]
    ev = json.loads((path.parent / "stage4_localize" / key / "eval.json").read_text())
    ap = lambda n: ev["val"][n]["AP40"]["3d"]["moderate"]  # noqa: E731
    h = summary["headline"]
    prim, base, orc = h["variants"]["primary"], h["variants"]["base"], h["variants"]["oracle"]
    assert base == "base" and prim is not None and orc.startswith("oracle")
    assert h["ratio_primary_to_base"] == pytest.approx(ap(prim) / ap(base), rel=1e-9)
    assert h["ratio_oracle_to_base"] == pytest.approx(ap(orc) / ap(base), rel=1e-9)
    assert f"{ap(prim):.2f} vs {ap(base):.2f} AP40 3D Moderate, {ap(prim) / ap(base):.2f}×" in md
    assert h["limit"] in md and len(h["limit"]) > 20


def test_tiny_summary_json_holds_the_full_metric_set(tiny_report):
    tmp, cfg, path, md, summary = tiny_report
    for st in ("stage1_shape", "stage2_labels", "stage3_student", "stage4_localize"):
        m = json.loads((path.parent / st / summary["stages"][st]["key"] / "manifest.json").read_text())
        m["files"] = len(m["files"])            # the per-file records are counted, not copied
        assert summary["stages"][st]["manifest"] == m, st
    env = summary["environment"]
    assert env["matmul_fp32_gflops"] > 0 and env["torch"] and env["numba"] and env["cpu_model"]
    assert f"{env['matmul_fp32_gflops']:.1f} GFLOP/s" in md
    diffs = {d["key"]: (d["default"], d["value"]) for d in summary["config_differences"]}
    assert diffs["synth.frames"] == (200, 8) and diffs["run.name"] == ("synthetic", "tiny")
    assert "| `synth.frames` | `200` | `8` |" in md


def test_tiny_run_writes_tensorboard_events_for_stages_1_and_3(tiny_report):
    ea_mod = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    tmp, cfg, path, md, summary = tiny_report
    tags = {}
    for st in ("stage1_shape", "stage3_student"):
        folder = path.parent / st / summary["stages"][st]["key"]
        assert list(folder.glob("events.out.tfevents.*")), f"{st}: no event file beside metrics.jsonl"
        ea = ea_mod.EventAccumulator(str(folder), size_guidance={"scalars": 0, "images": 0})
        ea.Reload()
        tags[st] = ea
    s1, s3 = tags["stage1_shape"], tags["stage3_student"]
    m1 = [json.loads(l) for l in (path.parent / "stage1_shape" / summary["stages"]["stage1_shape"]["key"] /
                                  "metrics.jsonl").read_text().splitlines() if l.strip()]
    loss_steps = [r["step"] for r in m1 if "loss" in r]
    assert [e.step for e in s1.Scalars("loss")] == loss_steps
    assert [e.value for e in s1.Scalars("loss")] == pytest.approx([r["loss"] for r in m1 if "loss" in r], rel=1e-6)
    assert {"lr_factor", "eval_val/mean_iou", "eval_val/nocs_median_cm"} <= set(s1.Tags()["scalars"])
    assert any(t.startswith("previews/") for t in s1.Tags()["images"])
    m3 = [json.loads(l) for l in (path.parent / "stage3_student" / summary["stages"]["stage3_student"]["key"] /
                                  "metrics.jsonl").read_text().splitlines() if l.strip()]
    assert [e.step for e in s3.Scalars("loss")] == [r["epoch"] for r in m3]
    assert {"lr", "mask", "nocs", "exact_nocs_err_cm_median"} <= set(s3.Tags()["scalars"])
    assert any(t.startswith("student/panels_") for t in s3.Tags()["images"])


# ------------------------------------------------------------------------------------------ eval.json shapes

def _ap_table(m: float) -> dict:
    return {"AP40": {"3d": {"easy": m + 1, "moderate": m, "hard": m - 1},
                     "bev": {"easy": m + 3, "moderate": m + 2, "hard": m + 1}}}


def _fake_run(tmp: Path, eval_json, analysis=None, pngs=()) -> tuple:
    cfg = _cfg(tmp)
    s4 = tmp / "runs" / "tiny" / "stage4_localize" / "k4"
    s4.mkdir(parents=True)
    (s4 / "eval.json").write_text(json.dumps(eval_json))
    (s4 / "manifest.json").write_text(json.dumps({"seconds": 2.5, "peak_rss_bytes": 2e9, "size_bytes": 3e6,
                                                  "device": "cpu", "metrics": {"primary": "pnp_fusion"}}))
    if analysis is not None:
        (s4 / "analysis.json").write_text(json.dumps(analysis))
    for name in pngs:
        from neurocs.data.kitti import write_png
        write_png(s4 / "analysis" / name, np.full((20, 30, 3), 100, np.uint8))
    rec = SimpleNamespace(name="stage4_localize", key="k4", ran=True, path=s4, metrics={})
    return cfg, [rec]


def _table(m: float, pnp: int, detector: int, why: dict, description: str, oracle: bool = False) -> dict:
    """One variant of eval.json as stage 4 writes it (stage4_localize.driver.write_and_evaluate)."""
    return {**_ap_table(m), "counts": {"detections": pnp + detector, "pnp": pnp, "detector": detector,
                                       "detector_why": why}, "description": description, "oracle": oracle}


def test_eval_json_renders_every_variant_counts_and_analysis(tmp_path):
    ev = {"val": {
        "base": _table(10.0, 0, 40, {}, "the detector's own boxes"),
        "pnp_fusion": _table(15.0, 30, 10, {"few_points": 7, "not_converged": 3}, "PnP + scale fusion"),
        "weird_new_one": _table(12.0, 1, 39, {}, "something the lead invented"),
        "oracle_pnp_fusion": _table(30.0, 38, 2, {"no_match": 2}, "exact NOCS", oracle=True)}}
    cfg, recs = _fake_run(tmp_path, ev, analysis={"limit": "Depth errors beyond 40 m dominate.", "n_bins": 4},
                          pngs=("a_depth.png", "b_yaw.png"))
    md = write_report(cfg, recs, measure_environment=False).read_text()
    assert "| `weird_new_one` | something the lead invented | 13.00 | 12.00 | 11.00 | 15.00 | 14.00 | 13.00 | 1 | 39 |" in md
    assert "| `pnp_fusion` | PnP + scale fusion | 16.00 | 15.00 | 14.00 |" in md and "few_points 7, not_converged 3" in md
    assert "| `oracle_pnp_fusion` | exact NOCS (oracle: uses ground truth) |" in md
    assert "15.00 vs 10.00 AP40 3D Moderate, 1.50×" in md and "reach 30.00 (3.00× the detector)" in md
    assert "Depth errors beyond 40 m dominate." in md          # the error analysis's own sentence
    images, _ = _links(md)
    assert "report_assets/stage4_localize_analysis_a_depth.png" in images
    assert "report_assets/stage4_localize_analysis_b_yaw.png" in images
    assert "| n_bins | 4 |" in md


def test_collect_variants_reads_what_stage4_writes():
    ev = {"val": {"base": _table(10.0, 0, 10, {"variant_keeps_detector": 10}, "the detector's rows"),
                  "pnp": {**_ap_table(5.0), "description": "PnP box"},            # no counts: None
                  "not_a_variant": {"frames": 3}},                                 # no AP40 table: left out
          "train": "garbage"}
    v = collect_variants(ev)
    assert list(v) == ["val"] and list(v["val"]) == ["base", "pnp"]
    assert v["val"]["base"] == {"ap40": _ap_table(10.0)["AP40"], "description": "the detector's rows",
                                "counts": {"pnp": 0, "detector": 10, "failed": {"variant_keeps_detector": 10}}}
    assert v["val"]["pnp"]["counts"] is None and v["val"]["pnp"]["description"] == "PnP box"


@pytest.mark.parametrize("ev", [{}, {"variants": {}}, {"variants": {"x": {}}}, {"val": {"base": {"AP40": {}}}},
                                [], {"val": "garbage"}])
def test_report_tolerates_missing_keys(tmp_path, ev):
    cfg, recs = _fake_run(tmp_path, ev)
    md = write_report(cfg, recs, measure_environment=False).read_text()
    assert "## Headline" not in md and "## Stages" in md and "## Environment" in md


# ------------------------------------------------------------------------------------------ headline logic

def test_limit_sentence_names_the_limit_from_the_figures():
    ap = {"base": 16.5, "primary": 10.5, "oracle": 34.1}
    s = limit_sentence(ap, label_cm=5.8, student_cm=25.3, counts={"pnp": 90, "detector": 10, "failed": {}})
    assert s.startswith("The student is the limit: its NOCS is 25.3 cm off") and "5.8 cm" in s and "34.10" in s
    assert "not solved" not in s                               # 10 % unsolved is not named
    s = limit_sentence(ap, label_cm=20.0, student_cm=25.0, counts=None)
    assert s.startswith("The labels are the limit")
    s = limit_sentence({"base": 16.5, "primary": 10.0, "oracle": 12.0}, 5.0, 25.0, None)
    assert s.startswith("Even exact NOCS (oracle 12.00) does not beat the base detector (16.50)")
    s = limit_sentence(ap, 5.8, 25.3, {"pnp": 10, "detector": 12, "failed": {"not_converged": 10, "few_points": 2}})
    assert "12 of 22 detections (55 %) were not solved and kept the detector's box (not converged 10, few points 2)" in s
    assert limit_sentence(ap, 5.8, 25.3, None, {"limit": "As the analysis says."}) == "As the analysis says."
    assert limit_sentence({}, None, None, None).startswith("Not enough figures")
    # the oracle swaps (stage 4's error analysis) name the pose component that limits most
    s = limit_sentence(ap, None, None, None, swaps={"depth": 14.0, "yaw": 11.0, "score": 10.5})
    assert s == "The depth error limits it most: with the true depth swapped in, NeurOCS reaches 14.00 instead of " \
                "10.50 (true yaw: 11.00, true score: 10.50); and exact NOCS gives 34.10 against 10.50 with the " \
                "student's NOCS, so the NOCS quality is the limit (no exact NOCS here to say whether labels or student)."
    # against the variant each truth is swapped into: ranked by lift, not by AP
    s = limit_sentence(ap, None, None, None, swaps={"depth": (50.3, "pnp", 8.8), "yaw": (8.9, "pnp", 8.8),
                                                    "score": (37.5, "pnp_fusion", 19.5)})
    assert s.startswith("The depth error limits it most: the true depth lifts `pnp` from 8.80 to 50.30 (5.72×) "
                        "(true yaw on `pnp`: 8.80 → 8.90, true score on `pnp_fusion`: 19.50 → 37.50)")
    s = limit_sentence(ap, None, None, None, swaps={"depth": 10.0, "yaw": 9.0})
    assert s.startswith("No single swapped-in true value (depth: 10.00, yaw: 9.00) lifts NeurOCS above 10.50")


def test_config_differences_against_the_defaults(tmp_path):
    cfg = load_config(None, ["stage3.epochs=3", "run.name=x"])
    d = {k: (a, b) for k, a, b in config_differences(cfg)}
    assert d == {"stage3.epochs": (24, 3), "run.name": ("synthetic", "x")}


# ------------------------------------------------------------------------------------------ pictures, logs

def test_titled_grid_puts_each_title_above_its_column():
    a = np.full((30, 40, 3), 255, np.uint8)
    img = viz.titled_grid([[a, a, a]], ["one", "", "three"], pad=2, title_height=18, background=(255, 255, 255))
    assert img.shape == (18 + 30 + 2 * 2, 3 * 40 + 4 * 2, 3)
    strip = img[:18].min(-1) < 128                 # dark title pixels
    cols = [strip[:, 2 + c * 42: 2 + c * 42 + 40].any() for c in range(3)]
    assert cols == [True, False, True]
    with pytest.raises(ValueError, match="4 column titles for 3 columns"):
        viz.titled_grid([[a, a, a]], ["a", "b", "c", "d"])


def test_line_progress_writes_one_line_every_n_seconds_and_a_final_line():
    now = [0.0]
    out = io.StringIO()
    p = LineProgress(total=100, desc="stage3 train", unit="step", every_s=10.0, file=out, clock=lambda: now[0])
    for _ in range(100):
        now[0] += 0.5                              # 0.5 s per step: 50 s in all
        p.update(1)
        p.set_postfix(loss="0.1234")
    p.close()
    p.close()                                      # closing twice writes nothing more
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 5 + 1, lines              # at 10, 20, 30, 40, 50 s, then the final line
    assert lines[0] == "stage3 train: 20/100 step (20%), 2 step/s, elapsed 10s, left 40s, loss=0.1234"
    assert lines[-1] == "stage3 train: 100/100 step (100%) in 50s, 2 step/s, loss=0.1234"


def test_progress_bar_is_lines_off_a_terminal_and_tqdm_on_one(monkeypatch):
    monkeypatch.delenv("NEUROCS_PROGRESS", raising=False)
    out = io.StringIO()
    items = list(progress_bar(range(7), desc="frames", file=out))
    assert items == list(range(7)) and out.getvalue().startswith("frames: 7/7 it (100%) in ")
    assert out.getvalue().count("\n") == 1 and "\r" not in out.getvalue()

    class Tty(io.StringIO):
        def isatty(self):
            return True
    from tqdm import tqdm
    bar = progress_bar(total=3, file=Tty())
    assert isinstance(bar, tqdm)
    bar.close()
    quiet = io.StringIO()
    assert list(progress_bar(range(3), file=quiet, disable=True)) == [0, 1, 2] and quiet.getvalue() == ""
    monkeypatch.setenv("NEUROCS_PROGRESS", "lines")
    assert isinstance(progress_bar(total=3, file=Tty()), LineProgress)


def test_no_stage_uses_tqdm_directly():
    """Every progress bar goes through neurocs.utils.progress (lines in logs, not carriage-return frames)."""
    offenders = []
    for pkg in ("neurocs", "stage1_shape", "stage2_labels", "stage3_student", "stage4_localize"):
        for f in (REPO / pkg).rglob("*.py"):
            if f.name == "progress.py" and f.parent.name == "utils":
                continue
            for i, line in enumerate(f.read_text().splitlines(), 1):
                if re.match(r"\s*(from tqdm import|import tqdm)", line):
                    offenders.append(f"{f.relative_to(REPO)}:{i}")
    assert not offenders, offenders


def test_board_round_trip_and_purge_after_resume(tmp_path):
    ea_mod = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    from neurocs.train.tb import open_board
    b = open_board(tmp_path)
    for s in (10, 20, 30):                          # the killed run logged up to step 30 ...
        b(s, {"loss": 1.0 / s, "eval": {"iou": 0.5}, "variant": "M", "bad": float("nan"), "step": s})
    b.close()
    # a resumed run is another process; in this one, the second event file must not share the first's second:
    # TensorBoard orders the files of one second and pid by name, and "...<pid>.10" sorts before "...<pid>.9"
    # once the process has opened ten writers (as the full suite does)
    time.sleep(1.05 - time.time() % 1.0)
    b = open_board(tmp_path)                       # ... the resumed one restarts after its checkpoint at 10
    b(20, {"loss": 0.7})
    b.image("panel", np.zeros((8, 9, 3), np.uint8), 20)
    b.close()
    ea = ea_mod.EventAccumulator(str(tmp_path))
    ea.Reload()
    assert [(e.step, round(e.value, 6)) for e in ea.Scalars("loss")] == [(10, 0.1), (20, 0.7)]
    assert set(ea.Tags()["scalars"]) == {"loss", "eval/iou"} and ea.Tags()["images"] == ["panel"]
    off = open_board(tmp_path / "off", enabled=False)
    assert off(5, {"loss": 1.0}) is None and not (tmp_path / "off").exists()


def test_headline_names_the_primary_and_puts_the_others_beside_it():
    def v(ap):
        return {"ap40": {"3d": {"moderate": ap}}, "counts": {"pnp": 9, "detector": 1, "failed": {}}}
    variants = {"base": v(16.0), "pnp": v(8.0), "pnp_fusion": v(12.0), "pnp_fusion_ivw": v(24.0),
                "base_student_score": v(18.0)}
    lines, fig = headline(variants, "pnp_fusion_ivw", 5.8, 15.8)
    assert lines[0].startswith("**NeurOCS (`pnp_fusion_ivw`) beats its base detector: 24.00 vs 16.00")
    beside = next(l for l in lines if l.startswith("Beside it:"))
    assert "(`pnp`) 8.00 (0.50×)" in beside and "(`pnp_fusion`) 12.00 (0.75×)" in beside
    assert "(`base_student_score`) 18.00 (1.12×)" in beside and "pnp_fusion_ivw" not in beside
    assert fig["beside"] == {"pnp": 8.0, "pnp_fusion": 12.0, "base_student_score": 18.0}
    # the primary itself is never listed beside itself
    assert "beside" not in headline({"base": v(16.0), "pnp": v(8.0)}, "pnp", None, None)[1]


def test_stage4_breakdown_table_rows_join_pose_errors_and_student_nocs():
    from stage4_localize.report import _breakdown_tables
    an = {"val": {"variants": {"pnp": {"by_distance": {"0-20m": {"n": 3, "abs_depth_rel_median": 0.05,
                                                                   "abs_lateral_m_median": 0.2, "yaw_err_deg_median": 4.0,
                                                                   "flip_rate": 0.0, "iou3d_ge_0.7": 1 / 3}},
                                        "by_truncation": {">0.3": {"n": 0}}}},
                  "student_nocs": {"by_distance": {"0-20m": {"err_cm_median_of_instances": 12.34, "mask_recall": 0.9}}}},
          "note": "not a split"}
    lines = _breakdown_tables(an)
    assert "| distance | 0-20m | 3 | 5.0% | 0.20 | 4.0 | 0% | 33% | 12.3 | 0.90 |" in lines
    assert "| truncation | >0.3 | 0 | – | – | – | – | – | – | – |" in lines
    assert _breakdown_tables({"val": {"variants": {}}}) == []
