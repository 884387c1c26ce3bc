"""The cached pipeline frame: stages, their keys, and running what is stale.

A stage is a :class:`StageSpec` (found through the ``neurocs.stages`` entry points, so the core imports
no stage). Its key hashes its own config section, the keys of the artifacts it reads, the dataset's
identity, the fingerprints of the input files it reads (:mod:`neurocs.run.fingerprint`) and, for a stage that
reads them, the detections' identity; an unchanged stage is skipped, a changed one re-runs together with
everything downstream. A published artifact is used only while its files match its manifest
(:meth:`neurocs.run.cache.ArtifactRef.check_files`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import resource
import sys
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Callable

from neurocs.train import collective as D
from neurocs.run.cache import ArtifactRef, ArtifactStore
from neurocs.train.collective import Shard
from neurocs.run.config import PipelineConfig, config_hash, dump_config, to_plain
from neurocs.run.fingerprint import data_fingerprints, detections_fingerprint
# the stage contract lives in the leaf module neurocs.run.stage; re-exported for callers of neurocs.run.pipeline
from neurocs.run.stage import DataSource, PipelineError, StageContext, StageSpec  # noqa: F401

def discover_stages() -> dict[str, StageSpec]:
    """Stages registered under the ``neurocs.stages`` entry point group, by name."""
    out: dict[str, StageSpec] = {}
    for ep in metadata.entry_points(group="neurocs.stages"):
        try:
            spec = ep.load()
        except ImportError as e:
            raise PipelineError(f"stage {ep.name} cannot be loaded ({ep.value}): {e}") from e
        out[spec.name] = spec
    return dict(sorted(out.items(), key=lambda kv: kv[1].number))


def parse_stage_selection(text: str, stages: dict[str, StageSpec]) -> list[str]:
    """'all' | '1' | '2-4' | '1,3' | stage names -> stage names in pipeline order."""
    by_num = {s.number: n for n, s in stages.items()}
    text = text.strip()
    if text == "all":
        return list(stages)
    chosen: set[str] = set()
    for part in text.split(","):
        part = part.strip()
        if part in stages:
            chosen.add(part)
            continue
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if a > b:
                    raise PipelineError(f"--stages {text!r}: {part!r} runs backwards (write {b}-{a})")
                nums = range(a, b + 1)
            else:
                nums = [int(part)]
        except ValueError:
            raise PipelineError(f"--stages {text!r}: cannot read {part!r} (use all, 1, 2-4, 1,3)") from None
        for n in nums:
            if n not in by_num:
                raise PipelineError(f"--stages {text!r}: there is no stage {n} (stages: {sorted(by_num)})")
            chosen.add(by_num[n])
    if not chosen:
        raise PipelineError(f"--stages {text!r}: names no stage (use all, 1, 2-4, 1,3)")
    return [n for n in stages if n in chosen]


def check_inputs(cfg: PipelineConfig, data: "DataSource", names: list[str],
                 stages: dict[str, StageSpec] | None = None) -> None:
    """Before the first stage runs: every input path the stages ``names`` will read exists (a typo in
    dataset.detections must not surface after stages 1-3 have trained). Each stage says what it needs
    (``StageSpec.check_inputs``); raises PipelineError naming each missing path once, in stage order."""
    stages = stages if stages is not None else discover_stages()
    bad: list[str] = []
    for n in names:
        check = stages[n].check_inputs
        bad += [line for line in (check(cfg, data) if check is not None else ()) if line not in bad]
    if len(bad) == 1:
        raise PipelineError(f"{bad[0]} (checked before the first stage: nothing was run)")
    if bad:
        raise PipelineError("input paths of the planned stages are missing, nothing was run:\n  " + "\n  ".join(bad))


def resolve_device(name: str) -> str:
    import torch
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise PipelineError("run.device = cuda but torch.cuda.is_available() is False")
    return name


def keyed_dataset(cfg: PipelineConfig):
    """The dataset section as every key hashes it: without ``dataset.detections`` (the detections have an
    identity of their own, in the keys of the stages that read them only)."""
    return dataclasses.replace(cfg.dataset, detections="")


def kitti_identity(root: Path, cfg: PipelineConfig) -> str:
    """Identity of a real KITTI root: its path, the split files' contents and the dataset section (the files
    each stage reads are fingerprinted apart: :func:`stage_data_inputs`)."""
    h = hashlib.sha256(str(root.resolve()).encode())
    for split in (cfg.dataset.train_split, cfg.dataset.val_split):
        f = root / "ImageSets" / f"{split}.txt"
        h.update(f.read_bytes() if f.exists() else b"-")
    h.update(json.dumps(to_plain(keyed_dataset(cfg)), sort_keys=True).encode())
    return h.hexdigest()[:12]


def _check_world_file(root: Path, ident: str) -> None:
    """The synthetic world's world.json is readable and records the identity its folder is named by."""
    f = root / "world.json"
    try:
        rec = json.loads(f.read_text()).get("identity")
    except (OSError, ValueError, AttributeError) as e:
        raise PipelineError(f"{f}: unreadable ({e}); the world is damaged: remove {root} and run again "
                            f"(it is generated anew)") from None
    if rec != ident:
        raise PipelineError(f"{f}: records the world {rec!r}, its folder is named {ident!r}: this is not the world "
                            f"of this config; remove {root} and run again (it is generated anew)")


