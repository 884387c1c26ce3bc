"""The cached pipeline frame, with small stand-in stages defined here (not shipped as stages)."""
import dataclasses
import json
from pathlib import Path

import pytest

from neurocs.run.config import load_config
from neurocs.run.pipeline import DataSource, PipelineError, StageSpec, parse_stage_selection, pipeline_status, run_pipeline


def _stages(calls, fail_in=None):
    def make(name, number, section, inputs):
        def run(ctx):
            calls.append(name)
            if fail_in == name:
                (ctx.work_dir / "half.txt").write_text("half")
                raise RuntimeError("killed")
            # every stage writes one file whose content depends on its inputs' files
            upstream = "".join((ctx.inputs[i] / "out.txt").read_text() for i in inputs)
            (ctx.work_dir / "out.txt").write_text(f"{upstream}{name}:{getattr(ctx.section, 'epochs', '')};")
            return {"value": len(upstream)}
        return StageSpec(name, number, section, lambda cfg, _i=inputs: _i, run)
    return {
        "stage1_shape": make("stage1_shape", 1, "stage1", ()),
        "stage2_labels": make("stage2_labels", 2, "stage2", ("stage1_shape",)),
        "stage3_student": make("stage3_student", 3, "stage3", ("stage2_labels",)),
        "stage4_localize": make("stage4_localize", 4, "stage4", ("stage3_student",)),
    }


@pytest.fixture
def setup(tmp_path):
    cfg = load_config(None, [f"run.runs_dir={tmp_path / 'runs'}", "run.num_threads=0", "run.device=cpu"])
    data = DataSource(root=tmp_path, detections=tmp_path, identity="data0", synthetic=False)
    return cfg, data


def test_selection_parsing():
    st = _stages([])
    assert parse_stage_selection("all", st) == list(st)
    assert parse_stage_selection("2-4", st) == ["stage2_labels", "stage3_student", "stage4_localize"]
    assert parse_stage_selection("3,1", st) == ["stage1_shape", "stage3_student"]
    with pytest.raises(PipelineError, match="no stage 7"):
        parse_stage_selection("7", st)
    with pytest.raises(PipelineError, match="cannot read"):
        parse_stage_selection("x", st)


def test_run_skip_fresh_and_rerun_downstream(setup):
    cfg, data = setup
    calls = []
    recs = run_pipeline(cfg, "all", stages=_stages(calls), data=data, log=lambda s: None)
    assert calls == ["stage1_shape", "stage2_labels", "stage3_student", "stage4_localize"]
    out4 = (recs[-1].path / "out.txt").read_text()
    assert out4.startswith(f"stage1_shape:;stage2_labels:;stage3_student:{cfg.stage3.epochs};")
    man = json.loads((recs[-1].path / "manifest.json").read_text())
    assert man["inputs"] == {"stage3_student": recs[2].key} and "seconds" in man and man["size_bytes"] > 0
    assert (recs[0].path / "config.yaml").exists()
    # nothing changed: everything is fresh
    calls.clear()
    run_pipeline(cfg, "all", stages=_stages(calls), data=data, log=lambda s: None)
    assert calls == []
    # a stage-3 setting changed: stages 3 and 4 re-run, 1 and 2 are skipped
    cfg3 = load_config(None, [f"run.runs_dir={cfg.run.runs_dir}", "run.num_threads=0", "run.device=cpu", "stage3.epochs=2"])
    st = pipeline_status(cfg3, _stages([]), identity="data0")
    assert [s.state for s in st] == ["fresh", "fresh", "stale", "stale"]
    calls.clear()
    run_pipeline(cfg3, "all", stages=_stages(calls), data=data, log=lambda s: None)
    assert calls == ["stage3_student", "stage4_localize"]
    # --force re-runs the named stage only
    calls.clear()
    run_pipeline(cfg3, "2", force=True, stages=_stages(calls), data=data, log=lambda s: None)
    assert calls == ["stage2_labels"]


def test_missing_input_names_upstream(setup):
    cfg, data = setup
    with pytest.raises(PipelineError, match=r"needs stage2_labels .* --stages 2"):
        run_pipeline(cfg, "3", stages=_stages([]), data=data, log=lambda s: None)


def test_failed_stage_publishes_nothing(setup):
    cfg, data = setup
    calls = []
    with pytest.raises(RuntimeError, match="killed"):
        run_pipeline(cfg, "1-2", stages=_stages(calls, fail_in="stage2_labels"), data=data, log=lambda s: None)
    st = pipeline_status(cfg, _stages([]), identity="data0")
    assert [s.state for s in st[:2]] == ["fresh", "partial"]
    # the rerun completes; the partial folder is reused (a real stage resumes from its checkpoint there)
    run_pipeline(cfg, "1-2", stages=_stages([]), data=data, log=lambda s: None)
    st = pipeline_status(cfg, _stages([]), identity="data0")
    assert [s.state for s in st[:2]] == ["fresh", "fresh"]


def test_renamed_but_unfinished_artifact_is_not_trusted(setup):
    cfg, data = setup
    recs = run_pipeline(cfg, "1", stages=_stages([]), data=data, log=lambda s: None)
    (recs[0].path / "manifest.json").unlink()     # as if killed between rename and manifest
    calls = []
    run_pipeline(cfg, "1", stages=_stages(calls), data=data, log=lambda s: None)
    assert calls == ["stage1_shape"]


def test_dataset_identity_changes_keys(setup, tmp_path):
    cfg, data = setup
    a = run_pipeline(cfg, "1", stages=_stages([]), data=data, log=lambda s: None)[0].key
    b = run_pipeline(cfg, "1", stages=_stages([]), data=dataclasses.replace(data, identity="data1"), log=lambda s: None)[0].key
    assert a != b
