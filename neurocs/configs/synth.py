"""Configuration of the embedded synthetic KITTI-format world and its simulated base detector.

Frozen dataclasses of plain types only; the defaults describe the default world (200 frames). The
pipeline's config loader builds them generically from YAML.
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class DetectorNoiseConfig:
    """Noise model of the simulated monocular base detector (see neurocs/synth/detector.py).

    Per ground-truth car: detected with probability ``p = detect_prob * (1 - miss_occ_slope * occ_level)
    * (1 - miss_trunc_slope * trunc) * exp(-z / miss_depth_scale)``; each detection perturbs the 2D box,
    the size, the direct depth, the projected centre and the yaw; scores follow the detection quality.
    The defaults give Car AP40 (IoU 0.7) 3D easy / moderate / hard = 24.8 / 16.5 / 16.4 (BEV moderate 21.1)
    on the val split of the default world (DID-M3D on KITTI val: 25.38 / 17.07 / 14.06); with other
    detector seeds the moderate figure ranged 16.3-20.0."""
    seed_offset: int = 7919                 # added to the world seed for the detector's random streams
    detect_prob: float = 0.97               # detection probability of an easy, near, unoccluded car
    miss_occ_slope: float = 0.15            # relative drop of detect_prob per occlusion level (0/1/2)
    miss_trunc_slope: float = 0.5           # relative drop of detect_prob per unit truncation
    miss_depth_scale: float = 150.0         # metres; detect_prob decays as exp(-z / this)
    min_height_px: float = 12.0             # cars whose GT 2D box is lower than this are never detected
    box2d_jitter: float = 0.04              # std of 2D box edges, as a fraction of box width / height
    size_rel_std: float = 0.04              # std of the relative error of h, w, l
    depth_abs_std: float = 0.10             # metres; direct-depth error std = abs + rel * z + quad * z^2
    depth_rel_std: float = 0.019            # relative part of the direct-depth error std
    depth_quad_std: float = 0.0002          # 1/metres; quadratic part of the direct-depth error std
    depth_bias_rel: float = 0.0             # systematic relative depth bias (+ = too far)
    center_px_std: float = 1.5              # pixels; std of the projected 3D centre (u, v)
    yaw_std: float = 0.06                   # radians; std of the Gaussian yaw error (outliers and flips below)
    yaw_outlier_prob: float = 0.05          # probability of a uniform random yaw
    yaw_flip_prob: float = 0.04             # probability of a pi flip (heading reversed)
    fp_per_frame: float = 0.6               # mean number of false positives per frame (Poisson)
    fp_score_max: float = 0.55              # false-positive scores are uniform in [0.05, this]
    score_noise: float = 0.08               # std of the noise added to the quality-derived score
    score_depth_sigma: float = 0.12         # relative depth error at which the quality factor is exp(-1/2)
    score_floor: float = 0.05               # lowest score written


@dataclass(frozen=True)
class SynthConfig:
    """The synthetic world: KITTI's camera, layout, sensors and the simulated detector."""
    frames: int = 200                       # number of frames (ids 000000 ..)
    seed: int = 0                           # world seed; same config -> byte-identical files
    val_fraction: float = 0.5               # fraction of frames in ImageSets/val.txt (the rest: train)
    cars_min: int = 2                       # fewest cars placed per frame (before visibility filtering)
    cars_max: int = 10                      # most cars placed per frame
    dist_min: float = 4.0                   # metres; nearest car centre (camera z)
    dist_max: float = 60.0                  # metres; farthest car centre (camera z)
    parked_fraction: float = 0.3            # fraction of cars parked along the kerbs
    crossing_fraction: float = 0.12         # fraction of cars crossing (needs an intersection in the frame)
    queue_prob: float = 0.5                 # probability that a car joins a parked row / traffic queue if one exists
    intersection_prob: float = 0.35         # probability that a frame has a cross street
    lanes_each_way: int = 2                 # driving lanes per direction
    lane_width: float = 3.5                 # metres
    road_yaw_std: float = 0.03              # radians; road heading relative to the camera
    pedestrians_max: int = 3                # most pedestrian-sized occluders per frame (labelled Pedestrian)
    poles_max: int = 4                      # most poles per frame (labelled Misc)
    boxes_max: int = 2                      # most boxes / bins per frame (labelled Misc)
    trees_max: int = 8                      # most trees per frame (background, unlabelled)
    camera_height: float = 1.65             # metres above the road plane (road at camera y = +this)
    lidar_beams: int = 64                   # Lidar beams (HDL-64E-like)
    lidar_elev_min: float = -24.9           # degrees; lowest beam elevation
    lidar_elev_max: float = 2.0             # degrees; highest beam elevation
    lidar_az_step: float = 0.09             # degrees between firings of one beam
    lidar_az_half_fov: float = 50.0         # degrees; only azimuths within +- this of forward are cast
    lidar_range_std: float = 0.02           # metres; range noise std
    lidar_max_range: float = 120.0          # metres
    lidar_glass_dropout: float = 0.7        # return dropout probability on windows
    lidar_dark_dropout: float = 0.35        # dropout probability on black paint (scaled by darkness)
    lidar_base_dropout: float = 0.02        # dropout probability everywhere
    image_noise_std: float = 2.0            # std of the additive image noise, in 8-bit grey levels
    image_blur_sigma: float = 0.55          # pixels; optical blur before noise (also softens aliasing)
    completion_abs_std: float = 0.03        # metres; depth-completion noise std = abs + rel * z + quad * z^2
    completion_rel_std: float = 0.004       # relative part of the completion noise std
    completion_quad_std: float = 0.0002     # 1/metres; quadratic part of the completion noise std
    completion_edge_px: int = 2             # half-size of the min/max window that bleeds depth across edges
    completion_edge_ratio: float = 1.08     # a pixel is "at an edge" if max/min depth in its window exceeds this
    workers: int = 2                        # processes for generation (does not change the output)
    detector: DetectorNoiseConfig = field(default_factory=DetectorNoiseConfig)  # simulated base detector
