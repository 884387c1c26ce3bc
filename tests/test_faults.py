"""Mistakes and faults end in one clear line; nothing half-written is trusted; no user file is replaced
(issue 24 items 3-7).

Full disks and read-only folders are simulated by monkeypatching the write functions to raise
``OSError(ENOSPC / EROFS)`` (the tests run as root, for whom chmod blocks nothing).
"""
import dataclasses
import errno
import json
import os
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from neurocs.run.cli import main
from neurocs.run.config import ConfigError, load_config

D = Path(__file__).parent / "broken_inputs"
REPO = Path(__file__).resolve().parents[1]


def _cli(args, cwd=None, env=None):
    old = os.getcwd()
    if cwd is not None:
        os.chdir(cwd)
    try:
        return CliRunner().invoke(main, args, env=env)
    finally:
        os.chdir(old)


def _one_error_line(r, *needles):
    """Exit 1, the output ends in exactly one line 'Error: ...' holding the needles, no traceback."""
    assert r.exit_code == 1, r.output
    errors = [line for line in r.output.splitlines() if line.startswith("Error: ")]
    assert len(errors) == 1 and "Traceback" not in r.output, r.output
    for n in needles:
        assert n in errors[0], r.output
    return errors[0]


# ------------------------------------------------------------------------------------------ 3. eval

def _eval_set(tmp_path, result_text: str, n=3):
    lab, res = tmp_path / "label_2", tmp_path / "res"
    lab.mkdir(exist_ok=True)
    res.mkdir(exist_ok=True)
    for i in range(n):
        (lab / f"{i:06d}.txt").write_text((D / "clean_label.txt").read_text())
        (res / f"{i:06d}.txt").write_text(result_text)
    return ["eval", "--labels", str(lab), "--results", str(res)]


def test_eval_all_empty_results_stop(tmp_path):
    args = _eval_set(tmp_path, "")
    _one_error_line(_cli(args), "res: the results hold no object of class Car: all 3 result files are empty",
                    "--allow-empty")
    _one_error_line(_cli(args + ["--allow-missing"]), "all 3 result files are empty")
    r = _cli(args + ["--allow-empty"])
    assert r.exit_code == 0 and "AP40" in r.output


@pytest.mark.parametrize("size, shown", [("-1.65", "'-1.65'"), ("0.00", "'0.00'"), ("0", "'0'")])
@pytest.mark.parametrize("field", [9, 10, 11])
def test_eval_result_with_a_size_not_above_zero_names_file_and_line(tmp_path, size, shown, field):
    rows = (D / "clean_result.txt").read_text().splitlines()
    parts = rows[1].split()
    parts[field - 1] = size
    rows[1] = " ".join(parts)
    args = _eval_set(tmp_path, "\n".join(rows) + "\n", n=2)
    name = {9: "h", 10: "w", 11: "l"}[field]
    _one_error_line(_cli(args), f"000000.txt:2: field {field} ({name}) is {shown}: a box size must be > 0")


def test_eval_nan_size_names_file_and_line(tmp_path):
    rows = (D / "clean_result.txt").read_text().replace("1.67 1.87 3.69", "nan 1.87 3.69")
    _one_error_line(_cli(_eval_set(tmp_path, rows, n=1)), "000000.txt:2: field 9 (h) is not finite")


# ------------------------------------------------------------------------------------------ 4. outputs

def test_eval_never_replaces_a_file_it_did_not_write(tmp_path):
    args = _eval_set(tmp_path, (D / "clean_result.txt").read_text(), n=1)
    mine = tmp_path / "ap.json"
    mine.write_text("my notes")
    pic = tmp_path / "pr.png"
    pic.write_text("my picture")
    for opt, f in (("--json", mine), ("--pr", pic)):
        _one_error_line(_cli(args + [opt, str(f)]), f"{f}: exists and was not written by this command", "--force")
        assert "AP40" not in _cli(args + [opt, str(f)]).output        # refused before evaluating
    assert mine.read_text() == "my notes" and pic.read_text() == "my picture"
    r = _cli(args + ["--json", str(mine), "--force"])
    assert r.exit_code == 0 and isinstance(json.loads(mine.read_text()), dict)


