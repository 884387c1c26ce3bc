"""docs/RESULTS.md is written from the runs' summary.json: per world, every variant per seed, the mean +- sd,
the ratio to that world's detector and the counts (hand-computed on two fabricated runs)."""
from __future__ import annotations

import json

import pytest

from neurocs.reports.results import README_BEGIN, README_END, headline_block, load_runs, results_markdown, write_results


def _summary(path, run_seed, synth_seed, base, ivw):
    v = {"base": {"ap40": {"3d": {"moderate": base}}, "counts": {"pnp": 0, "detector": 10}},
         "pnp_fusion_ivw": {"ap40": {"3d": {"moderate": ivw}}, "counts": {"pnp": 8, "detector": 2}}}
    path.mkdir(parents=True)
    halves = {"0": {"3d_moderate": ivw - 1}, "1": {"3d_moderate": ivw + 1}}
    (path / "summary.json").write_text(json.dumps({
        "eval": {"val": {"pnp_fusion_ivw": {"halves": halves}, "base": {"halves": halves}}},
        "config": {"run": {"seed": run_seed}, "dataset": {"kind": "synthetic"}, "synth": {"seed": synth_seed, "frames": 200}},
        "variants": {"val": v}, "headline": {"split": "val", "student_cm": 10.0 + run_seed, "label_cm": 5.5}}))
    return path


def test_results_table_per_world(tmp_path):
    a = _summary(tmp_path / "a", 0, 0, 10.0, 20.0)
    b = _summary(tmp_path / "b", 1, 0, 10.0, 24.0)
    c = _summary(tmp_path / "c", 0, 1, 8.0, 12.0)
    md = results_markdown(load_runs([a, b, c]))
    assert md.count("## synthetic world") == 2
    # world 0: ivw 20 / 24, mean 22 +- 2.83 (sample sd), 2.20x the detector's 10
    assert "| `pnp_fusion_ivw` | 20.00 / 24.00 | 22.00 ± 2.83 | 2.20× | 8 / 2 |" in md
    assert "| `base` | 10.00 / 10.00 | 10.00 ± 0.00 | 1.00× | 0 / 10 |" in md
    assert "| `pnp_fusion_ivw` | 12.00 | 12.00 ± – | 1.50× | 8 / 2 |" in md     # one seed: no sd
    assert "10.0 / 11.0 cm" in md and str(a / "summary.json") in md
    assert "| `pnp_fusion_ivw` | 19.00 / 21.00 | 23.00 / 25.00 |" in md          # each cross-fitted half apart
    out = write_results([a], tmp_path / "docs" / "RESULTS.md")
    assert out.read_text().startswith("# Results")
    with pytest.raises(FileNotFoundError, match="no summary.json"):
        load_runs([tmp_path])


def test_readme_headline_block_is_replaced_from_the_runs(tmp_path):
    a = _summary(tmp_path / "a", 0, 0, 10.0, 20.0)
    b = _summary(tmp_path / "b", 1, 0, 10.0, 24.0)
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{README_BEGIN}\nold figures\n{README_END}\nrest\n")
    write_results([a, b], tmp_path / "R.md", readme=readme)
    text = readme.read_text()
    assert text.startswith("intro\n") and text.endswith("rest\n") and "old figures" not in text
    assert "| `pnp_fusion_ivw`: PnP + calibrated per-parameter fusion (published) | 22.00 ± 2.83 (2.20×) |" in text
    assert headline_block(load_runs([a, b])) in text
    readme.write_text("no markers\n")
    with pytest.raises(ValueError, match="no .*block to replace"):
        write_results([a], tmp_path / "R.md", readme=readme)



def test_student_bench_table_one_row_per_candidate():
    from neurocs.reports.results import results_markdown
    bench = {"run": "w0_s0", "budget_s": 287.0,
             "environment": {"cpu": "Test CPU", "threads": 2, "matmul_gflops": 201.4, "alone": False, "shared": "helpers"},
             "candidates": [{"name": "w32", "overrides": ["stage3.backbone_width=32"], "gflop_per_crop": 0.851,
                             "crops_per_s_train": 66.04, "steps": 690, "train_seconds": 335.2, "nocs_err_cm_median": 16.549,
                             "nocs_err_cm_p90": 84.66, "mask_iou": 0.7812, "few_points_frac": 0.0128, "score_spearman": None}]}
    md = results_markdown([], [("runs/bench/student_r1.json", bench)])
    assert "## The student's learning per CPU-second (levers): `student_r1.json`" in md
    assert "| w32 | `stage3.backbone_width=32` | 0.85 | 66.0 | 690 | 335 | 16.55 | 84.7 | 0.781 | 1.3 % | – |" in md
    assert "201 GFLOP/s (shared: helpers)" in md


