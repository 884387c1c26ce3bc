"""The object-centric NOCS student (stage 3): crops, ResNet backbone, decoder, heads, score head, TTA.

This module is the only part of stage 3 that stage 4 imports (docs/DESIGN.md §3): it holds the model, the crop
transform used at train and test time, the Jacobian map and :func:`load_student`.

Crops
-----
A crop is the object's 2D box ``[x1, y1, x2, y2]`` (jittered while training), enlarged by ``enlarge``
about its centre into an integer ``window`` (:func:`neurocs.data.dataset.crop_window`), resampled (stretched,
not square) to ``S x S`` with :func:`neurocs.data.dataset.crop_resize` — the transform of the label maps too.
With ``mask_context`` the pixels whose centre lies outside the (un-enlarged) box are zeroed. Crops enter
the network as float RGB in [0, 1], ``[B, 3, S, S]``; ImageNet normalization happens inside the model.

With ``box_context`` (:func:`box_context`) a crop carries two more channels, ``[B, 5, S, S]``: the pixels
inside the frame's *other* 2D boxes whose bottom edge is lower than this box's (on a flat road: nearer, a
possible occluder) and those inside the other boxes (behind). A crop of an occluded car shows two cars; the
channels say which one is the target's neighbour. They come from the boxes alone — the GT boxes of the
frame while training, the frame's detections at test time — so train and test see the same cue.

Outputs (per crop pixel, at full crop resolution)
-------------------------------------------------
* ``fg_prob``   [B, S, S] foreground probability (sigmoid), trained by L2 to the GT visible mask.
* ``nocs``      [B, S, S, 3] NOCS ``o = X_obj / [l, h, w]`` in (-0.5, 0.5) (``0.5 tanh``), object frame of
  :mod:`neurocs.geometry` (x length, y down, z width) of the surface point seen at the pixel.
  With ``nocs_bins`` = K > 0 (the NOCS paper's classification head) each axis is instead K logits over bins
  of width 1/K centred at ``c_k = -0.5 + (k + 0.5) / K`` (``nocs_logits`` [B, S/2, S/2, 3, K] at the decoder's
  resolution, trained by the
  cross-entropy with the two-hot target, losses.py) and ``nocs`` is decoded from their softmax by
  :func:`decode_nocs_bins`: the probability-weighted mean of the bin centres in a window of
  ``NOCS_BINS_WINDOW`` bins either side of the most likely one (the loss's optimum for a value between two
  centres, the two-hot distribution, decodes to the value itself). The decoder follows a mode of the
  distribution where regression (even L1's median) lands between two modes, e.g. between the front and
  the back of a car whose crop does not tell them apart.
* ``log_sigma`` [B, S, S] log of the Laplace scale of the NOCS error (NOCS units; see losses.py).
* ``weight``    [B, S, S] PnP weight = ``fg_prob * exp(-log_sigma)``, normalized per object to mean 1 over
  its foreground pixels (``fg_prob > 0.5``; over all pixels if it has none).
* ``features``  [B, C, S/2, S/2] decoder features of the crop (input of the score head).

Horizontal flip (test-time augmentation): a flipped crop shows the mirrored car whose NOCS is
``(o_x, o_y, -o_z)`` (:func:`neurocs.geometry.flip_nocs_horizontal`). TTA runs the network on the crop and
on its mirror, maps the mirror's outputs back (flip the maps horizontally, negate ``o_z``) and averages
``fg_prob``, ``nocs`` and ``log_sigma``; ``features`` are those of the unflipped crop. A binned head averages
the bin probabilities instead (the mirror's o_z bins reversed: the centres are symmetric about 0) and
decodes the average, so that the two passes cannot average two different modes.

Score head: from the features, the predicted NOCS and the Jacobian map at the PnP solution (both
*detached*: its loss trains only the features path and the head itself) plus the detached PnP weight and
foreground probability, it regresses the 3D IoU of the solved box with the true box.

The backbone's parameter names follow torchvision's ResNet (``conv1``, ``bn1``, ``layer1.0.conv1``, ...,
``downsample.0/1``; no ``fc``), so a torchvision ImageNet state dict loads with
:func:`load_pretrained_backbone` (nothing is downloaded).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from neurocs.data.dataset import crop_pixel_centres, crop_resize, crop_window
from neurocs.data.kitti import box_iou_2d
from neurocs.utils.errors import DamagedFileError
from neurocs.geometry.pnp import jacobian_wrt_t

__all__ = ["BasicBlock", "Bottleneck", "ResNet", "resnet", "load_pretrained_backbone", "StudentPrediction",
           "Student", "load_student", "jacobian_map", "crop_image", "jitter_box", "flip_prediction",
           "box_context", "JAC_SCALE", "IMAGENET_MEAN", "IMAGENET_STD", "BOX_CONTEXT_CHANNELS", "bin_centres",
           "decode_nocs_bins", "NOCS_BINS_WINDOW", "MAX_NOCS_BINS"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
JAC_SCALE = 20.0          # the Jacobian map (1/Z and X/Z^2 terms, 1/m) enters the score head times this (m)
LOG_SIGMA_RANGE = (-7.0, 3.0)  # log_sigma is clamped to this range (NOCS units)
BOX_CONTEXT_CHANNELS = 2  # box_context: other boxes in front of / behind the target
SAME_OBJECT_IOU = 0.7     # box_context: another box overlapping the target this much is the same object
NOCS_BINS_WINDOW = 1      # binned NOCS: decode from the most likely bin and this many bins either side
MAX_NOCS_BINS = 256       # binned NOCS: the most bins per axis a student may have


# ----------------------------------------------------------------------------------------------- ResNet

def _conv3x3(cin, cout, stride=1):
    return nn.Conv2d(cin, cout, 3, stride, 1, bias=False)


class BasicBlock(nn.Module):
    """torchvision's BasicBlock (ResNet-18/34), same parameter names."""
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = _conv3x3(cin, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + idt)