def _label_h5(path, n=2, S=16):
    """A complete label file whose instances have points (occupancy and mask set, a car-sized box)."""
    from neurocs.data.labels_h5 import create_label_file, mark_complete
    f = create_label_file(path, n, S, "train", "k", "")
    f["frame_id"][:] = [b"%06d" % i for i in range(n)]
    f["nocs"][:] = np.random.default_rng(0).uniform(-0.5, 0.5, (n, S, S, 3)).astype(np.float16)
    f["occupancy"][:] = 1
    f["mask"][:] = 1
    f["box"][:] = [1.5, 1.6, 3.9, 0, 1.7, 10, 0]
    f["done"][:] = True
    mark_complete(f)
    f.close()


def test_inspect_out_never_replaces_a_users_file(tmp_path):
    p = tmp_path / "labels_train.h5"
    _label_h5(p)
    out = tmp_path / "ply"
    out.mkdir()
    (out / "labels_train_inst0.ply").write_text("the user's cloud")
    r = _cli(["inspect", str(p), "--instance", "0", "--out", str(out)])
    _one_error_line(r, "labels_train_inst0.ply: exists and was not written by this command", "--force")
    assert (out / "labels_train_inst0.ply").read_text() == "the user's cloud"
    assert not (out / "labels_train_inst0_box.ply").exists()           # nothing written, not even the box
    r = _cli(["inspect", str(p), "--instance", "0", "--out", str(out), "--force"])
    assert r.exit_code == 0 and (out / "labels_train_inst0.ply").read_bytes().startswith(b"ply")


def test_inspect_checks_a_file_of_an_artifact_against_its_manifest(tmp_path):
    from neurocs.run.cache import file_records
    art = tmp_path / "runs" / "r" / "stage2_labels" / "abc"
    art.mkdir(parents=True)
    _label_h5(art / "labels_train.h5")
    (art / "manifest.json").write_text(json.dumps({"files": file_records(art)}))
    assert _cli(["inspect", str(art / "labels_train.h5"), "--out", str(tmp_path / "o")]).exit_code == 0
    with open(art / "labels_train.h5", "r+b") as f:
        f.seek(-1, 2)
        f.write(b"\x01")
    _one_error_line(_cli(["inspect", str(art / "labels_train.h5"), "--out", str(tmp_path / "o2")]),
                    "labels_train.h5: its size or SHA-256 differs", "run --stages 2 --force")


def test_ablate_replaces_only_its_own_tables(tmp_path):
    from neurocs.run.ablate import write_results, written_by_ablate
    from neurocs.utils.errors import OutputExistsError
    from neurocs.run.paths import claim_outputs
    out = tmp_path / "abl"
    write_results({"M": {"title": "t", "pnp": 1.0, "pnp_fusion": 2.0, "base": 0.5, "oracle_pnp_fusion": 3.0}}, out)
    claim_outputs([out.with_suffix(".json"), out.with_suffix(".md")], False, written_by_ablate)   # ours: fine
    (tmp_path / "notes.md").write_text("# my notes\n")
    with pytest.raises(OutputExistsError, match="notes.md: exists and was not written by this command"):
        claim_outputs([tmp_path / "notes.json", tmp_path / "notes.md"], False, written_by_ablate)
    r = _cli(["ablate", "--out", str(tmp_path / "notes"), "--rows", "M"])
    _one_error_line(r, "notes.md: exists and was not written by this command")
    assert (tmp_path / "notes.md").read_text() == "# my notes\n"


# ------------------------------------------------------------------------------------------ 5. config

@pytest.mark.parametrize("text, line, key", [
    ("stage3:\n  epochs: 3\n  lr: 0.1\n  epochs: 4\n", 4, "epochs"),
    ("run:\n  name: a\nstage3:\n  epochs: 2\nrun:\n  seed: 1\n", 5, "run"),
    ("stage1:\n  levels: [8, 16]\n  levels: [8]\n", 3, "levels"),
    ("stage3: {epochs: 1, epochs: 2}\n", 1, "epochs"),
])
def test_duplicate_keys_name_file_and_line(tmp_path, text, line, key):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert str(e.value).startswith(f"{p}:{line}: ") and f"key '{key}' given twice" in str(e.value)
    _one_error_line(_cli(["config", "--config", str(p)]), f"{p}:{line}: ", "given twice")


