"""The 'w/o NeRF' label sources of stage 2 and the ablation table logic."""
import numpy as np
import pytest

from neurocs.run import ablate as A
from neurocs.data.dataset import InstanceView
from stage2_labels.render_labels import raw_label_maps


def _view(window=(10, 20, 18, 28)):
    h, w = window[3] - window[1], window[2] - window[0]
    depth_nocs = np.zeros((h, w, 3), np.float32)
    depth_valid = np.zeros((h, w), bool)
    depth_nocs[2:6, 2:6] = [0.1, -0.2, 0.3]
    depth_valid[2:6, 2:6] = True
    z = np.zeros(3)
    return InstanceView(
        frame_id="000000", row=0, dims=np.ones(3), loc=z, ry=0.0, center=z, bbox=np.zeros(4), truncated=0.0,
        occluded=0, difficulty=0, window=window, P2=np.zeros((3, 4)), image=np.zeros((h, w, 3), np.uint8),
        visible=depth_valid.copy(), occupancy=depth_valid.astype(np.int8), depth_nocs=depth_nocs,
        depth_valid=depth_valid,
        # two Lidar points: image (11, 21) -> window pixel (1, 1) -> map pixel (2, 2) at S = 16 (scale 2);
        # (17.6, 27.6) -> window (7.6, 7.6) -> map pixel floor((7.6 + 0.5) * 2) = 16 -> outside
        lidar_nocs=np.array([[0.2, 0.1, -0.1], [0.0, 0.0, 0.0]], np.float32),
        lidar_uv=np.array([[11.0, 21.0], [17.6, 27.6]], np.float32), exact_nocs=None, exact_mask=None)


def test_lidar_labels_are_sparse_and_placed_at_the_projection():
    m = raw_label_maps([_view()], 16, "lidar")
    assert m.occupancy.sum() == 1 and m.occupancy[0, 3, 3] == 1.0   # (1 + 0.5) * 2 = 3
    assert np.allclose(m.nocs[0, 3, 3], [0.2, 0.1, -0.1]) and np.abs(m.nocs).sum() == pytest.approx(0.4)


def test_completion_labels_resampled_on_the_valid_region():
    m = raw_label_maps([_view()], 16, "completion")        # 8x8 window -> 16x16 map, valid block 2..5 -> 4..11
    assert m.occupancy[0, 5:11, 5:11].all() and m.occupancy[0, :3].sum() == 0
    assert np.allclose(m.nocs[0, 7, 7], [0.1, -0.2, 0.3], atol=1e-5)
    with pytest.raises(ValueError, match="unknown label source"):
        raw_label_maps([_view()], 16, "radar")


def test_ablation_verdicts():
    res = {"M": {"title": "m", "pnp": 10.0, "pnp_fusion": 12.0, "base": 5.0, "oracle_pnp_fusion": 30.0},
           "noKL": {"title": "k", "pnp": 9.0, "pnp_fusion": 13.0, "base": 5.0, "oracle_pnp_fusion": 30.0},
           "ML": {"title": "l", "pnp": 11.0, "pnp_fusion": 12.5, "base": 5.0, "oracle_pnp_fusion": 30.0}}
    v = A.verdicts(res)
    assert v["M"] == "reference row"
    assert "does NOT hold" in v["noKL"] and "(13.00 vs 12.00, M)" in v["noKL"]   # paper: no KL is worse
    assert "holds" in v["ML"] and "NOT" not in v["ML"]
    md = A.format_markdown(res)
    assert "| noKL | k | – | – | 9.00 | 13.00 |" in md and "Base detector: 5.00" in md
    res["noKL"].update(labels_cm=6.25, labels_coverage=0.981, student_cm=24.04)
    assert "| noKL | k | 6.2 (98 %) | 24.0 | 9.00 | 13.00 | – | – |" in A.format_markdown(res)
    res["noKL"].update(pnp_counts={"pnp": 400, "detector": 54}, hybrid_iou=14.5,
                       hybrid_counts={"pnp": 200, "detector": 254})
    assert "| 9.00 | 13.00 | – | – | 400 / 54 | 14.50 (200 / 254) |" in A.format_markdown(res)
    res["noKL"].update(pnp_fusion_ivw=17.25, base_student_score=15.5)
    assert "| 9.00 | 13.00 | 17.25 | 15.50 | 400 / 54 |" in A.format_markdown(res)
    with pytest.raises(ValueError, match="unknown ablation rows"):
        A.run_ablation(None, [], ["nope"])


