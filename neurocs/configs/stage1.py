"""Stage 1 configuration: the category-level deformable latent-grid NeRF."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class Stage1Config:
    variant: Literal["M", "ML", "MC", "MLC"] = "M"  # supervision: Mask, +Lidar, +Completion, both
    levels: tuple[int, ...] = (8, 16, 32)  # resolutions of the multi-resolution latent grids over the NOCS cube
    feat_dim: int = 4  # features per grid level (D = feat_dim * len(levels))
    num_bases: int = 16  # B basis grids for shape and for colour (0 = canonical only; paper: 64)
    hidden: int = 64  # width of the decoder MLPs
    deform: Literal["form", "mix"] = "form"  # form each instance's grid then interpolate, or mix interpolated basis features
    crop_size: int = 64  # encoder input size (object crop + mask, square)
    n_samples: int = 32  # stratified samples per ray
    rays_per_instance: int = 128  # rays drawn per instance per step
    instances_per_batch: int = 16  # instances per step
    steps: int = 1200  # optimisation steps
    lr: float = 0.01  # learning rate of grids and decoders (Adam)
    encoder_lr: float = 0.001  # learning rate of the coefficient encoder
    box_enlarge: float = 1.1  # rays through the 2D box enlarged by this factor (so background is seen)
    w_occ: float = 1.0  # weight of the occupancy L2 against the three-valued mask
    w_rgb: float = 1.0  # weight of the RGB L2 on foreground
    w_lidar: float = 1.0  # weight of the Lidar NOCS L2 (variants ML, MLC)
    w_depth: float = 1.0  # weight of the completion NOCS L2 (variants MC, MLC)
    kl: bool = True  # use the KL term of q(z|I) against N(0, I)
    w_kl: float = 0.001  # weight of the KL term
    dense_prior: bool = True  # use the dense prior mean exp(-sigma*d) (only when no Lidar is used)
    w_prior: float = 0.01  # weight of the dense prior
    prior_points: int = 2048  # random cube points per step for the dense prior
    hq_min_height: float = 40.0  # bases learn only from instances at least this tall (px) ...
    hq_max_occlusion: int = 0  # ... and at most this occluded
    checkpoint_every: int = 200  # steps between resumable checkpoints
    preview_instances: int = 6  # instances drawn in previews/*.png
    mesh_resolution: int = 64  # marching-cubes resolution of the exported meshes
