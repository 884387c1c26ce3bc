"""The cache key as it is today (neurocs/run/pipeline.py, neurocs/run/config.py): what ``kitti_identity`` reads
(the root's path, the train / val split files' contents, the dataset section) and what ``stage_keys``
hashes per stage (its section, its inputs' keys, the data identity, the dataset section, run.seed). Each
input is changed alone and must change the key; settings outside the key must not."""
from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import pytest

from neurocs.run.config import config_hash, load_config
from neurocs.run.pipeline import discover_stages, kitti_identity, stage_keys

STAGES = ("stage1_shape", "stage2_labels", "stage3_student", "stage4_localize")


def _root(tmp: Path, train="000000\n000001\n", val="000002\n000003\n") -> Path:
    (tmp / "ImageSets").mkdir(parents=True, exist_ok=True)
    (tmp / "training").mkdir(exist_ok=True)
    (tmp / "ImageSets" / "train.txt").write_text(train)
    (tmp / "ImageSets" / "val.txt").write_text(val)
    return tmp


def _cfg(root: Path, *extra):
    return load_config(None, [f"dataset.root={root}", "dataset.kind=kitti", *extra])


def test_kitti_identity_reads_both_split_files(tmp_path):
    root = _root(tmp_path / "r")
    cfg = _cfg(root)
    ident = kitti_identity(root, cfg)
    assert ident == kitti_identity(root, _cfg(root)) and len(ident) == 12
    for name in ("train", "val"):
        f = root / "ImageSets" / f"{name}.txt"
        before = f.read_text()
        f.write_text(before + "000009\n")                        # one more frame
        assert kitti_identity(root, cfg) != ident, name
        f.write_text(before.replace("0000", "0001", 1))          # one frame renamed
        assert kitti_identity(root, cfg) != ident, name
        f.write_text("")                                          # emptied ...
        empty = kitti_identity(root, cfg)
        f.unlink()                                                # ... and missing: both differ from each other
        assert len({ident, empty, kitti_identity(root, cfg)}) == 3, name
        f.write_text(before)
        assert kitti_identity(root, cfg) == ident                 # restored: the same identity again
    # another split file under ImageSets (not the train or val split) is not part of the identity
    (root / "ImageSets" / "test.txt").write_text("000010\n")
    assert kitti_identity(root, cfg) == ident


@pytest.mark.xfail(strict=True, reason="kitti_identity hashes the train then the val file's bytes with no "
                                       "separator: a frame moved across the boundary keeps the identity "
                                       "(reported in issue 27's report; the key is being extended for issue 24)")
def test_kitti_identity_sees_a_frame_moved_between_the_splits(tmp_path):
    root = _root(tmp_path / "r", train="000000\n000001\n", val="000002\n000003\n")
    before = kitti_identity(root, _cfg(root))
    _root(root, train="000000\n", val="000001\n000002\n000003\n")     # 000001 moved from train to val
    assert kitti_identity(root, _cfg(root)) != before


def test_kitti_identity_reads_the_dataset_section_and_the_root(tmp_path):
    root = _root(tmp_path / "r")
    ident = kitti_identity(root, _cfg(root))
    for change in ("dataset.classes=[Car, Van]", "dataset.max_frames=2", "dataset.image_dir=image_3"):
        assert kitti_identity(root, _cfg(root, change)) != ident, change
    # the split *names* choose which files are read (and are themselves in the section)
    shutil.copy(root / "ImageSets" / "val.txt", root / "ImageSets" / "minival.txt")
    assert kitti_identity(root, _cfg(root, "dataset.val_split=minival")) != ident
    # another root with the same files: another identity (its path is hashed)
    other = tmp_path / "copy"
    shutil.copytree(root, other)
    assert kitti_identity(other, _cfg(other)) != kitti_identity(root, _cfg(other))
    # settings outside the dataset section are not part of it
    assert kitti_identity(root, _cfg(root, "stage3.epochs=3", "run.seed=5", "run.num_threads=1")) == ident


