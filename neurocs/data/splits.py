"""Split names: the one convention (docs/DESIGN.md §2).

A split is an ImageSets name (``<root>/ImageSets/<name>.txt``) everywhere: in file names
(``labels_<imageset>.h5``, ``results/<imageset>/``), metrics and reports. Config lists of splits
(``stage2.splits``) may also use the roles ``train`` and ``val``, which mean ``dataset.train_split`` and
``dataset.val_split``; :func:`imageset_of` resolves them. So ``dataset.train_split: trainval`` makes
stage 2 write ``labels_trainval.h5`` for its ``train`` entry, which is the file stage 3 reads.

The train frames stage 3 holds out of training (``stage3.holdout_fraction``) are listed, one id per line,
in its artifact's :data:`HOLDOUT_FILE`; stage 4 calibrates ``pnp_fusion_ivw`` on them
(:func:`read_holdout` / :func:`holdout_text`).
"""
from __future__ import annotations

from pathlib import Path

__all__ = ["imageset_of", "HOLDOUT_FILE", "holdout_text", "read_holdout"]

HOLDOUT_FILE = "holdout_frames.txt"


def holdout_text(frame_ids) -> str:
    """The held-out frame list as written: one frame id per line."""
    return "".join(f"{f}\n" for f in frame_ids)


def read_holdout(artifact: Path) -> tuple[Path, list[str]]:
    """(the list's path, its frame ids) of a stage-3 artifact folder; no file -> no frames."""
    path = Path(artifact) / HOLDOUT_FILE
    ids = [x.strip() for x in path.read_text().splitlines() if x.strip()] if path.is_file() else []
    return path, ids


def imageset_of(split: str, dataset_cfg) -> str:
    """Config split name -> ImageSets name: "train" -> dataset.train_split, "val" -> dataset.val_split,
    anything else is already an ImageSets name."""
    return {"train": dataset_cfg.train_split, "val": dataset_cfg.val_split}.get(split, split)
