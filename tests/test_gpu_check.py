"""Issue 17: scripts/gpu_check.sh says "no GPU" in one line and exits 0; its comparison of the CPU and CUDA
figures (scripts/gpu_check.py) flags what is out of tolerance and reads the figures the report writes."""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "gpu_check.sh"


def _gpu_check_module():
    spec = importlib.util.spec_from_file_location("gpu_check", REPO / "scripts" / "gpu_check.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["gpu_check"] = mod            # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def _run_script(tmp_path: Path, smi: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "NVIDIA_SMI": smi, "GPU_CHECK_OUT": str(tmp_path / "out" / "gpu_check")}
    return subprocess.run(["bash", str(SCRIPT)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=30)


@pytest.mark.parametrize("kind", ["missing", "no_gpu_listed", "fails"])
def test_no_gpu_prints_one_line_and_exits_0(tmp_path, kind):
    if kind == "missing":
        smi = str(tmp_path / "no-such-nvidia-smi")
    else:
        smi = tmp_path / "nvidia-smi"
        smi.write_text("#!/bin/sh\necho 'No devices were found'\n" + ("exit 9\n" if kind == "fails" else "exit 0\n"))
        smi.chmod(0o755)
        smi = str(smi)
    t0 = time.time()
    r = _run_script(tmp_path, smi)
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert r.stdout.count("\n") == 1 and r.stdout.startswith("gpu-check: no NVIDIA GPU"), r.stdout
    assert r.stderr == ""
    assert not (tmp_path / "out").exists(), "it did something besides saying so"
    assert time.time() - t0 < 10


def test_compare_flags_what_is_out_of_tolerance():
    g = _gpu_check_module()
    cpu = {k: 10.0 for k in g.TOLERANCES}
    rows = g.compare(cpu, dict(cpu))
    assert [r.result for r in rows] == ["ok"] * len(g.TOLERANCES)
    cuda = dict(cpu)
    cuda["ap40_3d_moderate/base"] = 10.01                       # tolerance 0: the detector's rows
    cuda["ap40_3d_moderate/primary"] = 10.0 + 10.0              # at the tolerance: still ok
    cuda["stage3/student_median_cm_val"] = 10.0 + 15.5          # beyond 15 cm
    cuda["stage1/occupancy_iou_val"] = None                     # missing on one side
    res = {r.check.split(" ", 1)[1]: r.result for r in g.compare(cpu, cuda)}
    assert res["ap40_3d_moderate/base"] == "MISMATCH" and res["ap40_3d_moderate/primary"] == "ok"
    assert res["stage3/student_median_cm_val"] == "MISMATCH" and res["stage1/occupancy_iou_val"] == "FAIL"
    table = g.format_table(g.compare(cpu, cuda))
    assert table.startswith("## GPU check: 3 row(s) MISMATCH/FAIL") and table.count("\n| tiny ") == len(g.TOLERANCES)


def test_gpu_check_reads_every_figure_from_the_reports_summary(tiny_run):
    """The comparison reads the tiny run's summary.json (neurocs.reports.report): every figure must be there."""
    g = _gpu_check_module()
    tmp, _ = tiny_run
    summary_path = tmp / "runs" / "tiny" / "summary.json"
    if not summary_path.exists():                               # tests/test_report.py may not have run yet
        from neurocs.run.config import load_config
        from neurocs.reports.report import write_report
        write_report(load_config(REPO / "configs" / "tiny.yaml", [f"run.runs_dir={tmp / 'runs'}",
                                                                  f"dataset.root={tmp / 'data'}"]))
    figs = g.figures(json.loads(summary_path.read_text()))
    missing = [k for k in g.TOLERANCES if figs.get(k) is None]
    assert not missing, missing
    assert 0 < figs["stage1/occupancy_iou_val"] <= 1 and 0 < figs["stage2/label_coverage_train"] <= 1
    assert all(r.result == "ok" for r in g.compare(figs, figs))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU-torch refusal")
def test_gpu_check_py_refuses_a_cpu_torch(tmp_path, capsys):
    g = _gpu_check_module()
    assert g.main(["--out", str(tmp_path / "x")]) == 1
    assert "torch.cuda.is_available() is False" in capsys.readouterr().err
    assert not (tmp_path / "x.md").exists()
