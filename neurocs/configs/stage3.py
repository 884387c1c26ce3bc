"""Stage 3 configuration: the object-centric NOCS student."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class Stage3Config:
    backbone: Literal["resnet18", "resnet34", "resnet50"] = "resnet18"  # ResNet backbone (paper: resnet50)
    pretrained: str = field(default="", metadata={"path": True})  # local ImageNet weights (.pth) for the backbone; "" = random init; never downloaded
    crop_size: int = 64  # object crops are resized to crop_size x crop_size
    epochs: int = 12  # training epochs over the train split instances
    batch_size: int = 32  # crops per step
    lr: float = 0.001  # AdamW learning rate
    weight_decay: float = 0.0001  # AdamW weight decay
    jitter_pos: float = 0.08  # random shift of the GT box (fraction of its size) while training
    jitter_scale: float = 0.1  # random log-scale jitter of the GT box while training
    enlarge: float = 1.0  # enlarge the crop box by this factor (visual-scope ablation)
    mask_context: bool = False  # zero the image outside the 2D box after enlarging (visual-scope ablation)
    flip_aug: bool = True  # random horizontal flips with the NOCS lateral axis mirrored
    photometric_aug: bool = True  # brightness / contrast / colour jitter
    w_mask: float = 1.0  # weight of the foreground mask L2
    w_nocs: float = 1.0  # weight of the NOCS L2 inside the GT mask
    w_unc: float = 0.1  # weight of the uncertainty likelihood loss
    score_head: bool = True  # train the IoU score head (PnP inside the training loop)
    w_score: float = 1.0  # weight of the IoU score L2
    size_noise: float = 0.05  # relative size perturbation (like a detector's) for the PnP in training
    bf16: bool = True  # bf16 autocast on CPU / CUDA where supported
    num_workers: int = 0  # data-loader worker processes (0 = in the main process)
