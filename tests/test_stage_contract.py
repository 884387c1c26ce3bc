"""Issue 26: a stage carries what it knows (its title, config section, input check and report section) on
its StageSpec, so the frame that runs and reports stages (pipeline, report, cli, stage, reporting) names
none: a fifth stage registered only here gets its input check and its report section, and the frame's
code holds no stage name."""
from __future__ import annotations

import ast
import json
import re
from importlib import metadata
from pathlib import Path

import pytest
from click.testing import CliRunner

from neurocs.run.cli import main
from neurocs.reports.reporting import ReportSection, SectionInput, fmt
from neurocs.run.stage import DataSource, StageContext, StageSpec

REPO = Path(__file__).resolve().parents[1]
FRAME = ("neurocs/run/pipeline.py", "neurocs/reports/report.py", "neurocs/run/cli.py", "neurocs/run/stage.py", "neurocs/reports/reporting.py")


def _check(cfg, data: DataSource) -> list[str]:
    f = Path(data.root) / "stub_input.txt"
    return [] if f.is_file() else [f"{f}: the stub's input not found"]


def _run(ctx: StageContext) -> dict:
    n = len((Path(ctx.data.root) / "stub_input.txt").read_text().split())
    (ctx.work_dir / "words.json").write_text(json.dumps({"words": n}))
    return {"words": n}


def _section(inp: SectionInput) -> ReportSection:
    words = (inp.stage.json("words.json") or {}).get("words")
    return ReportSection([f"## {inp.heading}", "", f"The stub counted {fmt(words)} words.", ""], lead=True,
                         summary={"stub": {"words": words}}, headline=[f"The stub's result: {words} words.", ""],
                         headline_figures={"words": words})


STUB = StageSpec(name="stage5_stub", number=5, section="run", inputs=lambda cfg: (), run=_run, title="a stub stage",
                 check_inputs=_check, report=_section)


@pytest.fixture
def with_stub(monkeypatch):
    """The registered stages and STUB, as the ``neurocs.stages`` entry points list them (nothing installed)."""
    real = metadata.entry_points

    def entry_points(**kw):
        found = list(real(**kw))
        if kw.get("group") == "neurocs.stages":
            found.append(metadata.EntryPoint("stage5_stub", f"{__name__}:STUB", "neurocs.stages"))
        return found
    monkeypatch.setattr(metadata, "entry_points", entry_points)


def _kitti_root(tmp_path: Path) -> Path:
    root = tmp_path / "kitti"
    for sub in ("image_2", "label_2", "calib", "instance_2"):
        (root / "training" / sub).mkdir(parents=True)
    (root / "ImageSets").mkdir()
    for s in ("train", "val"):
        (root / "ImageSets" / f"{s}.txt").write_text("000000\n")
    cfg = tmp_path / "k.yaml"
    cfg.write_text(f"run:\n  name: stub\n  runs_dir: {tmp_path / 'runs'}\n  device: cpu\n  num_threads: 1\n"
                   f"  progress: false\ndataset:\n  kind: kitti\n  root: {root}\n")
    return cfg


def test_a_stage_registered_only_here_gets_its_input_check_and_report_section(tmp_path, with_stub):
    from neurocs.run.pipeline import discover_stages
    assert list(discover_stages())[-1] == "stage5_stub"
    cfg = _kitti_root(tmp_path)
    root = tmp_path / "kitti"
    r = CliRunner().invoke(main, ["--config", str(cfg), "run", "--stages", "5"])
    assert r.exit_code == 1, r.output
    assert f"Error: {root / 'stub_input.txt'}: the stub's input not found (checked before the first stage: " \
           "nothing was run)" in r.output
    assert not (tmp_path / "runs" / "stub" / "stage5_stub").exists()
    (root / "stub_input.txt").write_text("three little words\n")
    r = CliRunner().invoke(main, ["--config", str(cfg), "run", "--stages", "5"])
    assert r.exit_code == 0, r.output
    assert "report: " in r.output                       # written: the run reached the last registered stage
    run = tmp_path / "runs" / "stub"
    md = (run / "report.md").read_text()
    heads = [line for line in md.splitlines() if line.startswith("## ")]
    assert heads[:2] == ["## Headline", "## Stage 5: a stub stage"], heads
    assert "The stub's result: 3 words." in md and "The stub counted 3 words." in md
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stub"] == {"words": 3} and summary["headline"] == {"words": 3}
    assert summary["stages"]["stage5_stub"]["manifest"]["metrics"] == {"words": 3}


def _frame_names(path: Path) -> list[tuple[int, str]]:
    """(line, text) of every identifier, attribute and string constant of a module's code: docstrings,
    comments and ``help=`` texts (what a user reads) left out."""
    tree = ast.parse(path.read_text(), str(path))
    skip: set[int] = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
            skip.add(id(body[0].value))                                           # a docstring
        if isinstance(node, ast.keyword) and node.arg == "help":
            skip |= {id(n) for n in ast.walk(node.value)}
    out = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            out.append((node.lineno, node.value))
        elif isinstance(node, ast.Name):
            out.append((node.lineno, node.id))
        elif isinstance(node, ast.Attribute):
            out.append((node.lineno, node.attr))
        elif isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            out.append((node.lineno, node.name))
    return out


def test_the_frame_names_no_stage(tmp_path):
    bad = [f"{m}:{line}: {text!r}" for m in FRAME for line, text in _frame_names(REPO / m)
           if re.search(r"stage\d", text, re.IGNORECASE)]
    assert not bad, "the frame names a stage (it belongs on the stage's StageSpec):\n" + "\n".join(bad)
    probe = tmp_path / "probe.py"            # not vacuous: code naming a stage is seen, what a user reads is not
    probe.write_text('"""Runs stage1_shape."""\nimport click\nx = cfg.stage4.splits\n'
                     'ok = any(r.name == "stage4_localize" for r in records)\n'
                     'opt = click.option("--set", help="e.g. --set stage3.epochs=2")\n')
    named = [t for _, t in _frame_names(probe) if re.search(r"stage\d", t)]
    assert sorted(named) == ["stage4", "stage4_localize"], named