@pytest.mark.parametrize("text, what", [("", "is empty (only blank lines or comments)"),
                                        ("\n\n", "is empty (only blank lines or comments)"),
                                        ("# only a comment\n  # another\n", "is empty (only blank lines or comments)"),
                                        ("---\n# c\n...\n", "is empty (only blank lines or comments)"),
                                        ("~\n", "holds no settings (a YAML null)"), ("null\n", "holds no settings")])
def test_empty_config_is_an_error(tmp_path, text, what):
    p = tmp_path / "empty.yaml"
    p.write_text(text)
    _one_error_line(_cli(["config", "--config", str(p)]), f"{p}: the config {what}", "leave --config out")
    _one_error_line(_cli(["status", "--config", str(p)]), f"{p}: the config {what}")


def test_an_explicitly_empty_mapping_is_the_defaults(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("{}\n")
    assert load_config(p).stage3.epochs == load_config(None).stage3.epochs


@pytest.mark.parametrize("args, needle", [
    (["--set", "run.seed=-1"], "run.seed = -1: must be >= 0"),
    (["--set", "synth.seed=-5"], "synth.seed = -5: must be >= 0"),
    (["--set", "synth.frames=100000000"], "synth.frames = 100000000: must be in 1..1,000,000"),
])
def test_negative_seeds_and_impossible_frame_counts(args, needle):
    _one_error_line(_cli(args + ["config"]), needle)


# ------------------------------------------------------------------------------------------ 6. synth faults

def _synth(args, cwd):
    return _cli(["synth", "--set", "synth.workers=1", *args], cwd)


def test_synth_negative_seed_and_huge_frames_end_at_once(tmp_path):
    import time
    t0 = time.time()
    _one_error_line(_synth(["--out", "w", "--frames", "2", "--seed", "-5"], tmp_path), "synth.seed = -5", "--seed")
    _one_error_line(_synth(["--out", "w", "--frames", "100000000"], tmp_path), "synth.frames = 100000000", "--frames")
    assert time.time() - t0 < 20 and sorted(os.listdir(tmp_path)) == []      # nothing written, no hang


def test_synth_full_disk_names_the_world_and_leaves_nothing(tmp_path, monkeypatch):
    from neurocs.synth import world
    calls = []

    def full(path, arrays):
        calls.append(path)
        raise OSError(errno.ENOSPC, "No space left on device")           # as a failed write(): no file name
    monkeypatch.setattr(world, "write_npz", full)
    r = _synth(["--out", "w", "--frames", "1"], tmp_path)
    _one_error_line(r, f"{tmp_path / 'w'}: No space left on device: free space there", "nothing was kept")
    assert calls and sorted(os.listdir(tmp_path)) == []                  # no .w.partial left


def test_synth_onto_a_read_only_mount_point(tmp_path, monkeypatch):
    """The final rename fails (EROFS / EBUSY of a mount point): one line naming --out, nothing left, and a
    rerun (the mount writable again) is not refused."""
    from neurocs.synth import world
    real = os.replace

    def replace(src, dst):
        if Path(dst).name == "w" and Path(src).name == ".w.partial":
            raise OSError(errno.EROFS, "Read-only file system", str(dst))
        return real(src, dst)
    monkeypatch.setattr(world.os, "replace", replace)
    _one_error_line(_synth(["--out", "w", "--frames", "1"], tmp_path), f"{tmp_path / 'w'}: Read-only file system",
                    "choose a writable folder")
    assert sorted(os.listdir(tmp_path)) == []
    monkeypatch.setattr(world.os, "replace", real)
    r = _synth(["--out", "w", "--frames", "1"], tmp_path)
    assert r.exit_code == 0, r.output
    assert sorted(os.listdir(tmp_path / "w")) == ["ImageSets", "detections", "exact", "training", "world.json"]


def test_synth_force_replaces_only_its_own_world(tmp_path):
    assert _synth(["--out", "w", "--frames", "1"], tmp_path).exit_code == 0
    _one_error_line(_synth(["--out", "w", "--frames", "1"], tmp_path), "already holds a world", "--force")
    r = _synth(["--out", "w", "--frames", "1", "--seed", "4", "--force"], tmp_path)
    assert r.exit_code == 0 and json.loads((tmp_path / "w" / "world.json").read_text())["config"]["seed"] == 4
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "mine.txt").write_text("keep")
    _one_error_line(_synth(["--out", "x", "--frames", "1", "--force"], tmp_path), "not a synthetic world")
    assert (tmp_path / "x" / "mine.txt").read_text() == "keep"