def prepare_data(cfg: PipelineConfig, generate: bool = True, progress: bool = True) -> DataSource:
    """Resolve the data; for the synthetic world, generate it when it does not exist yet."""
    ds = cfg.dataset
    if ds.kind == "synthetic":
        from neurocs.synth import generate_world, world_identity
        ident = world_identity(cfg.synth)
        root = Path(ds.root) / ident
        if not (root / "world.json").is_file():
            if not generate:
                raise PipelineError(f"synthetic world {root} does not exist yet (neurocs-pipeline run or synth creates it)")
            print(f"[data] generating the synthetic world {root} ({cfg.synth.frames} frames)", file=sys.stderr)
            generate_world(cfg.synth, root, progress=progress)
        _check_world_file(root, ident)
        if ds.detections:
            det = Path(ds.detections)
        else:                   # this detector config's results: the world's own, or simulated now beside them
            from neurocs.synth import ensure_detections
            det = ensure_detections(cfg.synth, root)
        return DataSource(root=root, detections=det, identity=ident, synthetic=True,
                          detections_identity=detections_identity(cfg))
    root = Path(ds.root)
    if not (root / "training").is_dir():
        raise PipelineError(f"dataset.root = {root}: no training/ folder (expected a KITTI object root)")
    det = Path(ds.detections) if ds.detections else root / "detections"
    return DataSource(root=root, detections=det, identity=kitti_identity(root, cfg), synthetic=False,
                      detections_identity=detections_identity(cfg))


def stage_data_inputs(cfg: PipelineConfig, stages: dict[str, StageSpec], root=None) -> dict[str, dict[str, str]]:
    """{stage: {input name: fingerprint}} of the input files each stage reads (its ``data_reads``): on a
    KITTI root the frame files of its splits, the split lists and the KINS json; everywhere the other files
    it names (e.g. pretrained weights). The synthetic world's frames are named by its identity instead."""
    root = Path(root if root is not None else cfg.dataset.root)
    kitti = cfg.dataset.kind == "kitti"
    memo: dict = {}
    out: dict[str, dict[str, str]] = {}
    for name, spec in stages.items():
        reads = spec.data_reads(cfg) if spec.data_reads is not None else None
        if not kitti and (reads is None or not any(reads.files)):
            out[name] = {}
            continue
        out[name] = data_fingerprints(root, cfg.dataset, reads, memo, frames=kitti)
    return out


def stage_keys(cfg: PipelineConfig, stages: dict[str, StageSpec], ident: str,
               det_ident: str = "", data_inputs: dict[str, dict[str, str]] | None = None) -> dict[str, str]:
    """Key of every stage: hash(stage name, its section, the keys of its inputs, the data, run.seed); a stage
    that reads the base detector's results (``reads_detections``) also hashes their identity ``det_ident``,
    so new detections re-run only the stages that read them; ``data_inputs`` (:func:`stage_data_inputs`)
    adds the fingerprints of the input files each stage reads."""
    keys: dict[str, str] = {}
    for name, spec in stages.items():
        ins = spec.inputs(cfg)
        for i in ins:
            if i not in keys:
                raise PipelineError(f"stage {name} reads {i}, which is not an earlier stage")
        data = f"{ident}|detections:{det_ident}" if spec.reads_detections else ident
        parts = [name, getattr(cfg, spec.section), {i: keys[i] for i in ins}, data, keyed_dataset(cfg), cfg.run.seed]
        files = (data_inputs or {}).get(name)
        if files:
            parts.append(files)
        keys[name] = config_hash(*parts)
    return keys


