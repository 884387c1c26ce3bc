"""Run-level and dataset configuration sections."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class RunConfig:
    name: str = "synthetic"  # run name: artifacts go to <runs_dir>/<name>/<stage>/<key>/
    runs_dir: str = field(default="runs", metadata={"path": True})  # folder of all runs (relative to the config file)
    device: Literal["auto", "cpu", "cuda"] = "auto"  # auto = CUDA when present, else CPU
    seed: int = 0  # global seed for every stage (each stage derives its own generator from it)
    num_threads: int = 2  # CPU threads: torch, numba (PnP), OpenCV; 0 = all cores; shared by a node's torchrun processes
    progress: bool = True  # show tqdm progress bars


@dataclass(frozen=True)
class DatasetConfig:
    kind: Literal["synthetic", "kitti"] = "synthetic"  # synthetic = the embedded world (generated on first use); kitti = a KITTI object root
    root: str = field(default="data/synthetic", metadata={"path": True})  # kitti: the KITTI root (holds training/, ImageSets/); synthetic: folder that holds generated worlds (<root>/<identity>/)
    detections: str = field(default="", metadata={"path": True})  # folder with <split>/NNNNNN.txt base-detector results ("" = <world>/detections for synthetic)
    train_split: str = "train"  # ImageSets/<name>.txt used for training stages 1 and 3 (and labels of stage 2)
    val_split: str = "val"  # ImageSets/<name>.txt used for evaluation in stages 3 and 4
    image_dir: str = "image_2"  # folder under training/ with the left colour images
    depth_dir: str = "depth_dense"  # folder under training/ with depth-completion PNGs (uint16, m*256); "" = none
    instance_format: Literal["png", "kins"] = "png"  # instance masks: our instance-id PNGs, or a KINS-style COCO json
    instance_dir: str = "instance_2"  # folder under training/ with instance-id PNGs (instance_format = png)
    kins_json: str = "kins/instances.json"  # KINS json, relative to training/ (instance_format = kins)
    classes: tuple[str, ...] = ("Car",)  # label types treated as instances of the category
    max_frames: int = 0  # use at most this many frames per split (0 = all); for quick runs
