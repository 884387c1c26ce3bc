"""Typed configuration: one frozen dataclass per stage, composed into :class:`PipelineConfig`.

Loaded from YAML with ``yaml.safe_load``; unknown keys are an error naming the key path; fields whose
metadata says ``path=True`` are resolved against the config file's folder; ``--set a.b=value`` style
overrides are parsed as YAML scalars. Every field is documented by a one-line comment
after it in its dataclass (read back from the source by :func:`describe_fields` for
``neurocs-pipeline config --docs``).
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import re
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import yaml

from neurocs.configs.run import DatasetConfig, RunConfig
from neurocs.configs.stage1 import Stage1Config
from neurocs.configs.stage2 import Stage2Config
from neurocs.configs.stage3 import Stage3Config
from neurocs.configs.stage4 import Stage4Config
from neurocs.configs.synth import SynthConfig


class ConfigError(ValueError):
    """A configuration value or key is wrong. The message names the key path (and the file)."""


@dataclass(frozen=True)
class PipelineConfig:
    run: RunConfig = field(default_factory=RunConfig, metadata={"doc": "run name, folders, device, seed"})
    dataset: DatasetConfig = field(default_factory=DatasetConfig, metadata={"doc": "which data the pipeline reads"})
    synth: SynthConfig = field(default_factory=SynthConfig, metadata={"doc": "the embedded synthetic world (dataset.kind = synthetic)"})
    stage1: Stage1Config = field(default_factory=Stage1Config, metadata={"doc": "stage 1: the deformable latent-grid NeRF"})
    stage2: Stage2Config = field(default_factory=Stage2Config, metadata={"doc": "stage 2: NOCS pseudo labels in HDF5"})
    stage3: Stage3Config = field(default_factory=Stage3Config, metadata={"doc": "stage 3: the crop NOCS student"})
    stage4: Stage4Config = field(default_factory=Stage4Config, metadata={"doc": "stage 4: PnP, score, fusion, results"})


MAX_SYNTH_FRAMES = 1_000_000  # frame ids are 6 digits (000000 .. 999999), as KITTI's

_FLOAT_TEXT = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")

# Ranges checked after loading: key -> (test, what it must be). Keys name the field as in the YAML.
_POS, _NONNEG = (lambda v: v > 0, "must be > 0"), (lambda v: v >= 0, "must be >= 0")
_ATLEAST1 = (lambda v: v >= 1, "must be >= 1")
_NONEMPTY = (lambda v: len(v) > 0, "must not be empty")
_FRACTION = (lambda v: 0 <= v <= 1, "must be in [0, 1]")
RANGES: dict[str, tuple] = {
    "run.name": (lambda v: bool(v.strip()) and "/" not in v, "must be a non-empty name without '/'"),
    "run.num_threads": (lambda v: v >= 0, "must be >= 0 (0 = all cores)"),
    "dataset.classes": _NONEMPTY, "dataset.max_frames": (lambda v: v >= 0, "must be >= 0 (0 = all)"),
    "stage1.levels": (lambda v: len(v) > 0 and min(v) >= 2, "must be a non-empty list of resolutions >= 2"),
    **{f"stage1.{k}": _ATLEAST1 for k in ("feat_dim", "hidden", "encoder_width", "ray_max_side", "n_samples",
                                          "rays_per_instance", "instances_per_batch", "steps", "log_every",
                                          "checkpoint_every", "eval_n_samples")},
    **{f"stage1.{k}": _NONNEG for k in ("num_bases", "mlp_layers", "grid_init_std", "fg_sample_weight",
                                        "boundary_sample_weight", "point_sample_weight", "w_occ", "w_rgb", "w_lidar",
                                        "w_depth", "w_kl", "w_prior", "prior_points", "hq_min_height",
                                        "hq_max_occlusion", "preview_instances", "mesh_instances", "eval_instances")},
    **{f"stage1.{k}": _POS for k in ("lr", "encoder_lr", "lr_final_factor", "box_enlarge", "prior_d")},
    "stage1.crop_size": (lambda v: v >= 8, "must be >= 8"),
    "stage1.mesh_resolution": (lambda v: v >= 2, "must be >= 2"),
    "stage2.splits": _NONEMPTY, "stage2.map_size": (lambda v: v >= 2, "must be >= 2"),
    "stage2.box_enlarge": _POS, "stage2.n_samples": _ATLEAST1, "stage2.batch_instances": _ATLEAST1,
    "stage2.compression_level": (lambda v: 0 <= v <= 9, "must be in 0..9"), "stage2.panels": _NONNEG,
    **{f"stage3.{k}": _ATLEAST1 for k in ("epochs", "batch_size", "decoder_channels", "score_channels", "pnp_stride",
                                          "pnp_proposals", "pnp_iter", "val_every", "score_every")},
    **{f"stage3.{k}": _NONNEG for k in ("weight_decay", "jitter_pos", "jitter_scale", "w_mask", "w_nocs", "w_unc",
                                        "w_score", "size_noise", "num_workers", "prefetch")},
    **{f"stage3.{k}": _POS for k in ("lr", "enlarge", "pnp_huber_delta")},
    "stage3.crop_size": (lambda v: v >= 8, "must be >= 8"),
    "stage3.nocs_bins": (lambda v: v == 0 or 2 <= v <= 256, "must be 0 (regression) or in 2..256"),
    "stage3.warmup_frac": (lambda v: 0 <= v < 1, "must be in [0, 1)"),
    "stage3.holdout_fraction": (lambda v: 0 <= v < 1, "must be in [0, 1)"),
    "stage4.splits": _NONEMPTY, "stage4.fg_threshold": _FRACTION,
    **{f"stage4.{k}": _ATLEAST1 for k in ("max_points", "num_proposals", "points_per_proposal")},
    "stage4.num_iter": _NONNEG, "stage4.huber_delta": _POS, "stage4.pictures": _NONNEG,
    "run.seed": (lambda v: v >= 0, "must be >= 0 (seeds are non-negative integers)"),
    "synth.seed": (lambda v: v >= 0, "must be >= 0 (seeds are non-negative integers)"),
    "synth.frames": (lambda v: 1 <= v <= MAX_SYNTH_FRAMES,
                     f"must be in 1..{MAX_SYNTH_FRAMES:,} (KITTI frame ids have 6 digits)"),
    "synth.workers": _ATLEAST1, "synth.val_fraction": _FRACTION,
}


def check_ranges(cfg: "PipelineConfig") -> None:
    """Raise ConfigError naming every key of :data:`RANGES` whose value is out of range."""
    import operator
    bad = []
    for key, (ok, what) in RANGES.items():
        try:
            v = operator.attrgetter(key)(cfg)
        except AttributeError:  # a field another version does not have
            continue
        if not ok(v):
            bad.append(f"{key} = {to_plain(v)!r}: {what}")
    if bad:
        raise ConfigError("; ".join(bad))


def _type_hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, keypath: str, base_dir: Path | None, is_path: bool) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errs = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, keypath, base_dir, is_path)
            except ConfigError as e:
                errs.append(str(e))
        raise ConfigError(errs[0] if errs else f"{keypath}: bad value {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{keypath}: {value!r} is not one of {list(args)}")
        return value
    if is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{keypath}: expected a mapping, got {type(value).__name__}")
        return build_dataclass(tp, value, keypath, base_dir)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{keypath}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{keypath}[{i}]", base_dir, False) for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{keypath}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{keypath}[{i}]", base_dir, False) for i, (v, a) in enumerate(zip(args, value)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{keypath}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{keypath}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str) and _FLOAT_TEXT.match(value.strip()):
            return float(value)  # 1e-3, 5E-4: numbers in YAML 1.2, strings for PyYAML (YAML 1.1)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{keypath}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{keypath}: expected a string, got {value!r}")
        if is_path and value:
            p = Path(value).expanduser()  # ~/kitti
            if base_dir is not None and not p.is_absolute():
                return str((base_dir / p).resolve())
            return str(p)
        return value
    if tp is Any:
        return value
    raise ConfigError(f"{keypath}: unsupported field type {tp!r}")


def build_dataclass(cls, data: dict, keypath: str = "", base_dir: Path | None = None):
    """Build a frozen dataclass from a mapping; missing keys take defaults, unknown keys are errors."""
    hints = _type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    for k in data:
        if k not in known:
            where = f"{keypath}.{k}" if keypath else k
            raise ConfigError(f"unknown key '{where}' (known keys of {keypath or 'the top level'}: {', '.join(known)})")
    kwargs = {}
    for name, f in known.items():
        kp = f"{keypath}.{name}" if keypath else name
        if name in data:
            kwargs[name] = _coerce(data[name], hints[name], kp, base_dir, bool(f.metadata.get("path")))
        elif is_dataclass(hints[name]) and base_dir is not None:
            kwargs[name] = build_dataclass(hints[name], {}, kp, base_dir)  # its path defaults, resolved
        elif bool(f.metadata.get("path")) and base_dir is not None:
            default = f.default if f.default is not dataclasses.MISSING else None
            if isinstance(default, str):
                kwargs[name] = _coerce(default, hints[name], kp, base_dir, True)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{keypath or 'config'}: {e}") from None


def to_plain(obj) -> Any:
    """Dataclass -> plain dicts/lists (YAML/JSON-safe)."""
    if is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    return obj


def parse_override(text: str) -> tuple[list[str], Any]:
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected KEY.PATH=VALUE")
    key, val = text.split("=", 1)
    try:
        parsed = yaml.safe_load(val) if val != "" else ""
    except yaml.YAMLError as e:
        raise ConfigError(f"override {text!r}: value is not valid YAML: {e}") from None
    return key.strip().split("."), parsed


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    data = copy.deepcopy(data)  # (not a JSON round trip: YAML may hold dates or bytes, refused field by field)
    for ov in overrides:
        keys, val = parse_override(ov)
        d = data
        for k in keys[:-1]:
            nxt = d.setdefault(k, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"override {ov!r}: '{k}' is not a section")
            d = nxt
        d[keys[-1]] = val
    return data


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses a key given twice in one mapping (PyYAML lets the last one win)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: dict = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    hash(key)
                except TypeError:           # an unhashable key: the base class reports it
                    continue
                if key in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"key {key!r} given twice (first on line {seen[key]}); keep one", key_node.start_mark)
                seen[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


def _is_blank_yaml(text: str) -> bool:
    """True when ``text`` holds nothing but blank lines, comments and document markers."""
    for line in text.splitlines():
        s = line.strip()
        if s and not s.startswith("#") and s not in ("---", "..."):
            return False
    return True


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> PipelineConfig:
    """Load ``pipeline.yaml`` (or defaults when path is None) with ``a.b=value`` overrides."""
    data: dict = {}
    base_dir = Path.cwd()
    if path is not None:
        path = Path(path).expanduser()
        if not path.exists():
            raise ConfigError(f"{path}: config file not found")
        if path.is_dir():
            raise ConfigError(f"{path}: is a folder, expected a YAML config file")
        raw = path.read_bytes()
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError as e:
            line = raw[:e.start].count(b"\n") + 1
            raise ConfigError(f"{path}:{line}: byte 0x{raw[e.start]:02x} is not UTF-8 text (is this a YAML config?)") from None
        if _is_blank_yaml(text):
            raise ConfigError(f"{path}: the config is empty (only blank lines or comments); write the settings "
                              f"to change (e.g. 'stage3:\\n  epochs: 2'), or leave --config out to run "
                              f"./pipeline.yaml (or the built-in defaults where there is none)")
        try:
            data = yaml.load(text, Loader=_UniqueKeyLoader)
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
            what = getattr(e, "problem", None) or str(e).splitlines()[0]
            raise ConfigError(f"{where}: not valid YAML: {what}") from None
        if data is None:
            raise ConfigError(f"{path}: the config holds no settings (a YAML null); write the settings to change, "
                              f"or leave --config out")
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: top level must be a mapping")
        base_dir = path.resolve().parent
    data = apply_overrides(data, list(overrides))
    try:
        cfg = build_dataclass(PipelineConfig, data, "", base_dir)
        check_ranges(cfg)
        return cfg
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}" if path else str(e)) from None


def dump_config(cfg) -> str:
    return yaml.safe_dump(to_plain(cfg), sort_keys=False)


def config_hash(*parts: Any) -> str:
    """Stable short hash of plain data (dataclasses are converted)."""
    blob = json.dumps([to_plain(p) for p in parts], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def field_comments(cls) -> dict[str, str]:
    """The trailing ``# comment`` of each field line of a dataclass's source (the field's doc)."""
    import inspect
    import re
    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    out = {}
    for line in src.splitlines():
        m = re.match(r"\s+(\w+)\s*:[^#]*#\s*(.*)$", line)
        if m:
            out.setdefault(m.group(1), m.group(2).strip())
    return out


def describe_fields(cls, prefix: str = "") -> list[tuple[str, str, str]]:
    """(key path, default, doc) for every field, recursively."""
    out = []
    hints = _type_hints(cls)
    docs = field_comments(cls)
    for f in fields(cls):
        kp = f"{prefix}.{f.name}" if prefix else f.name
        tp = hints[f.name]
        if is_dataclass(tp):
            out.append((kp, "", f.metadata.get("doc", docs.get(f.name, ""))))
            out.extend(describe_fields(tp, kp))
        else:
            if f.default is not dataclasses.MISSING:
                d = f.default
            elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
                d = f.default_factory()  # type: ignore[misc]
            else:
                d = None
            out.append((kp, repr(d), f.metadata.get("doc", docs.get(f.name, ""))))
    return out