@dataclass
class StageStatus:
    name: str
    key: str
    state: str          # fresh | stale | missing | partial
    created: str = ""
    detail: str = ""


def data_identity(cfg: PipelineConfig) -> str:
    """The dataset identity without generating anything."""
    if cfg.dataset.kind == "synthetic":
        from neurocs.synth import world_identity
        return world_identity(cfg.synth)
    return kitti_identity(Path(cfg.dataset.root), cfg)


def detections_identity(cfg: PipelineConfig) -> str:
    """Identity of the base detector's results, without simulating anything: on the synthetic world with
    its own simulated detector, the detector's identity (its config and the world); otherwise the
    fingerprint of the folder (``dataset.detections``, or ``<root>/detections`` on a KITTI root): its path
    and every file in it."""
    ds = cfg.dataset
    if ds.kind == "synthetic" and not ds.detections:
        from neurocs.synth import detector_identity
        return detector_identity(cfg.synth)
    return detections_fingerprint(Path(ds.detections) if ds.detections else Path(ds.root) / "detections")


def damaged_message(problem: str, number: int) -> str:
    """A damaged artifact's line: what is wrong (naming the file) and the fix."""
    return (f"{problem}; the artifact is damaged and is not used: make it again with "
            f"`neurocs-pipeline run --stages {number} --force`")


def _what_changed(cfg: PipelineConfig, spec: StageSpec, old, keys: dict[str, str], ident: str, det_ident: str,
                  data_inputs: dict[str, str]) -> str:
    """What differs between the stage's newest other artifact ``old`` and what the stage would read now."""
    try:
        m = old.manifest()
    except Exception:  # noqa: BLE001 -- a detail line never fails status
        return f"config or inputs changed since {old.key}"
    changed: list[str] = []
    was = m.get("data_inputs")
    if isinstance(was, dict):
        names = sorted(set(was) | set(data_inputs), key=lambda k: (k not in data_inputs, k))
        changed += [f"input {k}" for k in names if was.get(k) != data_inputs.get(k)]
    if spec.reads_detections and "detections_identity" in m and m["detections_identity"] != det_ident:
        changed.append(f"detections ({cfg.dataset.detections or 'the default folder'})")
    if m.get("data_identity") not in (None, ident):
        changed.append("the dataset")
    ups = m.get("inputs") if isinstance(m.get("inputs"), dict) else {}
    changed += [f"upstream {u}" for u in spec.inputs(cfg) if u in ups and ups[u] != keys.get(u)]
    if "seed" in m and m["seed"] != cfg.run.seed:
        changed.append(f"run.seed ({m['seed']} -> {cfg.run.seed})")
    try:
        import yaml
        old_sec = (yaml.safe_load((old.path / "config.yaml").read_text()) or {}).get(spec.section)
        new_sec = to_plain(getattr(cfg, spec.section))
        if isinstance(old_sec, dict):
            diff = [k for k in sorted(set(old_sec) | set(new_sec)) if old_sec.get(k) != new_sec.get(k)]
            changed += [f"{spec.section}.{k}" for k in diff[:4]] + ([f"... ({len(diff) - 4} more)"] if len(diff) > 4 else [])
    except Exception:  # noqa: BLE001
        pass
    return (f"changed since {old.key}: " + ", ".join(changed)) if changed else f"config or inputs changed since {old.key}"


def _created(ref) -> str:
    try:
        return str(ref.manifest().get("created", ""))
    except Exception:  # noqa: BLE001 -- check_files names a damaged manifest
        return ""


