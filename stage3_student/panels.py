"""The student's NOCS next to its labels, as one titled PNG per validation set (``panels_<name>.png``).

One row per instance (the largest masks, spread over the set): crop | GT mask | reference NOCS (the
stage-2 labels, or the exact NOCS of the synthetic world) | student NOCS (fg_prob > 0.5) | error map
(|student - reference| x car size, 0 .. ``max_cm`` cm, over the GT mask where the reference exists).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from neurocs import geometry as geo
from neurocs import viz
from neurocs.data.kitti import write_png

from .data import CropParams, collate, make_sample

__all__ = ["student_panel", "write_student_panels"]


def _error_rgb(err_cm: np.ndarray, valid: np.ndarray, max_cm: float) -> np.ndarray:
    import cv2
    v = np.clip(np.nan_to_num(err_cm) / max_cm, 0, 1)
    rgb = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    rgb[~valid] = 0
    return rgb


@torch.no_grad()
def student_panel(model, labels, images, sec, device: str, count: int = 4, reference: str = "label NOCS",
                  max_cm: float = 40.0, scale: int = 3) -> np.ndarray | None:
    """The titled panel of ``count`` instances of a LabelSet (see the module docstring), or None if empty."""
    import cv2
    n = len(labels)
    if n == 0 or count <= 0:
        return None
    area = labels.mask.reshape(n, -1).astype(np.float64).sum(1)
    top = np.argsort(-area, kind="stable")[: max(count * 3, count)]
    pick = np.sort(top[np.linspace(0, len(top) - 1, min(count, len(top))).round().astype(int)])
    was = model.training
    model.eval()
    params = CropParams.from_config(sec, augment=False)
    # samples of the whole set (a crop's box context is drawn from the other instances of its frame)
    loader = [collate([make_sample(images[labels.frame_id[i]], labels, int(i), params, None) for i in pick])]
    rows, names = [], []
    for batch in loader:
        pred = model.predict(batch.crops.to(device), tta_flip=bool(getattr(sec, "val_tta", False)))
        fg = pred.fg_prob.float().cpu().numpy()
        nocs = pred.nocs.float().cpu().numpy()
        lhw = geo.dims_hwl_to_lhw(batch.box[:, :3].numpy())
        for b in range(len(batch)):
            S = batch.mask.shape[1]
            crop = (batch.crops[b, :3].permute(1, 2, 0).numpy().clip(0, 1) * 255 + 0.5).astype(np.uint8)
            gt = batch.mask[b].numpy() > 0.5
            ref_ok = batch.nocs_valid[b].numpy()
            ref = batch.nocs[b].numpy()
            err = np.linalg.norm((nocs[b] - ref) * lhw[b], axis=-1) * 100.0
            tiles = [crop, (gt * 255).astype(np.uint8), viz.nocs_to_rgb(ref, ref_ok),
                     viz.nocs_to_rgb(nocs[b], fg[b] > 0.5), _error_rgb(err, ref_ok & gt, max_cm)]
            rows.append([cv2.resize(t, (S * scale, S * scale), interpolation=cv2.INTER_NEAREST) for t in tiles])
            i = int(batch.index[b])
            names.append(f"{labels.frame_id[i]}/{int(labels.row[i])}")
    model.train(was)
    if not rows:
        return None
    return viz.titled_grid(rows, ["crop", "GT mask", reference, "student NOCS", f"error 0-{max_cm:g} cm"],
                           row_titles=names)


def write_student_panels(model, val_sets: dict, sec, device: str, folder: Path, count: int = 4) -> list[Path]:
    """``panels_<name>.png`` for each validation set {name: (LabelSet, ImageCache)} ("labels": against the
    stage-2 labels of the val split, "exact": against the exact NOCS). Returns the files written."""
    out = []
    for name, (labels, images) in val_sets.items():
        ref = "exact NOCS" if name == "exact" else "label NOCS"
        img = student_panel(model, labels, images, sec, device, count, ref)
        if img is not None:
            p = Path(folder) / f"panels_{name}.png"
            write_png(p, img)
            out.append(p)
    return out
