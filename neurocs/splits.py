"""Split names: the one convention (docs/DESIGN.md §2).

A split is an ImageSets name (``<root>/ImageSets/<name>.txt``) everywhere: in file names
(``labels_<imageset>.h5``, ``results/<imageset>/``), metrics and reports. Config lists of splits
(``stage2.splits``) may also use the roles ``train`` and ``val``, which mean ``dataset.train_split`` and
``dataset.val_split``; :func:`imageset_of` resolves them. So ``dataset.train_split: trainval`` makes
stage 2 write ``labels_trainval.h5`` for its ``train`` entry, which is the file stage 3 reads.
"""
from __future__ import annotations

__all__ = ["imageset_of"]


def imageset_of(split: str, dataset_cfg) -> str:
    """Config split name -> ImageSets name: "train" -> dataset.train_split, "val" -> dataset.val_split,
    anything else is already an ImageSets name."""
    return {"train": dataset_cfg.train_split, "val": dataset_cfg.val_split}.get(split, split)