def pipeline_status(cfg: PipelineConfig, stages: dict[str, StageSpec] | None = None,
                    identity: str | None = None, root=None) -> list[StageStatus]:
    """Each stage: fresh, stale (with what changed), partial, missing, corrupt (a file differs from its
    manifest: which, and the fix) or unverified (made before manifests recorded their files)."""
    stages = stages if stages is not None else discover_stages()
    ident = identity or data_identity(cfg)
    det_ident = detections_identity(cfg)
    inputs = stage_data_inputs(cfg, stages, root)
    keys = stage_keys(cfg, stages, ident, det_ident, inputs)
    store = ArtifactStore(cfg.run.runs_dir, cfg.run.name)
    out = []
    for name, spec in stages.items():
        ref = store.ref(name, keys[name])
        if ref.is_complete():
            created = _created(ref)
            if not ref.is_verified():
                out.append(StageStatus(name, keys[name], "unverified", created,
                                       "made before artifacts recorded their files' sizes and checksums: "
                                       "`run` makes it again"))
                continue
            problem = ref.check_files()
            state = "corrupt" if problem else "fresh"
            out.append(StageStatus(name, keys[name], state, created,
                                   damaged_message(problem, spec.number) if problem else ""))
        elif ref.partial.exists():
            out.append(StageStatus(name, keys[name], "partial", detail="interrupted run; `run` resumes it"))
        else:
            older = store.other_versions(name, keys[name])
            if older:
                out.append(StageStatus(name, keys[name], "stale", _created(older[-1]),
                                       _what_changed(cfg, spec, older[-1], keys, ident, det_ident, inputs[name])))
            else:
                out.append(StageStatus(name, keys[name], "missing"))
    return out


@dataclass
class StageRunRecord:
    name: str
    key: str
    ran: bool
    seconds: float = 0.0
    metrics: dict = field(default_factory=dict)
    path: Path | None = None


def peak_rss_bytes() -> int:
    """Peak resident memory of this process so far (ru_maxrss is in KiB on Linux)."""
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def resolve_inputs(spec: StageSpec, cfg: PipelineConfig, stages: dict[str, StageSpec], keys: dict[str, str],
                   store: ArtifactStore) -> dict[str, Path]:
    """Published artifact folders of a stage's inputs; a missing one is an error naming the stage to run."""
    inputs: dict[str, Path] = {}
    for up in spec.inputs(cfg):
        up_ref = store.ref(up, keys[up])
        num = stages[up].number
        if not up_ref.is_complete() or not up_ref.is_verified():
            why = "missing or stale" if not up_ref.is_complete() else "made before artifacts recorded checksums"
            raise PipelineError(f"{spec.name} needs {up} (key {up_ref.key}), which is {why}: "
                                f"run `neurocs-pipeline run --stages {num}` first (or --stages {num}-{spec.number})")
        problem = up_ref.check_files(checksums=True)        # what the stage loads is what was published
        if problem:
            raise PipelineError(damaged_message(problem, num))
        inputs[up] = up_ref.path
    return inputs


def usable(ref, spec: StageSpec) -> bool:
    """True when the published artifact ``ref`` can be used as it is (skipped by ``run``); False when it
    must be made (missing, or unverified: made before manifests recorded their files). A damaged one
    (a file's size differs from its manifest) raises a PipelineError naming the file and the fix."""
    if not ref.is_complete() or not ref.is_verified():
        return False
    problem = ref.check_files()
    if problem:
        raise PipelineError(damaged_message(problem, spec.number))
    return True


def _manifest(spec: StageSpec, cfg: PipelineConfig, ref, keys: dict[str, str], inputs, data: DataSource,
              data_inputs: dict[str, dict[str, str]], seconds: float, device: str, metrics) -> dict:
    m = {"stage": spec.name, "key": ref.key, "inputs": {u: keys[u] for u in inputs},
         "data_identity": data.identity, "data_inputs": data_inputs.get(spec.name, {}), "seed": cfg.run.seed,
         "seconds": round(seconds, 3), "peak_rss_bytes": peak_rss_bytes(), "device": device,
         "metrics": metrics or {}}
    if spec.reads_detections:
        m["detections_identity"] = data.detections_identity
    return m


