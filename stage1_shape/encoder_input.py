"""How an instance crop becomes the input of the stage-1 coefficient encoder (stage 2 uses the same).

The encoder sees the object's crop window (``InstanceView.window``: the 2D box enlarged, possibly leaving
the image; pixels outside the image are black) resampled to ``S x S`` (stretched, not letter-boxed) with
:func:`neurocs.data.dataset.crop_resize` -- the same pixel-centre transform as every other crop map -- as four
channels: RGB in [0, 1] and the instance's visible mask (bilinear, so in [0, 1]).
"""
from __future__ import annotations

import numpy as np

from neurocs.data.dataset import InstanceView, crop_resize

__all__ = ["encoder_input"]


def encoder_input(view: InstanceView, crop_size: int) -> np.ndarray:
    """[4, S, S] float32: channels 0-2 the crop's RGB / 255, channel 3 the resized visible mask.

    ``view.image`` / ``view.visible`` cover ``view.window`` at native resolution, so the window in the
    crop's own pixel coordinates is ``(0, 0, w, h)``."""
    S = int(crop_size)
    if S < 1:
        raise ValueError(f"crop_size must be positive, got {crop_size}")
    h, w = view.visible.shape
    if view.image.shape[:2] != (h, w) or view.image.ndim != 3 or view.image.shape[2] != 3:
        raise ValueError(f"instance {view.frame_id}/{view.row}: image {view.image.shape} does not match "
                         f"the visible mask {view.visible.shape}")
    win = (0, 0, w, h)
    rgb = crop_resize(view.image.astype(np.float32) / 255.0, win, (S, S))           # [S, S, 3]
    mask = crop_resize(view.visible.astype(np.float32), win, (S, S))                 # [S, S]
    out = np.concatenate([rgb.transpose(2, 0, 1), mask[None]], 0)
    return np.ascontiguousarray(out, dtype=np.float32)
