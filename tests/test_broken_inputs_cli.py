"""Config, CLI and pipeline inputs a user may get wrong (issue 15), and --config after the subcommand
(issue 16): each gives one line ``Error: <file>[:<line>]: <what>`` and a non-zero exit, never a traceback,
and nothing runs (or is left behind) before the mistake is reported."""
import os
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner

from neurocs.run.cli import main
from neurocs.run.config import ConfigError, load_config
from neurocs.run.pipeline import PipelineError, parse_stage_selection

D = Path(__file__).parent / "broken_inputs"


def _cli(args, cwd=None):
    old = os.getcwd()
    if cwd is not None:
        os.chdir(cwd)
    try:
        return CliRunner().invoke(main, args)
    finally:
        os.chdir(old)


def _user_error(r, *needles):
    assert r.exit_code == 1, r.output
    assert r.output.startswith("Error: ") and "Traceback" not in r.output, r.output
    for n in needles:
        assert n in r.output, r.output


def test_config_after_the_subcommand(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("stage3:\n  epochs: 3\n")
    for args in (["config", "--config", str(cfg)], ["--config", str(cfg), "config"],
                 ["--config", str(tmp_path / "nope.yaml"), "config", "--config", str(cfg)]):
        r = _cli(args, tmp_path)
        assert r.exit_code == 0, r.output
        assert yaml.safe_load(r.output)["stage3"]["epochs"] == 3
    r = _cli(["config", "--config", str(tmp_path / "missing.yaml")], tmp_path)
    _user_error(r, "missing.yaml: config file not found")


def test_debug_shows_the_traceback(tmp_path):
    r = CliRunner().invoke(main, ["config", "--debug", "--config", str(tmp_path / "missing.yaml")])
    assert r.exit_code == 1 and isinstance(r.exception, ConfigError)
    r = CliRunner().invoke(main, ["--debug", "config", "--config", str(tmp_path / "missing.yaml")])
    assert isinstance(r.exception, ConfigError)


def test_tilde_is_expanded_in_config_paths(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    (tmp_path / "kitti").mkdir()
    p = tmp_path / "sub" / "c.yaml"
    p.parent.mkdir()
    p.write_text("dataset:\n  kind: kitti\n  root: ~/kitti\n")
    assert load_config(p).dataset.root == str(tmp_path / "kitti")
    assert load_config(None, ["stage3.pretrained=~/w.pth"]).stage3.pretrained == str(tmp_path / "w.pth")


def test_defaults_of_omitted_sections_resolve_against_the_config_folder(tmp_path):
    sub = tmp_path / "cfgs"
    sub.mkdir()
    (sub / "without_run.yaml").write_text("stage3:\n  epochs: 2\n")
    (sub / "with_run.yaml").write_text("run:\n  name: x\n")
    a, b = load_config(sub / "without_run.yaml"), load_config(sub / "with_run.yaml")
    assert a.run.runs_dir == b.run.runs_dir == str(sub / "runs")
    assert a.dataset.root == str(sub / "data" / "synthetic")


def test_floats_written_with_an_exponent(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("stage3:\n  lr: 5e-4\nstage1:\n  lr: 1E-2\n")
    cfg = load_config(p, ["stage3.weight_decay=1e-5"])
    assert cfg.stage3.lr == 5e-4 and cfg.stage1.lr == 1e-2 and cfg.stage3.weight_decay == 1e-5
    with pytest.raises(ConfigError, match="stage3.lr: expected a number, got '1e-3x'"):
        load_config(None, ["stage3.lr=1e-3x"])


@pytest.mark.parametrize("override, message", [
    ("stage3.epochs=0", "stage3.epochs = 0: must be >= 1"),
    ("stage3.epochs=-3", "stage3.epochs = -3: must be >= 1"),
    ("stage1.steps=0", "stage1.steps = 0: must be >= 1"),
    ("stage3.lr=0", "stage3.lr = 0.0: must be > 0"),
    ("stage1.lr=-1e-3", "stage1.lr = -0.001: must be > 0"),
    ("run.num_threads=-1", "run.num_threads = -1: must be >= 0"),
    ("stage1.levels=[]", "stage1.levels = []: must be a non-empty list"),
    ("stage4.splits=[]", "stage4.splits = []: must not be empty"),
    ("stage4.fg_threshold=1.5", "stage4.fg_threshold = 1.5: must be in [0, 1]"),
])
def test_ranges_name_the_key(override, message):
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    assert message in str(e.value)


def test_garbage_bytes_and_broken_yaml_name_the_file(tmp_path):
    _user_error(_cli(["config", "--config", str(D / "config_garbage.yaml")]),
                "config_garbage.yaml:1: byte 0x80 is not UTF-8 text")
    p = tmp_path / "b.yaml"
    p.write_text("stage3:\n  epochs: [1\n  lr: 2\n")
    _user_error(_cli(["config", "--config", str(p)]), f"{p}:3: not valid YAML")


def test_stage_range_backwards_is_an_error():
    class S:
        def __init__(self, n):
            self.number = n
    st = {name: S(i + 1) for i, name in enumerate(("stage1_shape", "stage2_labels", "stage3_student", "stage4_localize"))}
    with pytest.raises(PipelineError, match=r"'4-2' runs backwards \(write 2-4\)"):
        parse_stage_selection("4-2", st)
    with pytest.raises(PipelineError, match="cannot read ''"):
        parse_stage_selection(",", st)
    assert parse_stage_selection("2-4", st) == ["stage2_labels", "stage3_student", "stage4_localize"]


def _kitti_root(tmp_path, empty_training=False, image_dir=True):
    root = tmp_path / "kitti"
    (root / "training").mkdir(parents=True)
    (root / "ImageSets").mkdir()
    for s in ("train", "val"):
        (root / "ImageSets" / f"{s}.txt").write_text("000000\n")
    if not empty_training:
        for sub in (["image_2"] if image_dir else []) + ["label_2", "calib", "instance_2"]:
            (root / "training" / sub).mkdir()
    cfg = tmp_path / "k.yaml"
    cfg.write_text(f"run:\n  runs_dir: {tmp_path / 'runs'}\n  device: cpu\n  num_threads: 1\n"
                   f"dataset:\n  kind: kitti\n  root: {root}\n  detections: {root / 'detectoins'}\n")
    return cfg


@pytest.mark.parametrize("case, needle", [
    ("empty_training", "training: is empty (expected image_2/, label_2/, calib/ of a KITTI root)"),
    ("no_image_2", "training/image_2: not found (dataset.image_dir = 'image_2')"),
    ("detections_typo", "detectoins/val: base-detector results not found"),
])
def test_run_checks_input_paths_before_any_stage(tmp_path, case, needle):
    cfg = _kitti_root(tmp_path, empty_training=case == "empty_training", image_dir=case != "no_image_2")
    r = _cli(["run", "--config", str(cfg)])
    _user_error(r, "nothing was run", needle)
    if case == "detections_typo":
        assert "detectoins" in r.output and "training" not in r.output.split("nothing was run")[1]
    runs = tmp_path / "runs"
    assert not runs.exists() or not any(p for p in runs.rglob("*") if p.is_dir() and p.name.endswith(".partial"))
    assert not (runs / "synthetic").exists() or not any((runs / "synthetic").iterdir())


def test_eval_outputs_checked_before_the_table(tmp_path):
    (tmp_path / "label_2").mkdir()
    (tmp_path / "res").mkdir()
    (tmp_path / "label_2" / "000000.txt").write_text((D / "clean_label.txt").read_text())
    (tmp_path / "res" / "000000.txt").write_text((D / "clean_result.txt").read_text())
    base = ["eval", "--labels", str(tmp_path / "label_2"), "--results", str(tmp_path / "res")]
    for opt in ("--json", "--pr"):
        r = _cli(base + [opt, "/proc/neurocs_no/x.out"])
        _user_error(r, f"/proc/neurocs_no/x.out: cannot create the folder of {opt}")
        assert "AP40" not in r.output                       # nothing evaluated, no table printed first
    r = _cli(base + ["--json", str(tmp_path / "new" / "dir" / "ap.json"), "--pr", str(tmp_path / "new" / "pr.png")])
    assert r.exit_code == 0 and (tmp_path / "new" / "dir" / "ap.json").is_file() and (tmp_path / "new" / "pr.png").is_file()
    assert "note: only moderate 1, hard 1 valid GT" in r.output and "no valid GT for easy" in r.output


def test_inspect_out_that_cannot_be_created(tmp_path):
    from test_broken_inputs import _label_h5
    p = tmp_path / "labels_train.h5"
    _label_h5(p)
    r = _cli(["inspect", str(p), "--instance", "0", "--out", "/proc/neurocs_no/out"])
    assert r.exit_code == 1 and "\nError: /proc/neurocs_no: No such file or directory" in r.output
    assert "Traceback" not in r.output