class Bottleneck(nn.Module):
    """torchvision's Bottleneck (ResNet-50, stride on the 3x3 conv as in torchvision v1.5), same names."""
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + idt)


_RESNETS = {"resnet10": (BasicBlock, (1, 1, 1, 1)), "resnet18": (BasicBlock, (2, 2, 2, 2)),
            "resnet34": (BasicBlock, (3, 4, 6, 3)), "resnet50": (Bottleneck, (3, 4, 6, 3))}


class ResNet(nn.Module):
    """torchvision-compatible ResNet trunk without ``avgpool``/``fc``; ``width`` is the stem's channels
    (64 = torchvision; the stages have width x 1, 2, 4, 8 x the block's expansion).

    forward(x [B, in_channels, H, W]) -> [c1 (stride 2, width ch), l1 (4), l2 (8), l3 (16), l4 (32)]."""

    def __init__(self, block, layers, width: int = 64, stages: int = 4, in_channels: int = 3):
        super().__init__()
        w = int(width)
        if w < 8:
            raise ValueError(f"ResNet: width must be at least 8, got {width}")
        if stages not in (3, 4):
            raise ValueError(f"ResNet: stages must be 3 or 4, got {stages}")
        self.stages = int(stages)
        self.inplanes = w
        self.conv1 = nn.Conv2d(int(in_channels), w, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._make_layer(block, w, layers[0])
        self.layer2 = self._make_layer(block, 2 * w, layers[1], 2)
        self.layer3 = self._make_layer(block, 4 * w, layers[2], 2)
        if self.stages == 4:
            self.layer4 = self._make_layer(block, 8 * w, layers[3], 2)
        e = block.expansion
        self.channels = (w, w * e, 2 * w * e, 4 * w * e, 8 * w * e)[:1 + self.stages]
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        for m in self.modules():  # zero-init the last BN of each residual branch (torchvision's option)
            if isinstance(m, Bottleneck):
                nn.init.zeros_(m.bn3.weight)
            elif isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)

    def _make_layer(self, block, planes, blocks, stride=1):
        down = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            down = nn.Sequential(nn.Conv2d(self.inplanes, planes * block.expansion, 1, stride, bias=False),
                                 nn.BatchNorm2d(planes * block.expansion))
        layers = [block(self.inplanes, planes, stride, down)]
        self.inplanes = planes * block.expansion
        layers += [block(self.inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward(self, x: Tensor) -> list[Tensor]:
        c1 = self.relu(self.bn1(self.conv1(x)))
        l1 = self.layer1(self.maxpool(c1))
        l2 = self.layer2(l1)
        l3 = self.layer3(l2)
        if self.stages == 3:
            return [c1, l1, l2, l3]
        return [c1, l1, l2, l3, self.layer4(l3)]


def resnet(name: str, width: int = 64, stages: int = 4, in_channels: int = 3) -> ResNet:
    if name not in _RESNETS:
        raise ValueError(f"unknown backbone {name!r} (choose from {sorted(_RESNETS)})")
    block, layers = _RESNETS[name]
    return ResNet(block, layers, width, stages, in_channels)


def load_pretrained_backbone(backbone: ResNet, path: str | Path) -> tuple[list[str], list[str]]:
    """Load a torchvision ResNet state dict (local file) into ``backbone`` with ``strict=False``.

    Returns (missing keys, unexpected keys); ``fc.*`` is dropped silently (the trunk has no fc). A file
    that matches no parameter at all is an error naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained backbone weights {path} not found (nothing is downloaded)")
    sd = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    sd = {k.removeprefix("module."): v for k, v in sd.items() if not k.removeprefix("module.").startswith("fc.")}
    stem = backbone.conv1.weight
    if "conv1.weight" in sd and sd["conv1.weight"].ndim == 4 and sd["conv1.weight"].shape[1] < stem.shape[1]:
        # box-context channels beyond RGB start at zero: the pretrained filters see the image as they did
        w = sd["conv1.weight"]
        sd["conv1.weight"] = torch.cat([w, w.new_zeros(w.shape[0], stem.shape[1] - w.shape[1], *w.shape[2:])], 1)
    res = backbone.load_state_dict(sd, strict=False)
    own = set(backbone.state_dict())
    if not own & set(sd):
        raise ValueError(f"{path}: none of its {len(sd)} keys matches the {len(own)} backbone parameters "
                         "(not a torchvision ResNet state dict?)")
    if res.missing_keys:
        warnings.warn(f"{path}: {len(res.missing_keys)} backbone keys missing, e.g. {res.missing_keys[:3]}")
    return list(res.missing_keys), list(res.unexpected_keys)


# ---------------------------------------------------------------------------------------------- decoder

def _cbr(cin, cout, k=3):
    return nn.Sequential(nn.Conv2d(cin, cout, k, 1, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Decoder(nn.Module):
    """FPN-like top-down decoder: from stride 32 to stride 2 with lateral 1x1 skips, C channels."""

    def __init__(self, in_channels: tuple[int, ...], channels: int):
        super().__init__()
        self.top = _cbr(in_channels[-1], channels, 1)
        self.lateral = nn.ModuleList([nn.Conv2d(c, channels, 1) for c in in_channels[:-1]])
        self.fuse = nn.ModuleList([_cbr(channels, channels) for _ in in_channels[:-1]])

    def forward(self, feats: list[Tensor]) -> Tensor:
        x = self.top(feats[-1])
        for i in range(len(feats) - 2, -1, -1):
            skip = self.lateral[i](feats[i])
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False) + skip
            x = self.fuse[i](x)
        return x


# ---------------------------------------------------------------------------------------------- outputs

@dataclass
class StudentPrediction:
    fg_prob: Tensor      # [B, S, S] foreground probability
    nocs: Tensor         # [B, S, S, 3] NOCS of the crop's pixels (not flipped)
    weight: Tensor       # [B, S, S] fg_prob * exp(-log_sigma), mean 1 over each object's foreground
    log_sigma: Tensor    # [B, S, S] log Laplace scale of the NOCS error (NOCS units)
    features: Tensor     # [B, C, S/2, S/2] decoder features (score head input)
    mask_logit: Tensor | None = None  # [B, S, S] pre-sigmoid mask (training; None after TTA)
    nocs_logits: Tensor | None = None  # [B, h, w, 3, K] bin logits of a binned head at the decoder's resolution
    #                                    (h = w = S/2; None: regression, or after predict())


def bin_centres(num_bins: int, device=None, dtype=torch.float32) -> Tensor:
    """[K] centres ``-0.5 + (k + 0.5) / K`` of the K equal NOCS bins of (-0.5, 0.5)."""
    K = int(num_bins)
    return (torch.arange(K, device=device, dtype=dtype) + 0.5) / K - 0.5


def decode_nocs_bins(prob: Tensor, window: int = NOCS_BINS_WINDOW, size: int | None = None) -> Tensor:
    """Bin probabilities [B, h, w, 3, K] (summing to 1 over K) -> NOCS [B, h, w, 3]: per pixel and axis the
    mean of the bin centres weighted by their probabilities over the ``2 window + 1`` bins centred on the
    most likely bin (shifted inside the range at its ends), renormalized. ``size``: the decoded map resized bilinearly to
    [B, size, size, 3] (the logits live at the decoder's resolution). Not differentiable through the
    argmax (inference and the detached uses in training)."""
    if prob.ndim != 5 or prob.shape[3] != 3:
        raise ValueError(f"decode_nocs_bins: prob must be [B, h, w, 3, K], got {tuple(prob.shape)}")
    K = prob.shape[4]
    W = min(int(window), (K - 1) // 2)
    lo = (prob.argmax(-1, keepdim=True) - W).clamp(0, K - 1 - 2 * W)
    idx = lo + torch.arange(2 * W + 1, device=prob.device)                       # [B, h, w, 3, 2W + 1]
    p = prob.gather(-1, idx)
    o = (p * bin_centres(K, prob.device, prob.dtype)[idx]).sum(-1) / p.sum(-1).clamp(min=1e-12)   # [B, h, w, 3]
    if size is not None and tuple(o.shape[1:3]) != (int(size), int(size)):
        o = F.interpolate(o.permute(0, 3, 1, 2), size=(int(size), int(size)), mode="bilinear",
                          align_corners=False).permute(0, 2, 3, 1)
    return o


def flip_prediction(p: StudentPrediction) -> StudentPrediction:
    """Map the prediction on a horizontally flipped crop back onto the unflipped crop: flip every map
    along the crop's width and negate the NOCS lateral axis o_z (geometry.flip_nocs_horizontal)."""
    nocs = p.nocs.flip(2) * p.nocs.new_tensor([1.0, 1.0, -1.0])
    lg = None
    if p.nocs_logits is not None:       # o_z -> -o_z reverses the o_z bins (their centres are symmetric)
        lg = p.nocs_logits.flip(2)     # [B, h, w, 3, K]: w is the crop's width
        lg = torch.cat([lg[..., :2, :], lg[..., 2:, :].flip(-1)], -2)
    return StudentPrediction(fg_prob=p.fg_prob.flip(2), nocs=nocs, weight=p.weight.flip(2),
                             log_sigma=p.log_sigma.flip(2), features=p.features.flip(3),
                             mask_logit=None if p.mask_logit is None else p.mask_logit.flip(2), nocs_logits=lg)


def pnp_weight(fg_prob: Tensor, log_sigma: Tensor) -> Tensor:
    """fg_prob * exp(-log_sigma) [B, S, S], normalized per object to mean 1 over fg (fg_prob > 0.5)."""
    w = fg_prob * torch.exp(-log_sigma)
    fg = fg_prob > 0.5
    has = fg.flatten(1).any(1)
    sel = torch.where(has[:, None, None], fg, torch.ones_like(fg))
    mean = (w * sel).flatten(1).sum(1) / sel.flatten(1).sum(1).clamp(min=1)
    return w / mean.clamp(min=1e-12)[:, None, None]


# ---------------------------------------------------------------------------------------------- crops

def jitter_box(bbox, shift=(0.0, 0.0), log_scale: float = 0.0) -> np.ndarray:
    """2D box [x1, y1, x2, y2] shifted by ``shift`` x its size and scaled by exp(log_scale) about its
    centre (float, the box a detector might give). -> [4] float64."""
    x1, y1, x2, y2 = [float(v) for v in bbox]
    w, h = max(x2 - x1, 1.0), max(y2 - y1, 1.0)
    cx, cy = (x1 + x2) / 2 + shift[0] * w, (y1 + y2) / 2 + shift[1] * h
    f = float(np.exp(log_scale))
    return np.array([cx - w * f / 2, cy - h * f / 2, cx + w * f / 2, cy + h * f / 2])


def crop_image(image: np.ndarray, bbox, crop_size: int, enlarge: float = 1.0, mask_context: bool = False):
    """Crop of one object. image [H, W, 3] uint8, bbox [4] x1 y1 x2 y2 (the box, already jittered).

    -> (crop [S, S, 3] uint8, window (x0, y0, x1, y1) int). Pixels outside the image are 0; with
    ``mask_context`` also every pixel whose centre lies outside ``bbox``."""
    S = int(crop_size)
    win = crop_window(bbox, enlarge)
    crop = crop_resize(image, win, (S, S))
    if mask_context:
        uv = crop_pixel_centres(win, (S, S))
        x1, y1, x2, y2 = [float(v) for v in bbox]
        inside = (uv[..., 0] >= x1) & (uv[..., 0] <= x2) & (uv[..., 1] >= y1) & (uv[..., 1] <= y2)
        crop = crop * inside[..., None].astype(crop.dtype)
    return crop, win


def box_context(window, bbox, others, crop_size: int) -> np.ndarray:
    """The two box-context channels of a crop -> [S, S, 2] float32 in {0, 1}.

    window: the crop's window (x0, y0, x1, y1); bbox [4]: the target's box (x1 y1 x2 y2, as cropped);
    others [K, 4]: the frame's other boxes. Channel 0 is 1 at the crop pixels whose centre lies inside an
    other box with a lower bottom edge (``y2`` greater than the target's: nearer on the road, a possible
    occluder), channel 1 inside an other box with a bottom edge at or above the target's (behind it).
    A box with 2D IoU > SAME_OBJECT_IOU with the target is the same object (a duplicate detection) and
    left out."""
    S = int(crop_size)
    out = np.zeros((S, S, BOX_CONTEXT_CHANNELS), np.float32)
    others = np.asarray(others, np.float64).reshape(-1, 4)
    if not len(others):
        return out
    b = np.asarray(bbox, np.float64)
    iou = box_iou_2d(others, b)[:, 0]
    keep = iou <= SAME_OBJECT_IOU
    if not keep.any():
        return out
    uv = crop_pixel_centres(window, (S, S))
    u, v = uv[..., 0], uv[..., 1]
    for o in others[keep]:
        inside = (u >= o[0]) & (u <= o[2]) & (v >= o[1]) & (v <= o[3])
        out[..., 0 if o[3] > b[3] else 1][inside] = 1.0
    return out


# ---------------------------------------------------------------------------------------------- model

class Student(nn.Module):
    """ResNet + decoder + mask / NOCS / uncertainty heads + IoU score head (see the module docstring)."""

    def __init__(self, backbone: str = "resnet18", crop_size: int = 64, enlarge: float = 1.0,
                 mask_context: bool = False, decoder_channels: int = 64, score_channels: int = 64,
                 bf16: bool = True, backbone_width: int = 64, backbone_stages: int = 4, box_context: bool = False,
                 nocs_bins: int = 0):
        super().__init__()
        stride = 32 if int(backbone_stages) == 4 else 16
        if crop_size % stride:
            raise ValueError(f"Student: crop_size must be a multiple of {stride} (the backbone's stride), got {crop_size}")
        self.kwargs = dict(backbone=backbone, crop_size=int(crop_size), enlarge=float(enlarge),
                           mask_context=bool(mask_context), decoder_channels=int(decoder_channels),
                           score_channels=int(score_channels), bf16=bool(bf16))
        if int(backbone_width) != 64:      # recorded only when not torchvision's (older artifacts load as they are)
            self.kwargs["backbone_width"] = int(backbone_width)
        if int(backbone_stages) != 4:
            self.kwargs["backbone_stages"] = int(backbone_stages)
        if box_context:
            self.kwargs["box_context"] = True
        nb = int(nocs_bins)
        if nb != 0 and not 2 <= nb <= MAX_NOCS_BINS:
            raise ValueError(f"Student: nocs_bins must be 0 (regression) or 2..{MAX_NOCS_BINS}, got {nocs_bins}")
        if nb:
            self.kwargs["nocs_bins"] = nb
        self.nocs_bins = nb
        self.box_context = bool(box_context)
        self.in_channels = 3 + (BOX_CONTEXT_CHANNELS if self.box_context else 0)
        self.crop_size = int(crop_size)
        self.enlarge = float(enlarge)
        self.mask_context = bool(mask_context)
        self.bf16 = bool(bf16)
        self.meta: dict = {}
        self.backbone = resnet(backbone, backbone_width, backbone_stages, self.in_channels)
        C = int(decoder_channels)
        self.decoder = Decoder(self.backbone.channels, C)
        # mask logit, NOCS (3 values, or 3 x nocs_bins logits), log_sigma
        self.head = nn.Sequential(_cbr(C, C), nn.Conv2d(C, 2 + 3 * (nb or 1), 1))
        with torch.no_grad():
            self.head[-1].bias.zero_()
            self.head[-1].bias[-1] = -2.0                             # sigma ~ 0.14 NOCS units at start
        Cs = int(score_channels)
        self.score_net = nn.Sequential(
            nn.Conv2d(C + 9, Cs, 3, 2, 1, bias=False), nn.BatchNorm2d(Cs), nn.ReLU(inplace=True),
            nn.Conv2d(Cs, Cs, 3, 2, 1, bias=False), nn.BatchNorm2d(Cs), nn.ReLU(inplace=True))
        self.score_fc = nn.Sequential(nn.Linear(Cs, Cs), nn.ReLU(inplace=True), nn.Linear(Cs, 1))
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self._bf16_failed = False

    # -- helpers
    @property
    def device(self) -> torch.device:
        return self.mean.device

    def _autocast(self, device_type: str):
        use = self.bf16 and not self._bf16_failed and device_type in ("cpu", "cuda")
        if use and device_type == "cuda" and not torch.cuda.is_bf16_supported():
            use = False
        return torch.autocast(device_type, dtype=torch.bfloat16, enabled=use)

    def make_crops(self, image: np.ndarray, boxes2d: np.ndarray) -> tuple[Tensor, np.ndarray]:
        """image [H, W, 3] uint8 RGB, boxes2d [B, 4] x1 y1 x2 y2 (all the frame's boxes: with ``box_context``
        each crop's context channels are drawn from the others) -> (crops [B, in_channels, S, S] float in
        [0, 1] on the model's device, windows [B, 4] int)."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"make_crops: image must be [H, W, 3] uint8, got {image.dtype} {image.shape}")
        boxes2d = np.asarray(boxes2d, np.float64).reshape(-1, 4)
        S = self.crop_size
        crops = np.zeros((len(boxes2d), S, S, 3), np.uint8)
        wins = np.zeros((len(boxes2d), 4), np.int64)
        for i, b in enumerate(boxes2d):
            crops[i], wins[i] = crop_image(image, b, S, self.enlarge, self.mask_context)
        t = torch.from_numpy(crops).to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
        if self.box_context:
            ctx = np.stack([box_context(wins[i], b, np.delete(boxes2d, i, 0), S) for i, b in enumerate(boxes2d)]) \
                if len(boxes2d) else np.zeros((0, S, S, BOX_CONTEXT_CHANNELS), np.float32)
            t = torch.cat([t, torch.from_numpy(ctx).to(self.device).permute(0, 3, 1, 2)], 1)
        return t, wins

    # -- network
    def raw_maps(self, crops: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None]:
        """crops [B, in_channels, S, S] in [0, 1] -> (mask_logit [B, S, S], nocs [B, S, S, 3], log_sigma [B, S, S],
        features [B, C, S/2, S/2], nocs_logits [B, S/2, S/2, 3, K] of a binned head or None), float32. bf16
        autocast where enabled (falls back to float32 once if the bf16 kernels fail). A binned head's logits
        stay at the decoder's resolution (bilinear resizing of 3K channels would cost as much as the network;
        the loss pools the targets instead, losses.nocs_bins_loss) and only the decoded NOCS is resized."""
        B, _, S, S2 = crops.shape
        if crops.ndim != 4 or crops.shape[1] != self.in_channels or S != S2:
            raise ValueError(f"Student: crops must be [B, {self.in_channels}, S, S], got {tuple(crops.shape)}")
        x = (crops[:, :3] - self.mean) / self.std
        if self.in_channels > 3:
            x = torch.cat([x, crops[:, 3:]], 1)
        x = x.contiguous(memory_format=torch.channels_last)
        try:
            with self._autocast(x.device.type):
                feat = self.decoder(self.backbone(x))
                out = self.head(feat)
        except RuntimeError as e:
            if not (self.bf16 and not self._bf16_failed):
                raise
            warnings.warn(f"bf16 autocast failed ({e}); falling back to float32")
            self._bf16_failed = True
            feat = self.decoder(self.backbone(x))
            out = self.head(feat)
        out = out.float()
        if self.nocs_bins:
            # channels-last: [B, h, w, C] is the output's memory order, so the bins are the fastest axis
            logits = out.permute(0, 2, 3, 1)[..., 1:-1].unflatten(-1, (3, self.nocs_bins))
            with torch.no_grad():
                nocs = decode_nocs_bins(torch.softmax(logits, -1), size=S)
            ms = F.interpolate(torch.stack([out[:, 0], out[:, -1]], 1), size=(S, S), mode="bilinear", align_corners=False)
            return ms[:, 0], nocs, ms[:, 1].clamp(*LOG_SIGMA_RANGE), feat.float(), logits
        out = F.interpolate(out, size=(S, S), mode="bilinear", align_corners=False)
        mask_logit = out[:, 0]
        log_sigma = out[:, -1].clamp(*LOG_SIGMA_RANGE)
        nocs = 0.5 * torch.tanh(out[:, 1:4]).permute(0, 2, 3, 1)
        return mask_logit, nocs, log_sigma, feat.float(), None

    def forward(self, crops: Tensor) -> StudentPrediction:
        """Prediction with gradients (training). crops [B, 3, S, S] float in [0, 1]. A binned head's ``nocs``
        is decoded without gradient; its loss reads ``nocs_logits``."""
        mask_logit, nocs, log_sigma, feat, logits = self.raw_maps(crops)
        fg = torch.sigmoid(mask_logit)
        return StudentPrediction(fg_prob=fg, nocs=nocs, weight=pnp_weight(fg.detach(), log_sigma.detach()),
                                 log_sigma=log_sigma, features=feat, mask_logit=mask_logit, nocs_logits=logits)

    @torch.no_grad()
    def predict(self, crops: Tensor, tta_flip: bool = True) -> StudentPrediction:
        """Inference (no gradients). With ``tta_flip`` the prediction on the mirrored crop is mapped back
        (:func:`flip_prediction`) and averaged with the direct one (fg_prob, nocs, log_sigma)."""
        crops = crops.to(self.device, torch.float32)
        p = self.forward(crops)
        if not tta_flip:
            p.mask_logit = p.nocs_logits = None
            return p
        q = flip_prediction(self.forward(crops.flip(3)))
        fg = 0.5 * (p.fg_prob + q.fg_prob)
        ls = 0.5 * (p.log_sigma + q.log_sigma)
        if p.nocs_logits is not None:       # one decode of the averaged bin probabilities
            nocs = decode_nocs_bins(0.5 * (torch.softmax(p.nocs_logits, -1) + torch.softmax(q.nocs_logits, -1)),
                                    size=crops.shape[-1])
        else:
            nocs = 0.5 * (p.nocs + q.nocs)
        return StudentPrediction(fg_prob=fg, nocs=nocs, weight=pnp_weight(fg, ls), log_sigma=ls, features=p.features)

    def predict_iou(self, pred: StudentPrediction, jac_map: Tensor) -> Tensor:
        """Predicted 3D IoU [B] in [0, 1] of the PnP box, from pred.features (with gradient) and the
        detached NOCS, Jacobian map [B, 4, S, S], PnP weight and fg_prob."""
        f = pred.features
        B, _, h, w = f.shape
        S = pred.nocs.shape[1]
        if jac_map.shape != (B, 4, S, S):
            raise ValueError(f"predict_iou: jac_map must be {(B, 4, S, S)}, got {tuple(jac_map.shape)}")
        geo = torch.cat([pred.nocs.detach().permute(0, 3, 1, 2), jac_map.detach().float() * JAC_SCALE,
                         (pred.weight.detach() / 4.0).clamp(max=4.0)[:, None], pred.fg_prob.detach()[:, None]], 1)
        geo = F.adaptive_avg_pool2d(geo.to(f.dtype), (h, w))
        x = torch.cat([f, geo], 1)
        with self._autocast(x.device.type):
            y = self.score_net(x.contiguous(memory_format=torch.channels_last))
        y = y.float().mean((2, 3))
        return torch.sigmoid(self.score_fc(y)[:, 0])

    def checkpoint(self, meta: dict | None = None) -> dict:
        """The artifact dict {"kwargs", "state_dict", "meta"} (plain data + tensors)."""
        return {"kwargs": dict(self.kwargs), "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
                "meta": dict(meta if meta is not None else self.meta)}


def load_student(path: str | Path, device: str | torch.device = "cpu") -> Student:
    """Load ``<artifact>/model.pt`` ({"kwargs", "state_dict", "meta"}) into an eval-mode Student."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"student model {path} not found")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - re-raised with the file name and the fix
        raise DamagedFileError(f"{path}: not a readable student model ({str(e).splitlines()[0] if str(e) else e}); "
                               f"make it again with `neurocs-pipeline run --stages 3 --force`") from None
    if not isinstance(ck, dict) or not all(k in ck for k in ("kwargs", "state_dict", "meta")):
        raise DamagedFileError(f"{path}: not a student artifact (expected keys kwargs, state_dict, meta); make it "
                               f"again with `neurocs-pipeline run --stages 3 --force`")
    m = Student(**ck["kwargs"])
    try:
        m.load_state_dict(ck["state_dict"], strict=True)
    except RuntimeError as e:
        raise DamagedFileError(f"{path}: its weights do not match the recorded architecture ({str(e).splitlines()[0]}); "
                               f"make it again with `neurocs-pipeline run --stages 3 --force`") from None
    m.meta = dict(ck["meta"])
    m = m.to(device).to(memory_format=torch.channels_last)
    return m.eval()


# ---------------------------------------------------------------------------------------------- Jacobian

def jacobian_map(nocs: Tensor, size_lhw: Tensor, yaw: Tensor, t: Tensor, b: Tensor) -> Tensor:
    """The Jacobian map at the PnP solution -> [B, 4, S, S].

    nocs [B, S, S, 3]; size_lhw [B, 3] (l, h, w) metres; yaw [B]; t [B, 3] box centre; b [B, 3] or [3].
    Channels: (du/dtx, du/dtz, dv/dty, dv/dtz) of the unweighted residual ``pi(R_y x + t + b) - p`` with
    ``x = nocs * size`` (:func:`neurocs.geometry.pnp.jacobian_wrt_t`; du/dty = dv/dtx = 0)."""
    B, S, S2, _ = nocs.shape
    x = (nocs.reshape(B, S * S2, 3) * size_lhw.to(nocs)[:, None, :])
    dt = torch.float64 if nocs.dtype == torch.float64 else torch.float32
    J = jacobian_wrt_t(x.to(dt), yaw.to(x.device, dt), t.to(x.device, dt), torch.as_tensor(b).to(x.device, dt))
    m = torch.stack([J[..., 0, 0], J[..., 0, 2], J[..., 1, 1], J[..., 1, 2]], 1)   # [B, 4, K]
    return m.reshape(B, 4, S, S2)