def test_synth_streams_frames_with_bounded_memory(tmp_path, monkeypatch):
    """Frames are written as they come: the frames' KINS records are not held (a world of 1,000 frames whose
    records total ~18 MB as Python objects peaks far below that), and frame i is done before i + 1 starts."""
    from neurocs.synth import world
    cfg = dataclasses.replace(load_config(None).synth, frames=1000, workers=1)
    runs = np.full(500, 931)
    runs[-1] = 375 * 1242 - 931 * 499
    done = []

    def fake(args):
        _, i, _ = args
        assert done == list(range(i))          # streamed in order, one at a time
        done.append(i)
        rle = {"counts": [int(x) for x in runs], "size": [375, 1242]}     # 500 runs, new objects: ~18 kB
        return world.FrameResult(f"{i:06d}", [(0, [1.0, 2.0, 3.0, 4.0], rle, rle, 0, "Car")], 1, 1, 10, 100)
    monkeypatch.setattr(world, "_worker", fake)
    part = tmp_path / "p"
    (part / "training").mkdir(parents=True)
    tracemalloc.start()
    counts, rays, train, val = world._write_frames(cfg, part, progress=False)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert counts["frames"] == 1000 and counts["cars"] == 1000 and rays == 100000
    assert peak < 8e6, f"peak {peak / 1e6:.1f} MB"
    print(f"streaming 1,000 frames: peak {peak / 1e6:.1f} MB (traced)")
    data = json.loads((part / "training" / "kins" / "instances.json").read_text())
    assert len(data["images"]) == 1000 and len(data["annotations"]) == 1000
    assert not (part / ".kins-frames.jsonl").exists()


# ------------------------------------------------------------------------------------------ 6. stage faults

def test_atomic_writes_name_the_file_on_a_full_disk(tmp_path, monkeypatch):
    import torch
    from neurocs.utils.atomic import atomic_torch_save, atomic_write_text
    target = tmp_path / "runs" / "checkpoint.pt"

    def torch_full(obj, f):
        Path(f).write_bytes(b"half")
        raise RuntimeError("[enforce fail at inline_container.cc:603] . PytorchStreamWriter failed writing file "
                           "data/0: file write failed")
    monkeypatch.setattr(torch, "save", torch_full)
    with pytest.raises(OSError) as e:
        atomic_torch_save({"x": 1}, target)
    assert e.value.filename == str(target) and not target.exists() and os.listdir(target.parent) == []

    def write_full(self, text):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(Path, "write_text", write_full)
    with pytest.raises(OSError) as e:
        atomic_write_text(tmp_path / "m.json", "{}")
    assert e.value.filename == str(tmp_path / "m.json") and e.value.errno == errno.ENOSPC


def test_cli_names_path_and_fix_for_os_errors():
    from neurocs.utils.errors import os_error_message
    assert os_error_message(OSError(errno.ENOSPC, "No space left on device", "/r/x.pt")) == (
        "/r/x.pt: No space left on device: free space there (or write elsewhere) and run again")
    assert os_error_message(OSError(errno.EROFS, "Read-only file system", "/m")) == (
        "/m: Read-only file system: choose a writable folder")


