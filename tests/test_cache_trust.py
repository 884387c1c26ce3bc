"""The cache trusts only what it has verified (issue 24 items 1-2; issue 27 item 6 for these inputs).

* every input file a stage reads is in its key: on a KITTI root (the real fixture, copied) an edited label,
  calibration, image, mask, Lidar or depth file of a split the stage reads, a replaced KINS json, an edited
  split list, new detections (a file or another folder) or pretrained weights change exactly the keys of the
  stages that read them, and ``status`` names the input;
* every published file is recorded with its size and SHA-256: a truncated file makes the stage ``corrupt``
  in ``status`` and stops ``run`` with the file and the fix; an altered file of the same size is caught when
  a later stage loads it; a manifest without the records is ``unverified`` and made again.
"""
import dataclasses
import json
import os
import shutil
from pathlib import Path

import pytest

from neurocs.run.config import load_config
from neurocs.data.kins import write_kins_json
from neurocs.run.pipeline import (DataSource, PipelineError, data_identity, detections_identity, discover_stages,
                              pipeline_status, prepare_data, run_pipeline, stage_data_inputs, stage_keys)

S1, S2, S3, S4 = "stage1_shape", "stage2_labels", "stage3_student", "stage4_localize"
ALL = {S1, S2, S3, S4}


@pytest.fixture
def kroot(kitti_fixture, tmp_path) -> Path:
    """A KITTI root: the fixture's 3 frames (train 000000 000001, val 000002), instance PNGs, a KINS json,
    depth PNGs, detections. Images and Lidar are linked (read-only), the rest copied (the tests edit them)."""
    root = tmp_path / "kitti"
    tr = root / "training"
    tr.mkdir(parents=True)
    for d in ("image_2", "velodyne"):
        (tr / d).mkdir()
        for f in (kitti_fixture / "training" / d).iterdir():
            (tr / d / f.name).symlink_to(f)
    for d in ("label_2", "calib"):
        shutil.copytree(kitti_fixture / "training" / d, tr / d)
    for d in ("instance_2", "depth_dense"):
        (tr / d).mkdir()
        for i in range(3):
            (tr / d / f"{i:06d}.png").write_bytes(b"png %d" % i)
    write_kins_json(tr / "kins" / "instances.json", [])
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "train.txt").write_text("000000\n000001\n")
    (root / "ImageSets" / "val.txt").write_text("000002\n")
    for sp in ("train", "val"):
        (root / "detections" / sp).mkdir(parents=True)
        (root / "detections" / sp / "000002.txt").write_text("Car 0 0 0 1 1 2 2 1.5 1.6 3.9 1 1.7 10 0 0.9\n")
    return root


def _cfg(root, tmp, *over):
    return load_config(None, [f"run.runs_dir={tmp / 'runs'}", "dataset.kind=kitti", f"dataset.root={root}",
                              "run.device=cpu", *over])


def _keys(cfg):
    st = discover_stages()
    return stage_keys(cfg, st, data_identity(cfg), detections_identity(cfg), stage_data_inputs(cfg, st))


def _touch(path: Path, text: str | None = None):
    """Change a file's bytes (or only its mtime when text is None) the way an editor would."""
    path = Path(path)
    if text is not None:
        if path.is_symlink():
            path.unlink()
        path.write_text(text)
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))


def _edit_label(root, fid):
    p = root / "training" / "label_2" / f"{fid}.txt"
    _touch(p, p.read_text().replace("Car", "Van", 1) if "Car" in p.read_text() else p.read_text() + "\n")


