import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def kitti_fixture() -> Path:
    """The three real KITTI frames in shared/ (NEUROCS_KITTI_FIXTURE), skipped with a reason when absent."""
    p = Path(os.environ.get("NEUROCS_KITTI_FIXTURE", REPO.parent / "shared" / "fixtures" / "kitti_real"))
    if not (p / "training" / "label_2").is_dir():
        pytest.skip(f"real KITTI fixture not found at {p} (set NEUROCS_KITTI_FIXTURE)")
    return p


TINY = REPO / "configs" / "tiny.yaml"


def tiny_args(tmp: Path, runs: str = "runs") -> list[str]:
    """CLI arguments of the tiny config with its runs and data folders under ``tmp``."""
    return ["--config", str(TINY), "--set", f"run.runs_dir={tmp / runs}", "--set", f"dataset.root={tmp / 'data'}",
            "--set", "run.progress=false"]


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """The tiny config run once per session through the CLI (``run --stages all``, about 1-3 min on 2 cores):
    (tmp folder, CLI output). Shared by tests/test_end_to_end.py and tests/test_report.py; a test that adds
    artifacts uses other keys or another runs folder, so the tiny config's own artifacts stay as published.
    ``NEUROCS_TINY_RUN=DIR`` runs it in DIR instead (its published stages are reused): how the quality floors
    were shown to fail for a broken stage (README, "Quality floors")."""
    from click.testing import CliRunner
    from neurocs.run.cli import main
    tmp = Path(os.environ["NEUROCS_TINY_RUN"]) if os.environ.get("NEUROCS_TINY_RUN") else tmp_path_factory.mktemp("e2e")
    r = CliRunner().invoke(main, tiny_args(tmp) + ["run", "--stages", "all"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return tmp, r.output


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
    """A 6-frame synthetic world (3 train, 3 val frames, 4-8 cars each) with its detections; shared by the
    stage-4 tests (tests/test_stage4.py, tests/test_stage4_ivw.py)."""
    synth = pytest.importorskip("neurocs.synth")
    from neurocs.configs.synth import SynthConfig
    root = tmp_path_factory.mktemp("s4world") / "w"
    cfg = SynthConfig(frames=6, workers=1, val_fraction=0.5, cars_min=4, cars_max=8)
    synth.generate_world(cfg, root, progress=False)
    return root


@pytest.fixture
def kins_parses(monkeypatch) -> list:
    """The paths neurocs.data.kins parses during the test (its parse function wrapped: how the tests see that a
    KINS json is parsed once per process)."""
    from neurocs.data import kins
    parsed, parse = [], kins.parse_kins
    monkeypatch.setattr(kins, "parse_kins", lambda path: parsed.append(path) or parse(path))
    return parsed
