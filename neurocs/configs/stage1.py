"""Stage 1 configuration: the category-level deformable latent-grid NeRF and its training driver."""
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
    mlp_layers: int = 1  # hidden layers of the density and colour MLPs
    encoder_width: int = 32  # channels of the first conv layer of the crop encoder
    density_activation: Literal["trunc_exp", "softplus"] = "trunc_exp"  # density activation of the decoder
    grid_init_std: float = 0.1  # std of the initial grid features
    interp: Literal["grid_sample", "gather"] = "grid_sample"  # torch trilinear back-end of the grids (same result)
    kernels: Literal["auto", "torch"] = "auto"  # auto: fused numba kernels (interpolation, decoders) on CPU, torch elsewhere; torch: always the torch forms
    deform: Literal["form", "mix"] = "form"  # form each instance's grid then interpolate, or mix interpolated basis features
    crop_size: int = 64  # encoder input size (object crop + mask, square, stretched)
    ray_max_side: int = 48  # ray grid per instance: the crop window at native resolution, at most this many pixels on its longer side
    n_samples: int = 32  # stratified samples per ray
    rays_per_instance: int = 128  # rays drawn per instance per step
    instances_per_batch: int = 16  # instances per step
    steps: int = 800  # optimisation steps (default world: ~2-3 min of training on 2 idle cores)
    lr: float = 0.01  # learning rate of grids and decoders (Adam)
    encoder_lr: float = 0.001  # learning rate of the coefficient encoder
    lr_final_factor: float = 0.1  # both learning rates decay exponentially to this factor at the last step
    box_enlarge: float = 1.1  # rays through the 2D box enlarged by this factor (so background is seen)
    fg_sample_weight: float = 1.0  # extra ray-sampling weight of foreground pixels (weight 1 + this)
    boundary_sample_weight: float = 1.0  # extra ray-sampling weight of pixels at the mask boundary
    point_sample_weight: float = 1.0  # extra ray-sampling weight of pixels with an active Lidar / completion target
    w_occ: float = 1.0  # weight of the occupancy L2 against the three-valued mask
    w_rgb: float = 1.0  # weight of the RGB L2 on foreground
    w_lidar: float = 1.0  # weight of the Lidar NOCS L2 (variants ML, MLC)
    w_depth: float = 1.0  # weight of the completion NOCS L2 (variants MC, MLC)
    kl: bool = True  # use the KL term of q(z|I) against N(0, I)
    w_kl: float = 0.001  # weight of the KL term
    dense_prior: bool = True  # use the dense prior mean exp(-sigma*d) (only when no Lidar is used: M, MC)
    w_prior: float = 0.01  # weight of the dense prior
    prior_d: float = 0.05  # metres: the step d in exp(-sigma*d) of the dense prior (paper 0.05)
    prior_points: int = 512  # random cube points per instance per step for the dense prior (queried with the ray samples)
    hq_min_height: float = 40.0  # bases learn only from instances at least this tall (px) ...
    hq_max_occlusion: int = 0  # ... and at most this occluded
    log_every: int = 25  # steps between lines of metrics.jsonl
    checkpoint_every: int = 200  # steps between resumable checkpoints (in the work folder; atomic)
    preview_instances: int = 6  # instances drawn in previews/*.png
    mesh_instances: int = 3  # deformed meshes exported besides the canonical one (meshes/*.ply)
    mesh_resolution: int = 64  # marching-tetrahedra grid resolution of the exported meshes
    mesh_threshold: float = 10.0  # density (1/metre) of the exported iso-surface
    eval_instances: int = 128  # synthetic world: instances of the val split (and of the train split) measured at the end (0 = all)
    eval_n_samples: int = 32  # samples per ray for the final measurements and previews (midpoints)