# (what is edited, config overrides, the stages whose key must change)
CASES = [
    ("train label", lambda r: _edit_label(r, "000000"), (), ALL),
    ("val label", lambda r: _edit_label(r, "000002"), ("stage2.splits=[train]",), {S3, S4}),
    ("val label, stage 2 labels val", lambda r: _edit_label(r, "000002"), ("stage2.splits=[train,val]",), {S2, S3, S4}),
    ("train calib", lambda r: _touch(r / "training/calib/000001.txt", (r / "training/calib/000001.txt").read_text() + " "),
     (), ALL),
    ("train image", lambda r: _touch(r / "training/image_2/000000.png", "not a png"), (), ALL),
    ("instance PNG", lambda r: _touch(r / "training/instance_2/000001.png", "other"), (), ALL),
    ("KINS json replaced", lambda r: write_kins_json(r / "training/kins/instances.json",
                                                     [{"image_id": 0, "file_name": "000000.png", "height": 375,
                                                       "width": 1242, "masks": []}]),
     ("dataset.instance_format=kins",), ALL),
    ("instance PNG with KINS masks", lambda r: _touch(r / "training/instance_2/000001.png", "other"),
     ("dataset.instance_format=kins",), set()),   # with KINS masks no stage reads instance_2
    ("velodyne, variant M", lambda r: _touch(r / "training/velodyne/000000.bin", "xyz"), (), {S4}),
    ("velodyne, variant ML", lambda r: _touch(r / "training/velodyne/000000.bin", "xyz"), ("stage1.variant=ML",), ALL),
    ("velodyne, lidar labels", lambda r: _touch(r / "training/velodyne/000000.bin", "xyz"),
     ("stage2.label_source=lidar",), {S2, S3, S4}),
    ("depth, variant MC", lambda r: _touch(r / "training/depth_dense/000000.png", "d"), ("stage1.variant=MC",), ALL),
    ("depth, variant M", lambda r: _touch(r / "training/depth_dense/000000.png", "d"), (), {S4}),
    ("depth, completion labels", lambda r: _touch(r / "training/depth_dense/000000.png", "d"),
     ("stage2.label_source=completion",), {S2, S3, S4}),
    ("train split list", lambda r: _touch(r / "ImageSets/train.txt", "000000\n"), (), ALL),
    ("a label's mtime only", lambda r: _touch(r / "training/label_2/000001.txt"), (), ALL),
    ("a new train frame file", lambda r: (r / "training/label_2/000003.txt").write_text(""), (), {S4}),
    ("detections edited", lambda r: _touch(r / "detections/val/000002.txt", "Car 0 0 0 1 1 2 2 1 1 1 1 1 9 0 .5\n"),
     (), {S4}),
    ("detections: a new file", lambda r: (r / "detections/val/000001.txt").write_text(""), (), {S4}),
]


@pytest.mark.parametrize("what, edit, over, changed", CASES, ids=[c[0] for c in CASES])
def test_every_input_file_is_in_the_keys_of_the_stages_that_read_it(kroot, tmp_path, what, edit, over, changed):
    cfg = _cfg(kroot, tmp_path, *over)
    before = _keys(cfg)
    edit(kroot)
    after = _keys(cfg)
    assert {s for s in before if before[s] != after[s]} == changed, what


def test_detections_folder_and_weights_change_only_their_stages(kroot, tmp_path):
    cfg = _cfg(kroot, tmp_path)
    base = _keys(cfg)
    other = tmp_path / "did_m3d"
    shutil.copytree(kroot / "detections", other)
    moved = _keys(_cfg(kroot, tmp_path, f"dataset.detections={other}"))      # the same files, another folder
    assert {s for s in base if base[s] != moved[s]} == {S4}
    w = tmp_path / "resnet.pth"
    w.write_bytes(b"weights")
    a = _keys(_cfg(kroot, tmp_path, f"stage3.pretrained={w}"))
    _touch(w, "other weights")
    b = _keys(_cfg(kroot, tmp_path, f"stage3.pretrained={w}"))
    assert {s for s in a if a[s] != b[s]} == {S3, S4}


def test_synthetic_keys_ignore_an_explicit_detections_path(tmp_path):
    """On the synthetic world the detections path is keyed by stage 4 alone (the default keys are unchanged)."""
    base = load_config(None, [f"run.runs_dir={tmp_path}"])
    det = tmp_path / "dets"
    (det / "val").mkdir(parents=True)
    st = discover_stages()

    def keys(cfg):
        return stage_keys(cfg, st, data_identity(cfg), detections_identity(cfg), stage_data_inputs(cfg, st))
    a, b = keys(base), keys(load_config(None, [f"run.runs_dir={tmp_path}", f"dataset.detections={det}"]))
    assert [s for s in a if a[s] != b[s]] == [S4]
    assert stage_data_inputs(base, st) == {s: {} for s in st}   # the world's identity names its frames


# ------------------------------------------------------------------------------------------ status and run

