from pathlib import Path

import pytest
import yaml

from neurocs.run.config import ConfigError, PipelineConfig, describe_fields, dump_config, load_config

REPO = Path(__file__).resolve().parents[1]


def test_default_pipeline_yaml_loads_and_resolves_paths():
    cfg = load_config(REPO / "pipeline.yaml")
    assert isinstance(cfg, PipelineConfig)
    assert cfg.dataset.kind == "synthetic"
    assert Path(cfg.run.runs_dir) == REPO / "runs"          # relative to the config file, not the cwd
    assert Path(cfg.dataset.root) == REPO / "data" / "synthetic"


def test_kitti_config_loads():
    cfg = load_config(REPO / "configs" / "kitti.yaml")
    assert cfg.dataset.kind == "kitti" and cfg.stage1.num_bases == 64 and cfg.stage3.backbone == "resnet50"


def test_synthetic_long_config_loads():
    cfg = load_config(REPO / "configs" / "synthetic_long.yaml")
    assert cfg.synth.frames == 600 and cfg.stage3.epochs == 64 and cfg.stage3.bf16 == "auto"
    assert Path(cfg.run.runs_dir) == REPO / "runs"
    # the long config is the default's student trained longer on a larger world: only the epochs (and the
    # validation interval) differ from pipeline.yaml's stage 3
    default = load_config(REPO / "pipeline.yaml").stage3
    differ = {k for k in default.__dataclass_fields__ if getattr(default, k) != getattr(cfg.stage3, k)}
    assert differ == {"epochs", "val_every"}, differ


def test_overrides_and_types(tmp_path):
    cfg = load_config(REPO / "pipeline.yaml", ["stage3.epochs=2", "stage1.levels=[4, 8]", "run.device=cpu"])
    assert cfg.stage3.epochs == 2 and cfg.stage1.levels == (4, 8) and cfg.run.device == "cpu"
    with pytest.raises(ConfigError, match="stage3.epochs: expected an integer"):
        load_config(None, ["stage3.epochs=two"])
    with pytest.raises(ConfigError, match="run.device"):
        load_config(None, ["run.device=tpu"])


def test_unknown_keys_name_the_path(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("stage2:\n  max_sid: 3\n")
    with pytest.raises(ConfigError, match=r"unknown key 'stage2.max_sid'") as e:
        load_config(p)
    assert str(p) in str(e.value)
    with pytest.raises(ConfigError, match=r"unknown key 'synth.detector.nope'"):
        load_config(None, ["synth.detector.nope=1"])


def test_relative_paths_resolve_against_config_folder(tmp_path):
    sub = tmp_path / "cfgs"
    sub.mkdir()
    (sub / "p.yaml").write_text("run:\n  runs_dir: ../out\ndataset:\n  kind: kitti\n  root: kitti\n")
    cfg = load_config(sub / "p.yaml")
    assert Path(cfg.run.runs_dir) == (tmp_path / "out").resolve()
    assert Path(cfg.dataset.root) == (sub / "kitti").resolve()


def test_dump_round_trip_and_docs(tmp_path):
    """dump_config -> YAML file -> load_config gives back the whole config, overrides included."""
    cfg = load_config(REPO / "pipeline.yaml", ["stage3.epochs=7", "stage2.splits=[train, val]", "run.seed=3",
                                               "stage1.levels=[8, 16]"])
    dumped = tmp_path / "dumped.yaml"
    dumped.write_text(dump_config(cfg))
    again = load_config(dumped)
    assert again == cfg
    assert again != load_config(REPO / "pipeline.yaml")      # the overrides survived: the comparison can fail
    rows = describe_fields(PipelineConfig)
    missing = [k for k, d, doc in rows if d and not doc]
    assert not missing, f"fields without documentation: {missing}"
