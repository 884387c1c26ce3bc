"""Output paths a user may get wrong: the tool deletes only what it made, and says why it refuses."""
import dataclasses
import json
import os

import pytest
from click.testing import CliRunner

from neurocs.run.cli import main
from neurocs.run.config import load_config
from neurocs.synth import generate_world
from neurocs.synth.world import PARTIAL_MARKER, WorldPathError

CFG1 = dataclasses.replace(load_config(None).synth, frames=1, workers=1)


def _synth(args, cwd):
    runner = CliRunner()
    old = os.getcwd()
    os.chdir(cwd)
    try:
        return runner.invoke(main, ["synth", "--set", "synth.workers=1", *args], catch_exceptions=True)
    finally:
        os.chdir(old)


def test_synth_out_with_foreign_files_is_refused_and_kept(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    (d / "keep").write_text("x")
    r = _synth(["--out", "d", "--frames", "1"], tmp_path)
    assert r.exit_code != 0
    assert "holds 1 entries that are not a synthetic world (keep)" in r.output
    assert (d / "keep").read_text() == "x" and sorted(os.listdir(d)) == ["keep"]
    assert sorted(os.listdir(tmp_path)) == ["d"]          # no partial folder left behind


def test_synth_out_dot_keeps_the_working_directory(tmp_path):
    (tmp_path / "keep").write_text("y")
    (tmp_path / "sub").mkdir()
    r = _synth(["--out", ".", "--frames", "1"], tmp_path)
    assert r.exit_code != 0 and "not a synthetic world" in r.output
    assert sorted(os.listdir(tmp_path)) == ["keep", "sub"]


def test_generate_world_refuses_foreign_partial_and_files(tmp_path):
    (tmp_path / "w").write_text("a file, not a folder")
    with pytest.raises(WorldPathError, match="exists and is not a folder"):
        generate_world(CFG1, tmp_path / "w", progress=False)
    part = tmp_path / ".v.partial"
    part.mkdir()
    (part / "mine").write_text("user data")
    with pytest.raises(WorldPathError, match=r"\.v\.partial: exists but was not made by the world generator"):
        generate_world(CFG1, tmp_path / "v", progress=False)
    assert (part / "mine").read_text() == "user data"


def test_generate_world_replaces_only_its_own(tmp_path):
    """An empty folder, a stale partial of ours and a world of ours (its world.json) are replaced."""
    w = tmp_path / "w"
    w.mkdir()
    (w / "world.json").write_text(json.dumps({"generator_version": "synth-0"}))
    (w / "old_frame.png").write_text("")
    part = tmp_path / ".w.partial"
    part.mkdir()
    (part / PARTIAL_MARKER).write_text("")
    (part / "junk").write_text("")
    generate_world(CFG1, w, progress=False)
    assert json.loads((w / "world.json").read_text())["generator_version"] != "synth-0"
    assert not (w / "old_frame.png").exists() and not (w / PARTIAL_MARKER).exists()
    assert sorted(os.listdir(tmp_path)) == ["w"]


def test_synth_unwritable_out_and_zero_frames(tmp_path):
    r = _synth(["--out", "/proc/neurocs_x", "--frames", "1"], tmp_path)
    assert r.exit_code != 0 and "/proc/neurocs_x: cannot write a world there" in r.output
    assert "Traceback" not in r.output
    r = _synth(["--out", "w", "--frames", "0"], tmp_path)
    assert r.exit_code != 0 and "synth.frames = 0: must be in 1..1,000,000" in r.output
    assert not (tmp_path / "w").exists()