def _stub_stages(calls):
    """The registered stages' keys and data_reads, with a run that writes one small file (and reads no input
    path: no input check)."""
    def make(spec):
        def run(ctx):
            calls.append(spec.name)
            up = "".join((ctx.inputs[i] / "out.bin").read_text() for i in ctx.inputs)
            (ctx.work_dir / "out.bin").write_text(up + spec.name + "\n")
            (ctx.work_dir / "sub").mkdir(exist_ok=True)
            (ctx.work_dir / "sub" / "model.pt").write_bytes(b"\x00" * 1000)
            return {}
        return dataclasses.replace(spec, run=run, check_inputs=None)
    return {n: make(s) for n, s in discover_stages().items()}


def _status(cfg, stages):
    return {s.name: (s.state, s.detail) for s in pipeline_status(cfg, stages)}


def test_status_names_the_input_that_changed(kroot, tmp_path):
    cfg = _cfg(kroot, tmp_path, "dataset.instance_format=kins")
    calls = []
    stages = _stub_stages(calls)
    run_pipeline(cfg, "all", stages=stages, log=lambda s: None)
    assert calls == [S1, S2, S3, S4]
    assert {s: v[0] for s, v in _status(cfg, stages).items()} == dict.fromkeys(ALL, "fresh")
    man = json.loads((tmp_path / "runs" / "synthetic" / S1).glob("*/manifest.json").__next__().read_text())
    assert "label_2 (train)" in man["data_inputs"] and "kins/instances.json" in man["data_inputs"]
    _edit_label(kroot, "000001")
    st = _status(cfg, stages)
    assert {s: v[0] for s, v in st.items()} == dict.fromkeys(ALL, "stale")
    assert "input label_2 (train)" in st[S1][1] and "input label_2 (val)" not in st[S1][1]
    assert "upstream stage1_shape" in st[S2][1]
    calls.clear()
    run_pipeline(cfg, "all", stages=stages, log=lambda s: None)             # the edited label re-runs all
    assert calls == [S1, S2, S3, S4]
    write_kins_json(kroot / "training/kins/instances.json", [{"image_id": 1, "file_name": "000001.png",
                                                               "height": 375, "width": 1242, "masks": []}])
    assert "input kins/instances.json" in _status(cfg, stages)[S1][1]
    run_pipeline(cfg, "all", stages=stages, log=lambda s: None)
    (kroot / "detections" / "val" / "000000.txt").write_text("")             # a new detection file
    st = _status(cfg, stages)
    assert [st[s][0] for s in (S1, S2, S3, S4)] == ["fresh", "fresh", "fresh", "stale"]
    assert "detections" in st[S4][1]
    calls.clear()
    run_pipeline(cfg, "all", stages=stages, log=lambda s: None)
    assert calls == [S4]


@pytest.fixture
def published(tmp_path):
    """The four stub stages run on a stand-in data source: (cfg, stages, data, calls, {stage: artifact})."""
    cfg = load_config(None, [f"run.runs_dir={tmp_path / 'runs'}", "run.num_threads=0", "run.device=cpu"])
    data = DataSource(root=tmp_path, detections=tmp_path, identity="data0", synthetic=False,
                      detections_identity=detections_identity(cfg))
    calls = []
    stages = _stub_stages(calls)
    recs = run_pipeline(cfg, "all", stages=stages, data=data, log=lambda s: None)
    calls.clear()
    return cfg, stages, data, calls, {r.name: r.path for r in recs}


def _st(cfg, stages):
    return {s.name: (s.state, s.detail) for s in pipeline_status(cfg, stages, identity="data0")}


def test_manifest_records_every_file(published):
    cfg, stages, data, calls, art = published
    man = json.loads((art[S3] / "manifest.json").read_text())
    assert set(man["files"]) == {"out.bin", "sub/model.pt", "config.yaml"}
    assert man["files"]["sub/model.pt"]["size"] == 1000 and len(man["files"]["sub/model.pt"]["sha256"]) == 64
    assert man["size_bytes"] == sum(r["size"] for r in man["files"].values())


