"""KITTI difficulty thresholds: the one home (docs/DESIGN.md §2), read by the dataset layer (the label
files' ``difficulty``) and by the evaluator (which ground truth counts at each level).

Easy / Moderate / Hard (devkit rules): 2D box height >= 40 / 25 / 25 px, occlusion level <= 0 / 1 / 2,
truncation <= 0.15 / 0.30 / 0.50. (How each consumer compares at the boundary, ``>`` or ``>=``, is that
consumer's semantics and documented there.)
"""
from __future__ import annotations

__all__ = ["MIN_HEIGHT", "MAX_OCCLUSION", "MAX_TRUNCATION"]

MIN_HEIGHT = (40, 25, 25)            # px, easy / moderate / hard
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
