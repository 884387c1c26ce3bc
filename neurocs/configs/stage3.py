"""Stage 3 configuration: the object-centric NOCS student."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class Stage3Config:
    backbone: Literal["resnet10", "resnet18", "resnet34", "resnet50"] = "resnet18"  # ResNet backbone (paper: resnet50; resnet10 = one block per stage)
    backbone_stages: int = 4  # ResNet stages used: 4 (to stride 32, torchvision's) or 3 (to stride 16: layer4, which sees 2 x 2 cells of a 64-px crop, left out)
    backbone_width: int = 64  # channels of the ResNet stem (stages: x1, x2, x4, x8); 64 = torchvision's (a pretrained checkpoint needs 64)
    pretrained: str = field(default="", metadata={"path": True})  # local ImageNet weights (.pth) for the backbone; "" = random init; never downloaded
    crop_size: int = 64  # object crops are resized to crop_size x crop_size
    holdout_fraction: float = 0.15  # seeded whole frames of the train split kept out of training: stage 4 calibrates the student's PnP errors on them (pnp_fusion_ivw); 0 = none
    train_fraction: float = 1.0  # train on the instances of this seeded fraction of the train frames (learning curves)
    epochs: int = 24  # training epochs over the train split instances
    batch_size: int = 32  # crops per step
    lr: float = 0.002  # AdamW peak learning rate (warm-up, then cosine decay)
    weight_decay: float = 0.0001  # AdamW weight decay
    jitter_pos: float = 0.08  # random shift of the GT box (fraction of its size) while training
    jitter_scale: float = 0.1  # random log-scale jitter of the GT box while training
    enlarge: float = 1.0  # enlarge the crop box by this factor (visual-scope ablation)
    mask_context: bool = False  # zero the image outside the 2D box after enlarging (visual-scope ablation)
    box_context: bool = False  # two more input channels: the frame's other 2D boxes in front of / behind the target (by their bottom edge; GT boxes in training, detections at test; stage3_student/model.py box_context)
    mask_target: Literal["visible", "amodal", "amodal_occluded"] = "visible"  # what the mask head learns and NOCS is supervised on: the GT visible mask (and the label inside it), or the amodal silhouette = visible mask + where the label exists (the NeRF's rendered occupancy > 0.5 fills the parts hidden by occluders) with the label there; validated against the exact amodal mask, NOCS error on the visible pixels either way; amodal_occluded: the amodal target only for instances whose label says occluded (>= 1) or truncated (> 0), the visible one for the rest
    flip_aug: bool = True  # random horizontal flips with the NOCS lateral axis mirrored
    photometric_aug: bool = True  # brightness / contrast / colour jitter
    w_mask: float = 1.0  # weight of the foreground mask loss
    mask_loss: Literal["l2", "bce"] = "l2"  # mask loss: L2 of the probability, or binary cross-entropy of the logit (stage3_student/losses.py)
    w_nocs: float = 1.0  # weight of the NOCS L2 inside the GT mask
    w_unc: float = 0.1  # weight of the uncertainty likelihood loss
    score_head: bool = True  # train the IoU score head (PnP inside the training loop)
    w_score: float = 1.0  # weight of the IoU score L2
    score_every: int = 1  # train the score head (and run its PnP for the IoU targets) on every this many-th step only; the other steps train mask / NOCS / uncertainty alone (1 = every step)
    size_noise: float = 0.05  # relative size perturbation (like a detector's) for the PnP in training
    nocs_loss: Literal["l2", "l1", "smooth_l1"] = "l2"  # NOCS regression loss (stage3_student/losses.py: L1 shrinks the NOCS map less toward the mean)
    nocs_bins: int = 0  # 0 = the NOCS regressed (nocs_loss); K > 0 = the NOCS paper's classification head: K bins per axis, two-hot cross-entropy, decoded from the most likely bin and its neighbours (stage3_student/model.py decode_nocs_bins; nocs_loss then unused)
    nocs_weighting: Literal["nocs", "metric"] = "nocs"  # the NOCS loss per axis in NOCS units, or times the car's size along the axis over its mean size (metric: a centimetre weighs alike on every axis, as in the PnP)
    bf16: bool | Literal["auto"] = False  # bf16 autocast: true, false, or auto = only where the device has native bf16 (AMX / AVX512-BF16, CUDA bf16; neurocs.utils.hw); 1.4-1.7x float32 training throughput on AMX (bench_stage3), ~4x slower where emulated
    num_workers: int = 0  # data-loader worker processes (0 = in the main process, with a prefetch thread)
    prefetch: int = 2  # batches built ahead by the prefetch thread when num_workers = 0 (0 = synchronous)
    decoder_channels: int = 64  # channels of the top-down decoder (and of the features fed to the score head)
    score_channels: int = 64  # channels of the score head's convolutions
    ema_decay: float = 0.0  # exponential moving average of the weights per step (validated and published instead of the last weights); 0 = off
    warmup_frac: float = 0.05  # fraction of the steps with a linear learning-rate warm-up (then cosine decay to 0)
    pnp_stride: int = 2  # PnP in training uses every pnp_stride-th crop pixel along each axis
    pnp_proposals: int = 32  # random-sample proposals of the PnP in training
    pnp_iter: int = 10  # LM iterations of the PnP in training
    pnp_huber_delta: float = 0.01  # Huber threshold of the PnP in training (normalized units; weights have mean 1)
    val_tta: bool = True  # flip test-time augmentation in the validation metrics
    val_every: int = 8  # validate every this many epochs (and after the last one)