@pytest.fixture(scope="module")
def tiny2(tmp_path_factory):
    """Arguments of a two-frame tiny run whose world is generated once (a few seconds)."""
    tmp = tmp_path_factory.mktemp("faults")
    args = ["--config", str(REPO / "configs" / "tiny.yaml"), "--set", f"run.runs_dir={tmp / 'runs'}",
            "--set", f"dataset.root={tmp / 'data'}", "--set", "run.progress=false", "--set", "synth.frames=3",
            "--set", "synth.workers=1", "--set", "stage1.steps=2", "--set", "stage1.checkpoint_every=1",
            "--set", "stage1.eval_instances=1", "--set", "stage1.preview_instances=1",
            "--set", "stage1.mesh_instances=0"]
    from neurocs.run.pipeline import prepare_data
    from neurocs.run.config import load_config as lc
    prepare_data(lc(args[1], [a for a in args[3::2]]), progress=False)
    return tmp, args


def test_full_disk_while_a_checkpoint_is_written(tiny2, monkeypatch):
    import torch
    tmp, args = tiny2
    real = torch.save

    def full(obj, f, *a, **k):
        if "checkpoint" in str(f):
            raise RuntimeError("PytorchStreamWriter failed writing file data/0: file write failed")
        return real(obj, f, *a, **k)
    monkeypatch.setattr(torch, "save", full)
    line = _one_error_line(_cli(args + ["run", "--stages", "1"]), "checkpoint.pt: ", "(torch.save failed)")
    assert ".tmp" not in line
    monkeypatch.setattr(torch, "save", real)
    st = _cli(args + ["status"]).output
    assert "stage1_shape" in st and "partial" in st.split("stage1_shape")[1].splitlines()[0]   # not trusted


def test_half_written_checkpoint_is_one_line(tiny2):
    tmp, args = tiny2
    parts = list((tmp / "runs" / "tiny" / "stage1_shape").glob(".*.partial"))
    if not parts:                                  # the full-disk test may not have run first
        from neurocs.run.pipeline import discover_stages, stage_keys, data_identity, detections_identity
        cfg = load_config(args[1], args[3::2])
        key = stage_keys(cfg, discover_stages(), data_identity(cfg), detections_identity(cfg))["stage1_shape"]
        parts = [tmp / "runs" / "tiny" / "stage1_shape" / f".{key}.partial"]
        parts[0].mkdir(parents=True)
    ck = parts[0] / "checkpoint.pt"
    ck.write_bytes(b"PK\x03\x04 half a zip")
    _one_error_line(_cli(args + ["run", "--stages", "1"]), f"{ck}: unreadable resumable checkpoint",
                    "delete it (the stage then starts over) or run the stage with --force")
    r = _cli(args + ["run", "--stages", "1", "--force"])
    assert r.exit_code == 0, r.output


# ------------------------------------------------------------------------------------------ 7. ~ in paths

def test_tilde_in_every_path_option(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    (tmp_path / "c.yaml").write_text("stage3:\n  epochs: 3\n")
    for args in (["--config", "~/c.yaml", "config"], ["config", "--config", "~/c.yaml"]):
        r = _cli(args)
        assert r.exit_code == 0 and "epochs: 3" in r.output, r.output
    _eval_set(tmp_path, (D / "clean_result.txt").read_text(), n=1)
    (tmp_path / "split.txt").write_text("000000\n")
    r = _cli(["eval", "--labels", "~/label_2", "--results", "~/res", "--split", "~/split.txt", "--json", "~/ap.json"])
    assert r.exit_code == 0 and (tmp_path / "ap.json").is_file(), r.output
    r = _cli(["synth", "--set", "synth.workers=1", "--out", "~/w", "--frames", "1"], tmp_path / "label_2")
    assert r.exit_code == 0 and (tmp_path / "w" / "world.json").is_file(), r.output
    _label_h5(tmp_path / "labels_train.h5")
    r = _cli(["inspect", "~/labels_train.h5", "--out", "~/ply"])
    assert r.exit_code == 0 and (tmp_path / "ply" / "labels_train_inst0.ply").is_file(), r.output