def run_pipeline(cfg: PipelineConfig, selection: str = "all", force: bool = False,
                 stages: dict[str, StageSpec] | None = None, data: DataSource | None = None,
                 log: Callable[[str], None] | None = None, shard: Shard | None = None) -> list[StageRunRecord]:
    """Run the selected stages in order: skip fresh ones (unless force), run stale/missing ones.

    A selected stage whose inputs are neither published nor selected raises a PipelineError naming the
    upstream stage to run. ``shard`` (None = this process does everything): a torchrun rank
    (``Shard(rank, world, group=True)``; see :func:`_run_sharded`) or an independent ``--shard i/n`` part."""
    if shard is not None and shard.distributed:
        return _run_sharded(cfg, selection, force, stages, data, log, shard)
    log = log or (lambda s: print(s, file=sys.stderr))
    stages = stages if stages is not None else discover_stages()
    chosen = parse_stage_selection(selection, stages)
    D.apply_threads(D.process_threads(cfg.run.num_threads, Shard()))
    device = resolve_device(cfg.run.device)
    data = data or prepare_data(cfg, progress=cfg.run.progress)
    data_inputs = stage_data_inputs(cfg, stages, data.root)
    keys = stage_keys(cfg, stages, data.identity, data.detections_identity, data_inputs)
    store = ArtifactStore(cfg.run.runs_dir, cfg.run.name)
    fresh = {n: not force and usable(store.ref(n, keys[n]), stages[n]) for n in chosen}  # raises on a damaged one
    check_inputs(cfg, data, [n for n in chosen if not fresh[n]], stages)
    records: list[StageRunRecord] = []
    for name in chosen:
        spec = stages[name]
        ref = store.ref(name, keys[name])
        if fresh[name]:
            log(f"[{name}] fresh ({ref.key}), skipped")
            records.append(StageRunRecord(name, ref.key, False, metrics=ref.manifest().get("metrics", {}), path=ref.path))
            continue
        if ref.is_complete() and not force:
            log(f"[{name}] {ref.key} was made before artifacts recorded their files' checksums: making it again")
        inputs = resolve_inputs(spec, cfg, stages, keys, store)
        work = store.begin(ref, force=force)
        log(f"[{name}] running ({ref.key}) on {device}")
        t0 = time.time()
        metrics = spec.run(StageContext(cfg=cfg, section=getattr(cfg, spec.section), data=data, inputs=inputs,
                                        work_dir=work, key=ref.key, device=device, progress=cfg.run.progress))
        seconds = time.time() - t0
        manifest = _manifest(spec, cfg, ref, keys, inputs, data, data_inputs, seconds, device, metrics)
        store.publish(ref, manifest, dump_config({spec.section: to_plain(getattr(cfg, spec.section)),
                                                  "dataset": to_plain(cfg.dataset), "data_identity": data.identity}))
        log(f"[{name}] done in {seconds:.1f} s -> {ref.path}")
        records.append(StageRunRecord(name, ref.key, True, seconds, metrics or {}, ref.path))
    return records