def test_ablation_seed_replicates_set_the_reference_and_the_noise():
    row = lambda pf, **kw: {"title": "t", "pnp": pf - 2, "pnp_fusion": pf, "base": 5.0,  # noqa: E731
                            "oracle_pnp_fusion": 30.0, **kw}
    # M over 3 seeds: 10, 11, 12 -> mean 11, sample sd 1 -> noise band 2 sd = 2
    res = {"M": row(10.0), "noKL": row(9.5), "B0": row(7.0), "ML": row(10.5),
           "M@seed1": row(11.0, replicate_of="M"), "M@seed2": row(12.0, replicate_of="M")}
    st = A.reference_stats(res)
    assert st["mean"] == pytest.approx(11.0) and st["sd"] == pytest.approx(1.0) and st["n"] == 3
    assert (st["min"], st["max"]) == (10.0, 12.0)
    v = A.verdicts(res)
    assert v["M@seed1"] == "seed replicate of M"
    assert v["noKL"] == ("paper: worse than M → holds (9.50 vs 11.00, M's mean over 3 seeds); "
                         "within noise (|Δ| 1.50 < 2 sd 2.00)")
    assert "→ holds (7.00 vs 11.00" in v["B0"] and "beyond noise (|Δ| 4.00 ≥ 2 sd 2.00)" in v["B0"]
    assert "does NOT hold (10.50 vs 11.00" in v["ML"] and "within noise" in v["ML"]
    md = A.format_markdown(res)
    assert "Row M over 3 seeds: PnP + fusion 11.00 ± 1.00 (min 10.00, max 12.00), PnP only 9.00 ± 1.00" in md
    for n, (lab, stu) in {"M": (5.0, 20.0), "M@seed1": (6.0, 22.0), "M@seed2": (7.0, 24.0)}.items():
        res[n].update(labels_cm=lab, labels_coverage=0.98, student_cm=stu)
    md = A.format_markdown(res)
    assert "PnP only 9.00 ± 1.00, labels 6.0 ± 1.0 cm (5.0–7.0), student 22.0 ± 2.0 cm (20.0–24.0) (mean" in md
    # without replicates: compared with M itself, no noise wording, and the table says so
    assert A.reference_stats({"M": row(10.0)}) is None
    v1 = A.verdicts({"M": row(10.0), "noKL": row(9.9)})["noKL"]
    assert v1 == "paper: worse than M → holds (9.90 vs 10.00, M)"
    assert "--ref-seeds" in A.format_markdown({"M": row(10.0)})


def test_run_ablation_reports_after_every_row_and_runs_the_seed_replicates(tmp_path, monkeypatch):
    """run_pipeline stubbed: each call gets the config it was given and returns records whose stage-4
    eval.json / stage-2 / stage-3 metrics encode that config, so the rows' figures can be checked."""
    import json

    import neurocs.run.pipeline as P
    from neurocs.run.pipeline import StageRunRecord
    calls = []

    def fake_run(cfg, selection):
        calls.append((cfg.run.seed, cfg.stage1.kl, selection))
        d = tmp_path / f"s4_{len(calls)}"
        d.mkdir()
        ap = 10.0 + cfg.run.seed + (0.0 if cfg.stage1.kl else -3.0)
        ev = {v: {"AP40": {"3d": {"moderate": ap + k}}} for k, v in
              enumerate(["pnp", "pnp_fusion", "base", "oracle_pnp_fusion"])}
        (d / "eval.json").write_text(json.dumps({cfg.stage4.splits[0]: ev}))
        lab = {"splits": {"train": {"quality_all": {"rendered": {"median_cm": 5.0 + cfg.run.seed,
                                                                 "coverage": 0.9}}}}}
        return [StageRunRecord("stage2_labels", "k2", False, metrics=lab),
                StageRunRecord("stage3_student", "k3", False, metrics={"exact_nocs_err_cm_median": 20.0}),
                StageRunRecord("stage4_localize", f"k4_{len(calls)}", True, path=d)]

    monkeypatch.setattr(P, "run_pipeline", fake_run)
    seen = []
    res = A.run_ablation(None, [], ["M", "noKL"], log=lambda s: None, on_row=lambda r: seen.append(list(r)),
                         ref_seeds=[3, 5])
    assert calls == [(0, True, "all"), (0, False, "all"), (3, True, "all"), (5, True, "all")]
    assert seen == [["M"], ["M", "noKL"], ["M", "noKL", "M@seed3"], ["M", "noKL", "M@seed3", "M@seed5"]]
    assert (res["M"]["pnp"], res["M"]["pnp_fusion"], res["noKL"]["pnp_fusion"]) == (10.0, 11.0, 8.0)
    assert res["M@seed5"]["pnp_fusion"] == 16.0 and res["M@seed5"]["replicate_of"] == "M"
    assert res["M@seed5"]["overrides"] == ["run.seed=5"] and "replicate_of" not in res["M"]
    assert res["M@seed3"]["labels_cm"] == 8.0 and res["M"]["student_cm"] == 20.0
    assert res["noKL"]["stage4_key"] == "k4_2"


def test_scope_row_compares_the_other_scope_with_the_configured_one():
    # a config that crops tightly (the paper's, enlarge 1) is ablated with the wider crop, one that crops
    # wider (the synthetic default) with the paper's tight crop, whose claim is then "at least as good as"
    from neurocs.run.config import load_config
    scene = next(r for r in A.ROWS if r.name == "scene")
    tight_cfg, wide_cfg = load_config(None, ["stage3.enlarge=1.0"]), load_config(None, ["stage3.enlarge=2.0"])
    assert A.resolve_row(scene, tight_cfg) is scene and scene.overrides == ("stage3.enlarge=2.0",)
    r = A.resolve_row(scene, wide_cfg)
    assert r.overrides == ("stage3.enlarge=1.0",) and r.claim == "at least as good as"
    assert A.resolve_row(A.ROWS[1], wide_cfg) is A.ROWS[1]
    row = lambda pf, **kw: {"title": "t", "pnp": 1.0, "pnp_fusion": pf, "base": 5.0, "oracle_pnp_fusion": 30.0, **kw}  # noqa: E731
    v = A.verdicts({"M": row(20.0), "scene": row(15.0, claim=r.claim)})
    assert v["scene"] == "paper: at least as good as M → does NOT hold (15.00 vs 20.00, M)"
    assert "worse than M → holds" in A.verdicts({"M": row(20.0), "scene": row(15.0, claim=scene.claim)})["scene"]