def test_ablation_rows_are_tabled_from_the_ablate_json(tmp_path):
    from neurocs.run.ablate import write_results as write_ablation
    from neurocs.reports.results import write_results as write_doc
    row = lambda fus, **k: {"title": "t", "pnp": 5.0, "pnp_fusion": fus, "base": 16.0, "oracle_pnp_fusion": 40.0,  # noqa: E731
                            "seed": 0, "labels_cm": 5.8, "labels_coverage": 0.98, "student_cm": 15.0, **k}
    res = {"M": row(12.0), "noKL": row(7.0, title="without the KL term"),
           "M@seed1": row(14.0, seed=1, replicate_of="M"), "M@seed2": row(10.0, seed=2, replicate_of="M")}
    write_ablation(res, tmp_path / "abl")
    out = write_doc([], tmp_path / "R.md", ablation_files=[tmp_path / "abl.json"])
    md = out.read_text()
    assert "## The paper's ablation rows: `abl.json`" in md and "run seeds 0, 1, 2" in md
    assert "Row M's run is not recorded in the file." in md
    # M's mean over 3 seeds is 12.00, sd 2.00: noKL's 7.00 is below it by more than 2 sd
    assert "| noKL | without the KL term | 5.8 (98 %) | 15.0 | 5.00 | 7.00 |" in md
    assert "(7.00 vs 12.00, M's mean over 3 seeds); beyond noise (|Δ| 5.00 ≥ 2 sd 4.00)" in md
    (tmp_path / "other.json").write_text('{"candidates": []}')
    with pytest.raises(ValueError, match="other.json: not an ablation table"):
        write_doc([], tmp_path / "R2.md", ablation_files=[tmp_path / "other.json"])


def test_candidate_run_is_tabled_beside_its_world_and_not_in_its_seed_statistics(tmp_path):
    a = _summary(tmp_path / "a", 0, 0, 10.0, 20.0)
    b = _summary(tmp_path / "b", 1, 0, 10.0, 24.0)
    c = _summary(tmp_path / "c", 0, 0, 10.0, 30.0)
    s = json.loads((c / "summary.json").read_text())
    s["config"]["stage3"] = {"mask_target": "amodal", "score_every": 1}   # a field the older runs lack, at its default
    s["config"]["run"].update(name="c", progress=True)
    (c / "summary.json").write_text(json.dumps(s))
    md = write_results([a, b], tmp_path / "R.md", candidate_dirs=[c]).read_text()
    assert "| `pnp_fusion_ivw` | 20.00 / 24.00 | 22.00 ± 2.83 |" in md          # the world's seeds: a and b only
    row = next(line for line in md.splitlines() if line.startswith(f"| `{c / 'summary.json'}`"))
    # its setting against seed 0's run, ivw 30 against the seeds' 22.00 ± 2.83 and seed 0's own 20.00
    assert "| `stage3.mask_target=amodal` | 0 |" in row and "| 30.00 vs 22.00 ± 2.83 [20.00] |" in row
    assert row.endswith("| 10.0 (10.5) |")                                   # student cm (the seeds' mean)


def test_ablation_row_m_is_named_by_its_stage4_key(tmp_path):
    from neurocs.reports.results import ablation_base
    a = _summary(tmp_path / "a", 0, 0, 10.0, 20.0)
    c = _summary(tmp_path / "c", 0, 0, 10.0, 30.0)
    for p, key, extra in ((a, "k_pub", {}), (c, "k_cand", {"stage3": {"enlarge": 1.0}})):
        s = json.loads((p / "summary.json").read_text())
        s["stages"] = {"stage4_localize": {"key": key}}
        s["config"].update(extra)
        (p / "summary.json").write_text(json.dumps(s))
    runs, cands = load_runs([a]), load_runs([c])
    s = json.loads((a / "summary.json").read_text())
    s["config"]["stage3"] = {"enlarge": 2.0}
    (a / "summary.json").write_text(json.dumps(s))
    runs = load_runs([a])
    assert ablation_base({"M": {"stage4_key": "k_pub"}}, runs, cands) == f"Row M is the published run `{a / 'summary.json'}`."
    txt = ablation_base({"M": {"stage4_key": "k_cand"}}, runs, cands)
    assert txt.startswith(f"Row M is the candidate run `{c / 'summary.json'}`, **not** the published setting")
    assert "`stage3.enlarge=1.0`" in txt
    assert "none of the runs" in ablation_base({"M": {"stage4_key": "zzz"}}, runs, cands)
