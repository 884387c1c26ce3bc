"""The synthetic world's exact ground truth outside the KITTI layout: ``<root>/exact/NNNNNN.npz``.

A reader of the data layer (used by ``neurocs.data.dataset``): opening a frame's exact NOCS needs numpy only,
not the world generator nor open3d. The generator (``neurocs.synth.world``) writes these files.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neurocs.data import kitti as K

__all__ = ["ExactFrame", "read_exact"]


@dataclass
class ExactFrame:
    """Exact ground truth of one frame, outside the KITTI layout."""
    nocs: np.ndarray      # [H, W, 3] float32 exact NOCS of visible car pixels, 0 elsewhere
    instance: np.ndarray  # [H, W] int32, 0 background, k = label row k + 1 (as instance_2)
    depth: np.ndarray     # [H, W] float32 camera-frame z of the visible surface (metres), 0 = sky
    amodal: np.ndarray    # [n_rows, H, W] bool unoccluded mask of each label row


def read_exact(root: Path, frame_id: str) -> ExactFrame:
    """Read ``<root>/exact/<frame_id>.npz``."""
    path = Path(root) / "exact" / f"{frame_id}.npz"
    if not path.exists():
        raise K.KittiFormatError(f"{path}: exact ground truth not found")
    with np.load(path) as z:
        H, W = (int(x) for x in z["shape"])
        bits = z["amodal_bits"]
        amodal = np.unpackbits(bits, axis=1, count=H * W).reshape(len(bits), H, W).astype(bool)
        return ExactFrame(z["nocs"], z["instance"], z["depth"], amodal)
