"""The stage contract (docs/DESIGN.md §3): what a stage is (:class:`StageSpec`), what its ``run`` receives
(:class:`StageContext`, :class:`DataSource`) and the error it raises when it cannot run
(:class:`PipelineError`). A leaf of the core: stages import this, never the pipeline that runs them.

A stage carries what it knows: its config section, its title, the input paths it needs
(``check_inputs``, answered before the first stage of a run starts; the checks of a KITTI-layout root that
several stages share are here: :func:`kitti_root_problems`, :func:`split_file_problems`) and its section
of the run report (``report``, built from :mod:`neurocs.reports.reporting`), so the frame that runs and reports
stages names none of them.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from neurocs.train.collective import Shard

if TYPE_CHECKING:
    from neurocs.run.config import PipelineConfig

__all__ = ["PipelineError", "DataSource", "DataReads", "FRAME_PARTS", "StageContext", "StageSpec",
           "kitti_root_problems", "split_file_problems"]

# what a stage may read of each frame of a KITTI-layout root (neurocs.run.fingerprint maps each to its folder)
FRAME_PARTS = ("image", "label", "calib", "masks", "velodyne", "depth")


class PipelineError(RuntimeError):
    """A stage cannot run (missing input, unknown stage, ...). The message says what to do."""


@dataclass(frozen=True)
class DataSource:
    """Where the stages read data: a KITTI-layout root (synthetic or real) and base-detector results."""
    root: Path              # holds training/{image_2,label_2,calib,...} and ImageSets/
    detections: Path        # holds <split>/NNNNNN.txt result files
    identity: str           # hash that names this data for the cache (images, labels, masks, ...)
    synthetic: bool         # True: <root>/exact/ holds the exact NOCS of the synthetic world
    detections_identity: str = ""   # hash that names the detections (in the keys of stages that read them)


@dataclass(frozen=True)
class DataReads:
    """What a stage reads of the data, for its cache key (:mod:`neurocs.run.fingerprint`): on a KITTI root the
    files of these parts of every frame of these splits; on any root the other ``files``."""
    splits: tuple[str, ...] = ()        # ImageSets names whose frames it reads
    frames: tuple[str, ...] = ()        # parts of each frame it reads (FRAME_PARTS)
    files: tuple[str, ...] = ()         # other input files, e.g. pretrained weights ("" entries ignored)


@dataclass(frozen=True)
class StageContext:
    """What a stage's ``run`` receives."""
    cfg: PipelineConfig                 # the whole resolved config (read-only)
    section: Any                        # the stage's own config section
    data: DataSource
    inputs: dict[str, Path]             # upstream stage name -> its published artifact folder
    work_dir: Path                      # write outputs (and resumable checkpoints) here
    key: str                            # this artifact's key
    device: str                         # "cpu" or "cuda"
    progress: bool                      # show progress bars
    shard: Shard = Shard()              # this process's part of the work (neurocs.train.collective); Shard() = all of it


@dataclass(frozen=True)
class StageSpec:
    name: str                                           # e.g. "stage1_shape"
    number: int                                         # its place in the pipeline (1, 2, ...)
    section: str                                        # config section, e.g. "stage1"
    inputs: Callable[[PipelineConfig], tuple[str, ...]]  # names of upstream stages it reads, given the config
    run: Callable[[StageContext], dict]                 # does the work; returns JSON-able metrics
    title: str = ""         # what it makes; its report section is headed "Stage <number>: <title>"
    reads_detections: bool = False  # its key covers the base detector's results (DataSource.detections_identity)
    data_reads: Callable[[PipelineConfig], DataReads] | None = None  # what it reads of the data; None = every frame file
    scale: str = "none"     # how it runs on several processes: "ddp" (torchrun + DDP), "shard" (parts merged), "none" (rank 0 only)
    # the input paths it needs that are missing, one line each naming the path ([] = all there); asked of every
    # stage a run will execute before the first one starts
    check_inputs: Callable[[PipelineConfig, DataSource], list[str]] | None = None
    # its section of runs/<name>/report.md: neurocs.reports.reporting.SectionInput -> neurocs.reports.reporting.ReportSection
    report: Callable[[Any], Any] | None = None


def kitti_root_problems(cfg: PipelineConfig, data: DataSource, masks: bool = False) -> list[str]:
    """What is missing of the KITTI layout a stage reads frames from: ``training/`` with the image, label and
    calibration folders (and, with ``masks``, the instance masks of ``dataset.instance_format``)."""
    ds, tr = cfg.dataset, Path(data.root) / "training"
    if not tr.is_dir() or not any(tr.iterdir()):
        return [f"{tr}: {'is empty' if tr.is_dir() else 'not found'} (expected image_2/, label_2/, calib/ of a KITTI root)"]
    bad = [f"{tr / sub}: not found (dataset.image_dir = {ds.image_dir!r})" if sub == ds.image_dir else f"{tr / sub}: not found"
           for sub in (ds.image_dir, "label_2", "calib") if not (tr / sub).is_dir()]
    if masks:
        m = tr / (ds.instance_dir if ds.instance_format == "png" else ds.kins_json)
        if not m.exists():
            bad.append(f"{m}: instance masks not found (dataset.instance_format = {ds.instance_format})")
    return bad


def split_file_problems(data: DataSource, splits) -> list[str]:
    """The ImageSets files of ``splits`` (ImageSets names) that do not exist, in name order."""
    files = (Path(data.root) / "ImageSets" / f"{sp}.txt" for sp in sorted(set(splits)))
    return [f"{f}: split file not found" for f in files if not f.is_file()]