def _keys(cfg, ident="data0"):
    return stage_keys(cfg, discover_stages(), ident)


def test_stage_keys_follow_each_input():
    cfg = load_config(None, [])
    k = _keys(cfg)
    assert list(k) == list(STAGES) and len(set(k.values())) == 4
    assert _keys(load_config(None, [])) == k                                  # deterministic
    # the data identity and run.seed: every stage
    assert all(a != b for a, b in zip(_keys(cfg, "data1").values(), k.values()))
    assert all(a != b for a, b in zip(_keys(load_config(None, ["run.seed=1"])).values(), k.values()))
    # the dataset section, even where the identity is unchanged (the synthetic world's identity does not read it)
    k_ds = _keys(load_config(None, ["dataset.max_frames=3"]))
    assert all(a != b for a, b in zip(k_ds.values(), k.values()))
    # a stage's own section: that stage and those downstream, not those upstream
    for n, change in enumerate(("stage1.steps=7", "stage2.map_size=16", "stage3.epochs=2", "stage4.num_iter=3")):
        k2 = _keys(load_config(None, [change]))
        assert [k2[s] == k[s] for s in STAGES] == [i < n for i in range(4)], change
    # not in the key: the processes, threads, device, progress, the runs folder and the run's name
    same = load_config(None, ["run.num_threads=1", "run.device=cpu", "run.progress=false", "run.runs_dir=/elsewhere",
                              "run.name=other"])
    assert _keys(same) == k


def test_stage4_key_reads_stage3_only_with_the_student_source():
    st = discover_stages()
    ora = load_config(None, ["stage4.nocs_source=oracle"])
    ora3 = load_config(None, ["stage4.nocs_source=oracle", "stage3.epochs=2"])
    assert stage_keys(ora, st, "d")["stage4_localize"] == stage_keys(ora3, st, "d")["stage4_localize"]
    stu, stu3 = load_config(None, []), load_config(None, ["stage3.epochs=2"])
    assert stage_keys(stu, st, "d")["stage4_localize"] != stage_keys(stu3, st, "d")["stage4_localize"]


def test_config_hash_is_a_hash_of_plain_data():
    cfg = load_config(None, [])
    plain = dataclasses.asdict(cfg.stage3)
    assert config_hash("s", cfg.stage3) == config_hash("s", plain)            # dataclass = its plain data
    assert config_hash({"a": 1, "b": 2}) == config_hash({"b": 2, "a": 1})      # key order is not data
    assert config_hash("s", cfg.stage3) != config_hash("t", cfg.stage3)
    assert config_hash({"a": 1}) != config_hash({"a": 2}) != config_hash({"a": "1"})
    assert config_hash([1, 2]) != config_hash([2, 1])                          # list order is data
    h = config_hash("x")
    assert len(h) == 12 and int(h, 16) >= 0


def test_stage_keys_hash_the_stage_name_and_refuse_a_later_input():
    """Two stages with the same section and no inputs still get their own keys (the name is hashed); a stage
    reading one that is not before it is an error naming both."""
    from neurocs.run.pipeline import PipelineError, StageSpec
    cfg = load_config(None, [])
    run = lambda ctx: {}
    twins = {"a": StageSpec("a", 1, "stage3", lambda c: (), run), "b": StageSpec("b", 2, "stage3", lambda c: (), run)}
    k = stage_keys(cfg, twins, "d")
    assert k["a"] != k["b"]
    backwards = {"a": StageSpec("a", 1, "stage3", lambda c: ("b",), run), "b": StageSpec("b", 2, "stage4", lambda c: (), run)}
    with pytest.raises(PipelineError, match="stage a reads b, which is not an earlier stage"):
        stage_keys(cfg, backwards, "d")


def test_config_hash_takes_paths_as_their_text():
    """Values JSON cannot hold (a Path) are hashed by their text: a key can be built from them."""
    assert config_hash({"root": Path("a/b")}) == config_hash({"root": "a/b"}) != config_hash({"root": "a/c"})