def test_truncated_file_is_corrupt_and_never_used(published):
    cfg, stages, data, calls, art = published
    model = art[S3] / "sub" / "model.pt"
    model.write_bytes(b"\x00" * 10)                       # cut, manifest kept
    st = _st(cfg, stages)
    assert st[S3][0] == "corrupt" and str(model) in st[S3][1] and "run --stages 3 --force" in st[S3][1]
    assert st[S4][0] == "fresh"
    with pytest.raises(PipelineError, match=r"model.pt: 10 bytes, the manifest records 1000.*--stages 3 --force"):
        run_pipeline(cfg, "all", stages=stages, data=data, log=lambda s: None)
    assert calls == []                                    # refused before anything ran
    with pytest.raises(PipelineError, match=r"model.pt: 10 bytes.*--stages 3 --force"):
        run_pipeline(cfg, "4", force=True, stages=stages, data=data, log=lambda s: None)   # stage 4 loads it
    assert calls == []
    run_pipeline(cfg, "3", force=True, stages=stages, data=data, log=lambda s: None)       # the fix it names
    assert calls == [S3] and _st(cfg, stages)[S3][0] == "fresh"


def test_altered_file_of_the_same_size_is_caught_when_loaded(published):
    cfg, stages, data, calls, art = published
    out = art[S2] / "out.bin"
    out.write_text(out.read_text().upper())               # same size, other bytes
    assert _st(cfg, stages)[S2][0] == "fresh"             # status checks sizes only (cheap)
    with pytest.raises(PipelineError, match=r"out.bin: its SHA-256 differs from the manifest's.*--stages 2 --force"):
        run_pipeline(cfg, "3", force=True, stages=stages, data=data, log=lambda s: None)
    assert calls == []


def test_missing_file_and_damaged_manifest(published):
    cfg, stages, data, calls, art = published
    (art[S1] / "out.bin").unlink()
    assert _st(cfg, stages)[S1] == ("corrupt", f"{art[S1] / 'out.bin'}: missing (the manifest records 13 bytes); the "
                                   "artifact is damaged and is not used: make it again with `neurocs-pipeline run "
                                   "--stages 1 --force`")
    (art[S2] / "manifest.json").write_text("{not json")
    st = _st(cfg, stages)
    assert st[S2][0] == "corrupt" and "manifest.json: unreadable manifest" in st[S2][1]


def test_manifest_without_file_records_is_unverified_and_made_again(published):
    cfg, stages, data, calls, art = published
    m = art[S2] / "manifest.json"
    man = json.loads(m.read_text())
    del man["files"]                                       # as an older version wrote it
    m.write_text(json.dumps(man))
    assert _st(cfg, stages)[S2][0] == "unverified"
    with pytest.raises(PipelineError, match="made before artifacts recorded checksums: run `neurocs-pipeline run --stages 2`"):
        run_pipeline(cfg, "3", force=True, stages=stages, data=data, log=lambda s: None)
    run_pipeline(cfg, "all", stages=stages, data=data, log=lambda s: None)
    assert calls == [S2]                                  # made again; its key (and those below) unchanged
    assert [v[0] for v in _st(cfg, stages).values()] == ["fresh"] * 4


def test_failed_manifest_write_leaves_the_work_resumable(published, monkeypatch):
    import errno
    from neurocs.run import cache
    cfg, stages, data, calls, art = published

    def full(path, text):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))
    monkeypatch.setattr(cache, "atomic_write_text", lambda p, t: full(p, t) if p.name == "manifest.json" else
                        Path(p).write_text(t))
    with pytest.raises(OSError, match="No space left"):
        run_pipeline(cfg, "1", force=True, stages=stages, data=data, log=lambda s: None)
    assert not art[S1].exists() and (art[S1].parent / f".{art[S1].name}.partial" / "out.bin").is_file()


def test_real_stage_loaders_name_a_truncated_model(tmp_path):
    import torch
    from neurocs.utils.errors import DamagedFileError
    from stage1_shape.checkpoint import load_shape_model
    from stage3_student.model import load_student
    p = tmp_path / "model.pt"
    torch.save({"kwargs": {}, "state_dict": {}, "meta": {}}, p)
    p.write_bytes(p.read_bytes()[:100])
    for load, n in ((load_student, 3), (load_shape_model, 1)):
        with pytest.raises(DamagedFileError, match=rf"model.pt: not a readable .*--stages {n} --force"):
            load(p)


def test_world_json_must_name_its_folder(tmp_path):
    cfg = load_config(None, [f"dataset.root={tmp_path}", "synth.frames=1", "synth.workers=1"])
    ident = data_identity(cfg)
    (tmp_path / ident).mkdir()
    (tmp_path / ident / "world.json").write_text(json.dumps({"identity": "another"}))
    with pytest.raises(PipelineError, match="world.json: records the world 'another'"):
        prepare_data(cfg, progress=False)