def _run_sharded(cfg: PipelineConfig, selection: str, force: bool, stages: dict[str, StageSpec] | None,
                 data: DataSource | None, log: Callable[[str], None] | None, shard: Shard) -> list[StageRunRecord]:
    """run_pipeline for one of several processes.

    Under torchrun (``shard.group``): rank 0 alone prepares the data, decides fresh / stale, creates the work
    folder and publishes (the cache logic of the single-process path, in one place); it broadcasts its plan
    and every rank runs the stage with ``ctx.shard`` (stages with ``scale == "none"`` run on rank 0 only).
    Independent ``--shard i/n`` processes (no group) run the parts of ``scale == "shard"`` stages into the
    shared work folder and publish nothing: a later run without ``--shard`` merges the parts and publishes."""
    main = shard.is_main
    user_log = log or (lambda s: print(s, file=sys.stderr))
    log = user_log if (main or not shard.group) else (lambda s: None)
    stages = stages if stages is not None else discover_stages()
    chosen = parse_stage_selection(selection, stages)
    D.apply_threads(D.process_threads(cfg.run.num_threads, shard))
    device = resolve_device(cfg.run.device)
    if shard.group:
        if main:
            data = data or prepare_data(cfg, progress=cfg.run.progress)
        D.barrier(shard)
        if not main:
            data = data or prepare_data(cfg, generate=False, progress=False)
    else:
        if force:
            raise PipelineError("--force with --shard would delete the other shards' parts; use it without --shard")
        data = data or prepare_data(cfg, progress=cfg.run.progress)
    decides = main or not shard.group
    check_inputs(cfg, data, chosen, stages)  # on every rank (same files, same answer): all stop together
    data_inputs = stage_data_inputs(cfg, stages, data.root) if decides else {}
    keys = stage_keys(cfg, stages, data.identity, data.detections_identity, data_inputs) if decides else {}
    store = ArtifactStore(cfg.run.runs_dir, cfg.run.name)
    records: list[StageRunRecord] = []
    for name in chosen:
        spec = stages[name]
        plan: tuple = ()
        if decides:
            try:
                plan = _plan_stage(cfg, spec, stages, keys, store, force, shard)
            except PipelineError as e:
                plan = ("error", str(e))
        plan = D.broadcast_object(plan, shard)
        if plan[0] == "error":
            raise PipelineError(plan[1])
        if plan[0] == "skip":
            _, key, path, metrics = plan
            log(f"[{name}] fresh ({key}), skipped")
            records.append(StageRunRecord(name, key, False, metrics=metrics, path=Path(path)))
            continue
        _, key, work, inputs = plan
        work, inputs = Path(work), {u: Path(p) for u, p in inputs.items()}
        if spec.scale == "none" and shard.group and not main:
            D.barrier(shard)             # rank 0 runs it alone: wait for its run ...
            D.barrier(shard)             # ... and its publish
            records.append(StageRunRecord(name, key, True, path=store.ref(name, key).path))
            continue
        run_shard = shard if spec.scale in ("ddp", "shard") else Shard()
        log(f"[{name}] running ({key}) on {device}, {'rank' if shard.group else 'shard'} {shard}"
            + (f" of {shard.count} processes" if shard.group else ""))
        t0 = time.time()
        metrics = spec.run(StageContext(cfg=cfg, section=getattr(cfg, spec.section), data=data, inputs=inputs,
                                        work_dir=work, key=key, device=device,
                                        progress=cfg.run.progress and (main or not shard.group), shard=run_shard))
        seconds = time.time() - t0
        if not shard.group:
            log(f"[{name}] shard {shard} written to {work} in {seconds:.1f} s; when every shard is done, run "
                f"`neurocs-pipeline run --stages {spec.number}` (without --shard) to merge and publish")
            records.append(StageRunRecord(name, key, True, seconds, metrics or {}, work))
            continue
        D.barrier(shard)
        ref = store.ref(name, key)
        if main:
            manifest = {**_manifest(spec, cfg, ref, keys, inputs, data, data_inputs, seconds, device, metrics),
                        "processes": shard.count}
            store.publish(ref, manifest, dump_config({spec.section: to_plain(getattr(cfg, spec.section)),
                                                      "dataset": to_plain(cfg.dataset), "data_identity": data.identity}))
            log(f"[{name}] done in {seconds:.1f} s on {shard.count} processes -> {ref.path}")
        D.barrier(shard)
        records.append(StageRunRecord(name, key, True, seconds, metrics or {}, ref.path))
    return records


def _plan_stage(cfg: PipelineConfig, spec: StageSpec, stages: dict[str, StageSpec], keys: dict[str, str],
                store: ArtifactStore, force: bool, shard: Shard) -> tuple:
    """('skip', key, path, metrics) or ('run', key, work folder, {upstream: folder}); raises PipelineError."""
    ref = store.ref(spec.name, keys[spec.name])
    if not force and usable(ref, spec):
        return ("skip", ref.key, str(ref.path), ref.manifest().get("metrics", {}))
    if not shard.group and spec.scale != "shard":
        raise PipelineError(f"{spec.name} cannot run as independent --shard parts (only stages whose frames are "
                            "sharded can); run it under torchrun: neurocs-pipeline run --nproc N (or --print-command)")
    inputs = {k: str(v) for k, v in resolve_inputs(spec, cfg, stages, keys, store).items()}
    if shard.group:
        work = store.begin(ref, force=force)
    else:                       # independent shards share the partial folder: never delete it here
        if ref.path.exists() and not ref.is_complete():
            raise PipelineError(f"{ref.path} exists without a manifest; run once without --shard to clean it up")
        ref.partial.mkdir(parents=True, exist_ok=True)
        work = ref.partial
    return ("run", ref.key, str(work), inputs)
