"""Stage 2 configuration: NOCS pseudo ground truth rendered into HDF5."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class Stage2Config:
    label_source: Literal["nerf", "lidar", "completion"] = "nerf"  # nerf = render the stage-1 model; lidar / completion = raw NOCS without the shape model (the paper's "w/o NeRF" rows)
    splits: tuple[str, ...] = ("train",)  # splits to label: "train" (for stage 3); add "val" for analysis (quality table, student val metrics vs labels)
    map_size: int = 64  # label maps are rendered at map_size x map_size over the crop window (stretched, like the student crops)
    box_enlarge: float = 1.1  # crop window = the 2D box enlarged by this factor
    n_samples: int = 64  # samples per ray when rendering labels
    stop_transmittance: float = 1e-4  # CPU fused renderer: a ray stops once its transmittance is below this (0 = never; occupancy / colour change by at most this)
    color_min_weight: float = 1e-5  # CPU fused renderer: colour only at samples of weight above this (< 0 = every sample; colour changes by at most n_samples x this)
    batch_instances: int = 32  # instances rendered per batch
    compression_level: int = 4  # gzip level of the HDF5 datasets
    panels: int = 6  # instances drawn in the PNG quality panel
