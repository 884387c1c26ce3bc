"""End to end on the tiny config: `neurocs-pipeline run --stages all`, the cache, the report, faults
(SIGKILL during each of the four stages, then re-run), and — marked `quality` — defensible quality floors."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from neurocs.run.cli import main

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "tiny.yaml"
CLI = [sys.executable, "-m", "neurocs.run.cli"]


def _args(tmp: Path, runs: str = "runs") -> list[str]:
    return ["--config", str(TINY), "--set", f"run.runs_dir={tmp / runs}", "--set", f"dataset.root={tmp / 'data'}",
            "--set", "run.progress=false"]


# tiny_run (tests/conftest.py): the tiny config run once per session, shared with tests/test_report.py


def _artifact(tmp: Path, stage: str, runs: str = "runs", sets: tuple[str, ...] = ()) -> Path:
    """The published artifact of the tiny config's own key (other tests add artifacts of other keys), or of
    the tiny config with the overrides ``sets``."""
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import pipeline_status
    cfg = load_config(TINY, [f"run.runs_dir={tmp / runs}", f"dataset.root={tmp / 'data'}", "run.progress=false",
                             *sets])
    key = {s.name: s.key for s in pipeline_status(cfg)}[stage]
    path = tmp / runs / "tiny" / stage / key
    assert (path / "manifest.json").exists(), f"{stage} {key} is not published"
    return path


def test_run_all_writes_every_artifact_and_the_report(tiny_run):
    tmp, out = tiny_run
    for stage, files in {"stage1_shape": ["model.pt", "config.yaml"], "stage2_labels": ["labels_train.h5", "quality.json"],
                         "stage3_student": ["model.pt", "metrics.jsonl"],
                         "stage4_localize": ["eval.json", "results/val/data"]}.items():
        a = _artifact(tmp, stage)
        for f in files:
            assert (a / f).exists(), f"{stage}: {f} missing"
    report = (tmp / "runs" / "tiny" / "report.md").read_text()
    assert "Car AP40" in report and "base detector" in report and "`oracle_pnp`" in report and "PnP box" in report
    assert "label quality" in report and "| stage |" in report
    assert "summary:" in out


def test_second_run_is_all_fresh_and_status_says_so(tiny_run):
    tmp, _ = tiny_run
    t0 = time.time()
    r = CliRunner().invoke(main, _args(tmp) + ["run", "--stages", "all"], catch_exceptions=False)
    assert r.exit_code == 0 and r.output.count("fresh (skipped)") == 4, r.output
    assert time.time() - t0 < 60
    st = CliRunner().invoke(main, _args(tmp) + ["status"], catch_exceptions=False)
    assert st.output.count(" fresh ") == 4, st.output


def test_changing_stage3_reruns_3_and_marks_4_stale(tiny_run):
    tmp, _ = tiny_run
    r = CliRunner().invoke(main, _args(tmp) + ["--set", "stage3.epochs=1", "run", "--stages", "3"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    st = CliRunner().invoke(main, _args(tmp) + ["--set", "stage3.epochs=1", "status"], catch_exceptions=False).output
    lines = {l.split()[0]: l for l in st.splitlines()[1:]}
    assert " fresh " in lines["stage1_shape"] and " fresh " in lines["stage2_labels"]
    assert " fresh " in lines["stage3_student"] and " stale " in lines["stage4_localize"]
    # asking for stage 4 alone with its input missing names the stage to run
    r = CliRunner().invoke(main, _args(tmp) + ["--set", "stage3.epochs=5", "run", "--stages", "4"])
    assert r.exit_code != 0 and "--stages 3" in r.output


def _kill_when(cmd: list[str], ready, timeout: float = 300.0) -> None:
    """Start cmd, SIGKILL it as soon as ready() is true."""
    p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    t0 = time.time()
    try:
        while not ready():
            if p.poll() is not None:
                pytest.fail(f"the run ended (rc {p.returncode}) before it could be killed")
            if time.time() - t0 > timeout:
                pytest.fail("timed out waiting for the kill point")
            time.sleep(0.01)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()


def test_sigkill_during_stages_1_and_2_then_rerun_equals_uninterrupted(tiny_run):
    tmp, _ = tiny_run
    runs = "killed"
    stage_dir = tmp / runs / "tiny"
    # stage 1: kill after the first resumable checkpoint (step 20 of 60) was written
    _kill_when(CLI + _args(tmp, runs) + ["run", "--stages", "1"],
               lambda: any(stage_dir.glob("stage1_shape/.*.partial/checkpoint.pt")))
    assert not any((p / "manifest.json").exists() for p in (stage_dir / "stage1_shape").iterdir())
    st = CliRunner().invoke(main, _args(tmp, runs) + ["status"]).output
    assert "partial" in st
    # stage 2 cannot run on the half-done stage 1
    r = CliRunner().invoke(main, _args(tmp, runs) + ["run", "--stages", "2"])
    assert r.exit_code != 0 and "--stages 1" in r.output
    r = CliRunner().invoke(main, _args(tmp, runs) + ["run", "--stages", "1"], catch_exceptions=False)
    assert r.exit_code == 0
    m1 = json.loads((_artifact(tmp, "stage1_shape", runs) / "manifest.json").read_text())
    assert m1["metrics"]["resumed_from_step"] is not None
    a = torch.load(_artifact(tmp, "stage1_shape", runs) / "model.pt", weights_only=True)["state_dict"]
    b = torch.load(_artifact(tmp, "stage1_shape") / "model.pt", weights_only=True)["state_dict"]
    assert a.keys() == b.keys()
    worst = max(float((a[k].double() - b[k].double()).abs().max()) for k in a)
    assert worst == 0.0, f"resumed stage-1 model differs from the uninterrupted one by {worst}"

    # stage 2: kill once a partial label file has rendered instances, or the train file is complete and the
    # val file under way (either is a kill mid-stage; the stage renders fast, so the window is wide only
    # with both: a kill point of one flushed batch alone raced the end of the run)
    def s2_ready():
        for d in stage_dir.glob("stage2_labels/.*.partial"):
            if (d / "labels_train.h5").exists():
                return True
            for p in d.glob("labels_*.h5.partial"):
                try:
                    with h5py.File(p, "r", locking=False) as f:
                        if f["done"][...].sum() >= 1:
                            return True
                except (OSError, KeyError):
                    pass
        return False
    _kill_when(CLI + _args(tmp, runs) + ["run", "--stages", "2"], s2_ready)
    r = CliRunner().invoke(main, _args(tmp, runs) + ["run", "--stages", "2"], catch_exceptions=False)
    assert r.exit_code == 0
    with h5py.File(_artifact(tmp, "stage2_labels", runs) / "labels_train.h5") as fa, \
            h5py.File(_artifact(tmp, "stage2_labels") / "labels_train.h5") as fb:
        for k in ("nocs", "occupancy", "mask", "rgb", "window", "box"):
            assert np.array_equal(fa[k][...], fb[k][...]), f"labels_train.h5/{k} differs after kill + re-run"


def test_sigkill_during_stages_3_and_4_then_rerun_equals_uninterrupted(tiny_run):
    """Stages 3 and 4 killed mid-run: nothing is published, the re-run (stage 3 resuming from its epoch
    checkpoint) gives the uninterrupted run's model bit for bit and the same result files and AP."""
    import shutil
    tmp, _ = tiny_run
    runs = "killed34"
    stage_dir = tmp / runs / "tiny"
    for stage in ("stage1_shape", "stage2_labels"):      # the same keys: reuse the uninterrupted artifacts
        src = _artifact(tmp, stage)
        shutil.copytree(src, stage_dir / stage / src.name)
    # stage 3: kill once an epoch checkpoint exists (epoch >= 1 of 40)
    _kill_when(CLI + _args(tmp, runs) + ["run", "--stages", "3"],
               lambda: any(stage_dir.glob("stage3_student/.*.partial/checkpoint.pt")))
    assert not any((p / "manifest.json").exists() for p in (stage_dir / "stage3_student").iterdir())
    r = CliRunner().invoke(main, _args(tmp, runs) + ["run", "--stages", "4"])
    assert r.exit_code != 0 and "--stages 3" in r.output
    r = CliRunner().invoke(main, _args(tmp, runs) + ["run", "--stages", "3"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    m3 = json.loads((_artifact(tmp, "stage3_student", runs) / "manifest.json").read_text())["metrics"]
    assert m3["resumed_from_epoch"] is not None and m3["resumed_from_epoch"] >= 1
    a = torch.load(_artifact(tmp, "stage3_student", runs) / "model.pt", weights_only=True)["state_dict"]
    b = torch.load(_artifact(tmp, "stage3_student") / "model.pt", weights_only=True)["state_dict"]
    assert a.keys() == b.keys()
    worst = max(float((a[k].double() - b[k].double()).abs().max()) for k in a)
    assert worst == 0.0, f"resumed student differs from the uninterrupted one by {worst}"
    # stage 4: kill once it is writing result files (after correspondences, solving and scoring: the
    # first variant's files exist), before its evaluation is written
    _kill_when(CLI + _args(tmp, runs) + ["run", "--stages", "4"],
               lambda: any(stage_dir.glob("stage4_localize/.*.partial/variants/*/*/data/*.txt")))
    part = next(stage_dir.glob("stage4_localize/.*.partial"))
    assert any(part.glob("variants/*/*/data/*.txt")) and not (part / "eval.json").exists()
    assert not any((p / "manifest.json").exists() for p in (stage_dir / "stage4_localize").iterdir())
    r = CliRunner().invoke(main, _args(tmp, runs) + ["run", "--stages", "4"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    a4, b4 = _artifact(tmp, "stage4_localize", runs), _artifact(tmp, "stage4_localize")
    files = sorted(str(p.relative_to(b4)) for p in (b4 / "results").rglob("*.txt"))
    assert files and files == sorted(str(p.relative_to(a4)) for p in (a4 / "results").rglob("*.txt"))
    for n in files + ["eval.json"]:
        assert (a4 / n).read_bytes() == (b4 / n).read_bytes(), f"{n} differs after kill + re-run"


def test_ablate_reuses_the_run_and_reads_each_rows_own_artifacts(tiny_run):
    """`ablate --rows M,noscore`: row M is the cached main run (its stage-4 key, its AP), the no-score row
    retrains stage 3 only; the JSON/markdown hold each row's AP as read from that row's eval.json."""
    tmp, _ = tiny_run
    out = tmp / "abl"
    bad = CliRunner().invoke(main, _args(tmp) + ["ablate", "--rows", "M", "--ref-seeds", "1,x", "--out", str(out)])
    assert bad.exit_code == 2 and "--ref-seeds" in bad.output and "'1,x'" in bad.output
    r = CliRunner().invoke(main, _args(tmp) + ["ablate", "--rows", "M,noscore", "--out", str(out)],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    res = json.loads(out.with_suffix(".json").read_text())
    assert list(res) == ["M", "noscore"]
    main4 = _artifact(tmp, "stage4_localize")
    assert res["M"]["stage4_key"] == main4.name
    ev = json.loads((main4 / "eval.json").read_text())["val"]
    assert res["M"]["pnp_fusion"] == ev["pnp_fusion"]["AP40"]["3d"]["moderate"]
    assert res["M"]["base"] == ev["base"]["AP40"]["3d"]["moderate"]
    other = tmp / "runs" / "tiny" / "stage4_localize" / res["noscore"]["stage4_key"]
    assert other != main4 and (other / "manifest.json").exists()
    ev2 = json.loads((other / "eval.json").read_text())["val"]
    assert res["noscore"]["pnp"] == ev2["pnp"]["AP40"]["3d"]["moderate"]
    q = json.loads((_artifact(tmp, "stage2_labels") / "quality.json").read_text())["train"]["buckets"]["all"]
    assert res["M"]["labels_cm"] == pytest.approx(q["sources"]["rendered"]["median_cm"])
    assert res["noscore"]["labels_cm"] == res["M"]["labels_cm"]          # same stage 2, reused
    m3 = json.loads((_artifact(tmp, "stage3_student") / "manifest.json").read_text())["metrics"]
    assert res["M"]["student_cm"] == pytest.approx(m3["exact_nocs_err_cm_median"])
    md = out.with_suffix(".md").read_text()
    assert "| M | NeurOCS-M (masks) |" in md and "| noscore |" in md and "paper: worse than M" in md


# ------------------------------------------------------------------------------------------ quality floors
# Floors defended in README ("Quality floors") for the tiny config (configs/tiny.yaml: 8 frames, 60 stage-1
# steps, 40 student epochs), one test per stage; each was shown to fail for a broken or untrained stage
# (README says how). Measured on the tiny run, 2-core Xeon: stage 1 val NOCS 22.6 cm, mask IoU 0.92; labels
# 23 cm, 99 %; student 89 cm vs 170 cm for the cube centre; oracle PnP + fusion 17.9 vs base 7.9; the
# student's PnP solves 21 / 22 detections (the 0-epoch student 3 / 22), its fused boxes' median depth error
# 15 % (0-epoch: 49 %) and yaw error 16 deg (0-epoch: 67 deg); pnp_fusion_ivw 7.1 vs base 7.9.

def _tiny_cfg(tmp: Path):
    from neurocs.run.config import load_config
    return load_config(TINY, [f"run.runs_dir={tmp / 'runs'}", f"dataset.root={tmp / 'data'}", "run.progress=false"])


def _world(tmp: Path) -> Path:
    from neurocs.run.pipeline import data_identity
    return tmp / "data" / data_identity(_tiny_cfg(tmp))


def _val(tmp: Path) -> dict:
    return json.loads((_artifact(tmp, "stage4_localize") / "eval.json").read_text())["val"]


@pytest.mark.quality
def test_floor_stage1_shape_model(tiny_run):
    """The shape model rendered at the val instances: median NOCS error < 30 cm (the cube centre: ~170 cm)
    and mean mask IoU > 0.8."""
    tmp, _ = tiny_run
    m1 = json.loads((_artifact(tmp, "stage1_shape") / "manifest.json").read_text())["metrics"]["eval_val"]
    print(f"\n[quality] stage 1 val: NOCS median {m1['nocs_median_cm']:.1f} cm, mask IoU {m1['mean_iou']:.3f}")
    assert m1["instances"] > 0 and m1["nocs_median_cm"] < 30.0 and m1["mean_iou"] > 0.8


@pytest.mark.quality
def test_floor_stage2_labels(tiny_run):
    """The rendered labels: median NOCS error < 30 cm with > 80 % of the mask labelled."""
    tmp, _ = tiny_run
    q = json.loads((_artifact(tmp, "stage2_labels") / "quality.json").read_text())
    rendered = q["train"]["buckets"]["all"]["sources"]["rendered"]
    print(f"\n[quality] stage-2 labels: median {rendered['median_cm']:.1f} cm, coverage {rendered['coverage']:.3f}")
    assert rendered["median_cm"] < 30.0 and rendered["coverage"] > 0.8


def _zero_nocs_cm(tmp: Path) -> float:
    """The median NOCS error (cm, exact NOCS, the tiny world's val cars) of predicting the cube centre o = 0."""
    from neurocs.data.dataset import KittiDataset
    cfg = _tiny_cfg(tmp)
    ds = KittiDataset(_world(tmp), "val", cfg.dataset, load_lidar=False, load_depth=False)
    zero = []
    for fid in ds.frame_ids:
        for v in ds.frame_instances(ds.frame(fid)):
            zero.append(np.linalg.norm(v.exact_nocs[v.exact_mask] * v.size_lhw, axis=-1) * 100)
    return float(np.median(np.concatenate(zero)))


@pytest.mark.quality
def test_floor_stage3_student(tiny_run):
    """The student's median NOCS error (exact NOCS, val) is below 85 % of that of predicting the cube centre
    (o = 0, measured here on the same val instances)."""
    tmp, _ = tiny_run
    m3 = json.loads((_artifact(tmp, "stage3_student") / "manifest.json").read_text())["metrics"]
    zero_cm = _zero_nocs_cm(tmp)
    print(f"\n[quality] student vs exact NOCS: median {m3['exact_nocs_err_cm_median']:.1f} cm; o = 0: {zero_cm:.1f} cm")
    assert m3["exact_nocs_err_cm_median"] < 0.85 * zero_cm


BINNED = ("stage3.nocs_bins=32", "stage3.mask_loss=bce", "stage3.w_mask=3")   # the default's (pipeline.yaml) head
MASK_IOU_FLOOR = 0.6   # binned tiny student 0.712; the same with lr 1e-9 (untrained) 0.358 (docs/TESTING.md)


@pytest.mark.quality
def test_floor_stage3_binned_student(tiny_run):
    """The binned NOCS head (pipeline.yaml's student head) trained on the tiny run's labels: the same floor
    as the regression head's, and a mask IoU floor (measured: 111 cm vs 170 for o = 0, mask IoU 0.712;
    untrained, lr 1e-9: 204 cm, 0.358)."""
    from click.testing import CliRunner
    from neurocs.run.cli import main
    tmp, _ = tiny_run
    sets = [a for kv in BINNED for a in ("--set", kv)]
    r = CliRunner().invoke(main, _args(tmp) + sets + ["run", "--stages", "3"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    m3 = json.loads((_artifact(tmp, "stage3_student", sets=BINNED) / "manifest.json").read_text())["metrics"]
    zero_cm = _zero_nocs_cm(tmp)
    print(f"\n[quality] binned student vs exact NOCS: median {m3['exact_nocs_err_cm_median']:.1f} cm "
          f"(o = 0: {zero_cm:.1f} cm), mask IoU {m3['exact_mask_iou']:.3f}")
    assert m3["exact_nocs_err_cm_median"] < 0.85 * zero_cm
    assert m3["exact_mask_iou"] > MASK_IOU_FLOOR


@pytest.mark.quality
def test_floor_stage4_oracle_pnp(tiny_run):
    """The PnP + fusion on the exact NOCS beats the base detector's 3D AP40 Moderate."""
    tmp, _ = tiny_run
    ev = _val(tmp)
    base, oracle = ev["base"]["AP40"]["3d"]["moderate"], ev["oracle_pnp_fusion"]["AP40"]["3d"]["moderate"]
    print(f"\n[quality] AP40 3D mod: base {base:.2f}, oracle PnP + fusion {oracle:.2f}")
    assert oracle > base


def _own_box_errors(world: Path, work: Path, variant: str, split: str = "val") -> dict:
    """Over the Car detections whose row the variant changed (its own boxes) and that overlap a GT car
    (greedy 2D IoU >= 0.5): how many, the median |z - z_gt| / z_gt and the median |yaw error| (degrees),
    read from the result files against the label files."""
    from neurocs import geometry as geo
    from neurocs.data import kitti
    from stage4_localize.localize import match_greedy
    dz, dyaw, n_own, n = [], [], 0, 0
    for fid in kitti.read_split(world / "ImageSets" / f"{split}.txt"):
        det = kitti.read_label(world / "detections" / split / f"{fid}.txt", result=True)
        res = kitti.read_label(work / "variants" / variant / split / "data" / f"{fid}.txt", result=True)
        gt = kitti.read_label(world / "training" / "label_2" / f"{fid}.txt")
        if not len(det):
            continue
        car = det.type == "Car"
        own = car & ((np.abs(det.loc - res.loc).max(1) > 1e-6) | (np.abs(det.ry - res.ry) > 1e-6))
        n, n_own = n + int(car.sum()), n_own + int(own.sum())
        g = np.flatnonzero(gt.type == "Car")
        m = match_greedy(det.bbox, gt.bbox[g])
        for r in np.flatnonzero(own & (m >= 0)):
            k = g[m[r]]
            dz.append(abs(res.loc[r, 2] - gt.loc[k, 2]) / gt.loc[k, 2])
            dyaw.append(np.degrees(abs(float(geo.wrap_angle(res.ry[r] - gt.ry[k])))))
    return {"detections": n, "own": n_own, "own_matched": len(dz), "depth_rel": float(np.median(dz)) if dz else np.inf,
            "yaw_deg": float(np.median(dyaw)) if dz else np.inf}


@pytest.fixture(scope="module")
def untrained_stage4(tiny_run):
    """Stage 4 of the tiny run with a student trained for 0 epochs: stage 3's initial model (its seed, its
    architecture), the trained student's held-out frames; the stage-4 driver on the same data and config."""
    import shutil
    from neurocs.run.pipeline import DataSource, StageContext
    from stage3_student.driver import build_student
    from stage4_localize import driver as D4
    tmp, _ = tiny_run
    cfg = _tiny_cfg(tmp)
    art, work = tmp / "untrained_student", tmp / "untrained_stage4"
    shutil.rmtree(art, ignore_errors=True)
    shutil.rmtree(work, ignore_errors=True)           # (a reused NEUROCS_TINY_RUN folder)
    art.mkdir()
    from neurocs.utils import seeds
    torch.manual_seed(seeds.stage3_init_seed(cfg.run.seed))   # as stage 3 does before building its model
    torch.save(build_student(cfg.stage3, "cpu").checkpoint(), art / "model.pt")
    shutil.copy(_artifact(tmp, "stage3_student") / "holdout_frames.txt", art / "holdout_frames.txt")
    world = _world(tmp)
    work.mkdir()
    data = DataSource(root=world, detections=world / "detections", identity="untrained", synthetic=True)
    ctx = StageContext(cfg=cfg, section=cfg.stage4, data=data, inputs={"stage3_student": art}, work_dir=work,
                       key="untrained", device="cpu", progress=False)
    D4.run(ctx)
    return world, work


@pytest.mark.quality
def test_floor_stage4_student_pnp_against_an_untrained_student(tiny_run, untrained_stage4):
    """The trained student's own PnP (``pnp``, ``pnp_fusion``) against a 0-epoch student's on the same
    detections: it solves >= 75 % of them (and 25 points more than the untrained one), and its fused own
    boxes have a median relative depth error < 0.5 and a median yaw error < 30 deg, each below the
    untrained student's. (Its AP is 0 on this config, as is the untrained one's own boxes': the floor is on
    the boxes, not on an AP that cannot separate them.)"""
    tmp, _ = tiny_run
    world, work_u = untrained_stage4
    work = _artifact(tmp, "stage4_localize")
    t_pnp, u_pnp = _own_box_errors(world, work, "pnp"), _own_box_errors(world, work_u, "pnp")
    t, u = _own_box_errors(world, work, "pnp_fusion"), _own_box_errors(world, work_u, "pnp_fusion")
    print(f"\n[quality] student PnP own boxes: trained {t_pnp}, 0 epochs {u_pnp}\n"
          f"[quality] student PnP + fusion own boxes: trained {t}, 0 epochs {u}")
    N = t["detections"]
    assert N == u["detections"] > 0 and t_pnp["own"] == t["own"]
    assert t["own"] >= 0.75 * N and t["own"] >= u["own"] + 0.25 * N
    assert t["own_matched"] >= 0.5 * N
    assert t["depth_rel"] < 0.5 and t["depth_rel"] < u["depth_rel"]
    assert t["yaw_deg"] < 30.0 and t["yaw_deg"] < u["yaw_deg"]
    assert t_pnp["depth_rel"] < u_pnp["depth_rel"] and t_pnp["yaw_deg"] < u_pnp["yaw_deg"]


@pytest.mark.quality
def test_floor_stage4_calibrated_fusion(tiny_run):
    """pnp_fusion_ivw (the published variant) keeps >= 75 % of the detector's 3D AP40 Moderate even with the
    tiny config's weak student (its calibration weighs that student's PnP little), and its own boxes' median
    relative depth error stays within 1.5x the detector's on the same detections."""
    tmp, _ = tiny_run
    ev = _val(tmp)
    base, ivw = ev["base"]["AP40"]["3d"]["moderate"], ev["pnp_fusion_ivw"]["AP40"]["3d"]["moderate"]
    world, work = _world(tmp), _artifact(tmp, "stage4_localize")
    e_ivw = _own_box_errors(world, work, "pnp_fusion_ivw")
    an = json.loads((work / "analysis.json").read_text())["val"]["variants"]
    print(f"\n[quality] AP40 3D mod: base {base:.2f}, pnp_fusion_ivw {ivw:.2f}; ivw own boxes {e_ivw}; "
          f"|depth| median: base {an['base']['all']['abs_depth_rel_median']}, ivw {an['pnp_fusion_ivw']['all']['abs_depth_rel_median']}")
    assert base > 0 and ivw >= 0.75 * base
    assert an["pnp_fusion_ivw"]["all"]["abs_depth_rel_median"] <= 1.5 * an["base"]["all"]["abs_depth_rel_median"]
