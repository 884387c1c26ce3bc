"""KINS amodal instance masks (COCO-style json) for KITTI: read once, indexed by frame, decoded on demand.

The two generations of KINS files (Qi et al., CVPR 2019; field names as the public KINS loaders read
them, see docs/SCALING.md "Real KITTI"):

=====================  ==========================================  =========================================
                       2019: ``instances_train.json`` / ``_val``   2020: ``update_train_2020.json`` / ``_test``
=====================  ==========================================  =========================================
visible (inmodal) mask ``inmodal_seg`` (RLE)                       ``i_segm``
amodal mask            ``segmentation`` (polygons)                 ``a_segm``
visible / amodal box   ``inmodal_bbox`` / ``bbox``                 ``i_bbox`` / ``a_bbox``
depth order            ``layer_order``                             ``oco_id`` (occlusion cluster), ``ico_id``
                                                                   (order in it, 0 = overlaps nothing)
=====================  ==========================================  =========================================

Masks are COCO RLE (compressed string or uncompressed ``counts`` list) or polygons, whichever the file
holds; boxes are ``x, y, w, h`` in pixels. A plain COCO file with only ``segmentation`` is read with that
mask as both visible and amodal. Categories: ``categories[]`` of the file, matched by *name* to KITTI
label types (:data:`KINS_NAME_TO_KITTI`); without a ``categories`` list KINS's ids are assumed
(:data:`KINS_CATEGORIES`: 1 cyclist, 2 pedestrian, 3 rider, 4 car, 5 tram, 6 truck, 7 van, 8 misc). A label
row is matched only to annotations of its own category, so a pedestrian mask never lands on a car row.

Frames: an annotation's ``image_id`` refers to ``images[].id``; the frame is the number in
``images[].file_name`` (``000123.png``, ``training/image_2/000123.png`` ...). KINS image ids are **not**
KITTI frame numbers. Only when the file has no ``images`` list is ``image_id`` taken as the frame number
(a warning says so).

Memory: the json is parsed once per process (:func:`load_kins`, cached by path, size and mtime); the
parsed tree is dropped and each annotation keeps its masks encoded (polygons as float32 arrays, RLE as
compressed bytes) until :meth:`KinsIndex.decode` rasterizes one with pycocotools — the library KINS's own
tools and every COCO user rasterize with (its polygon rule: a pixel is inside when its centre is, with
coordinates in pixel-edge units).
"""
from __future__ import annotations

import json
import os
import re
import threading
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
from pycocotools import mask as mask_utils

from neurocs.utils.atomic import atomic_path
from neurocs.data.kitti import KittiFormatError, box_iou_2d, match_boxes_greedy

__all__ = ["read_kins_masks", "write_kins_json", "KINS_CATEGORIES", "KINS_NAME_TO_KITTI", "KinsAnnotation", "KinsIndex", "FrameMatch", "load_kins",
           "clear_cache", "rle_encode", "rle_decode", "decode_segmentation", "box_iou_2d", "match_frame",
           "MIN_IOU", "KinsFormatError"]

KINS_CATEGORIES = {1: "cyclist", 2: "pedestrian", 3: "rider", 4: "car", 5: "tram", 6: "truck", 7: "van", 8: "misc"}
# KINS category name -> KITTI label type (KINS's "rider" is KITTI's Person_sitting class)
KINS_NAME_TO_KITTI = {"cyclist": "Cyclist", "pedestrian": "Pedestrian", "rider": "Person_sitting", "car": "Car",
                      "tram": "Tram", "truck": "Truck", "van": "Van", "misc": "Misc",
                      "person_sitting": "Person_sitting"}
KITTI_TO_KINS_ID = {"Cyclist": 1, "Pedestrian": 2, "Person_sitting": 3, "Car": 4, "Tram": 5, "Truck": 6, "Van": 7,
                    "Misc": 8}
MIN_IOU = 0.5


class KinsFormatError(KittiFormatError):
    """A KINS json is malformed; the message names the file (and annotation)."""


# ------------------------------------------------------------------------------------------ masks
def rle_encode(mask: np.ndarray) -> dict:
    """bool [H, W] -> uncompressed COCO RLE (column-major runs, starting with a run of zeros)."""
    flat = np.asarray(mask, bool).T.ravel()
    if flat.size == 0:
        return {"counts": [], "size": [int(mask.shape[0]), int(mask.shape[1])]}
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    runs = np.diff(np.concatenate([[0], change, [flat.size]])).tolist()
    if flat[0]:
        runs = [0] + runs
    return {"counts": [int(r) for r in runs], "size": [int(mask.shape[0]), int(mask.shape[1])]}


def _to_rle(seg, height: int, width: int) -> dict:
    """Polygons / uncompressed RLE / compressed RLE -> one compressed pycocotools RLE."""
    if isinstance(seg, dict):
        counts = seg["counts"]
        size = [int(s) for s in seg.get("size", (height, width))]
        if size != [height, width]:
            raise ValueError(f"RLE size {size} does not match the image {[height, width]}")
        if isinstance(counts, (list, np.ndarray)):
            counts = [int(c) for c in counts]
            if sum(counts) != height * width:
                raise ValueError(f"RLE counts sum to {sum(counts)}, the image has {height * width} pixels")
            return mask_utils.frPyObjects({"counts": counts, "size": size}, height, width)
        return {"counts": counts.encode() if isinstance(counts, str) else counts, "size": size}
    polys = [np.asarray(p, np.float64).ravel() for p in seg]
    polys = [p for p in polys if p.size >= 6]       # < 3 vertices: no area (pycocotools reads 4 values as a box)
    if not polys:
        return mask_utils.encode(np.zeros((height, width), np.uint8, order="F"))
    for p in polys:
        if p.size % 2:
            raise ValueError(f"polygon with an odd number of coordinates ({p.size})")
    return mask_utils.merge(mask_utils.frPyObjects(polys, height, width))


def decode_segmentation(seg, height: int, width: int) -> np.ndarray:
    """Polygons (list of [x0, y0, x1, y1, ...], pixel-edge coordinates) or COCO RLE -> bool mask [H, W],
    rasterized by pycocotools."""
    rle = _to_rle(seg, height, width)
    with warnings.catch_warnings():   # pycocotools 2.0.x on numpy 2: a DeprecationWarning about np.array(copy=False)
        warnings.simplefilter("ignore", DeprecationWarning)
        return mask_utils.decode(rle).astype(bool)


def rle_decode(rle: dict, height: int, width: int) -> np.ndarray:
    """COCO RLE (uncompressed ``counts`` list or compressed string) -> bool mask [H, W] (pycocotools)."""
    return decode_segmentation(rle, height, width)


# ------------------------------------------------------------------------------------------ index
_SEG_KEYS = ("i_segm", "a_segm", "inmodal_seg", "segmentation", "amodal_seg")


def _compact_hook(d: dict) -> dict:
    """json object_hook: shrink masks while the file is parsed, so that only one annotation's Python
    floats are alive at a time (RLE counts lists -> int64 arrays, polygons -> float32 arrays). Anything
    malformed is left as it is, for :func:`_compact` to report with the annotation's id."""
    c = d.get("counts")
    if isinstance(c, list) and "size" in d:
        try:
            d["counts"] = np.asarray(c, np.int64)
        except (TypeError, ValueError, OverflowError):
            pass
        return d
    for k in _SEG_KEYS:
        v = d.get(k)
        if isinstance(v, list):
            try:
                d[k] = [np.asarray(p, np.float32) for p in v]
            except (TypeError, ValueError, OverflowError):
                pass
    return d


def _compact(seg):
    """Keep a segmentation small: polygons -> float32 arrays, RLE counts lists -> compressed bytes."""
    if seg is None:
        return None
    if isinstance(seg, dict):
        counts = seg.get("counts")
        if isinstance(counts, (list, np.ndarray)):
            h, w = (int(s) for s in seg["size"])
            return _to_rle(seg, h, w)
        if isinstance(counts, str):
            return {"counts": counts.encode(), "size": [int(s) for s in seg["size"]]}
        return seg
    if isinstance(seg, list):
        return [np.asarray(p, np.float32) for p in seg]
    raise TypeError(f"segmentation of type {type(seg).__name__} (expected polygons or RLE)")


@dataclass
class KinsAnnotation:
    ann_id: int
    kitti_type: str        # KITTI label type of its category ("" = none)
    box: np.ndarray        # [4] x1 y1 x2 y2: the amodal box (a_bbox / bbox), else the visible one
    visible: object        # encoded visible mask (compressed RLE dict or list of float32 polygons)
    amodal: object         # encoded amodal mask
    layer: int             # depth order (layer_order / ico_id); smaller = closer
    cluster: int           # occlusion cluster (oco_id), -1 = none


@dataclass
class KinsIndex:
    """A KINS json parsed once: annotations grouped by KITTI frame id (``"000123"``)."""
    path: Path
    generation: str                    # "kins2019", "kins2020" or "coco"
    frames: dict[str, list[KinsAnnotation]]
    heights: dict[str, tuple[int, int]]   # frame -> (H, W) from images[] (when given)
    image_ids_are_frames: bool         # True: no images[] in the file, image_id taken as the frame number
    stats: dict = field(default_factory=dict)

    def annotations(self, fid: str) -> list[KinsAnnotation] | None:
        """The frame's annotations; None when the file does not list the frame at all."""
        return self.frames.get(fid)

    def decode(self, seg, shape) -> np.ndarray:
        H, W = shape
        try:
            return decode_segmentation(seg, H, W)
        except (KeyError, TypeError, ValueError) as e:
            raise KinsFormatError(f"{self.path}: bad segmentation: {e}") from None


_FRAME_RE = re.compile(r"(\d+)$")


def _frame_of_file_name(name: str) -> str | None:
    stem = os.path.splitext(os.path.basename(str(name)))[0]
    m = _FRAME_RE.search(stem)
    return f"{int(m.group(1)):06d}" if m else None


def _box_xyxy(b, path, aid) -> np.ndarray:
    if b is None:
        return None
    b = np.asarray(b, np.float64).ravel()
    if b.size != 4 or not np.isfinite(b).all():
        raise KinsFormatError(f"{path}: annotation {aid}: box {b.tolist()} is not 4 finite numbers (x, y, w, h)")
    return np.array([b[0], b[1], b[0] + b[2], b[1] + b[3]])


def parse_kins(path) -> KinsIndex:
    """Parse a KINS (2019 or 2020) or plain COCO instance json into a :class:`KinsIndex`."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = json.load(f, object_hook=_compact_hook)
    except FileNotFoundError:
        raise KinsFormatError(f"{path}: KINS json not found (dataset.kins_json, relative to training/)") from None
    except (OSError, ValueError, RecursionError) as e:     # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise KinsFormatError(f"{path}: cannot read KINS json: {e}") from None
    if not isinstance(data, dict) or "annotations" not in data:
        raise KinsFormatError(f"{path}: not a COCO-style json (no 'annotations' list)")
    try:
        return _index(path, data)
    except KinsFormatError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError, IndexError) as e:
        what = f"missing key {e}" if isinstance(e, KeyError) else str(e).splitlines()[0] if str(e) else type(e).__name__
        raise KinsFormatError(f"{path}: not a KINS / COCO instance json as expected ({what}); the file must hold "
                              f"'images' (id, file_name), 'annotations' (image_id, category_id, masks, box) and "
                              f"'categories' (id, name) lists") from None


def _index(path: Path, data: dict) -> KinsIndex:
    """The :class:`KinsIndex` of a parsed json (a dict with 'annotations'); raises on malformed entries."""
    anns = data.pop("annotations")
    if not isinstance(anns, list):
        raise KinsFormatError(f"{path}: 'annotations' is a {type(anns).__name__}, expected a list")
    images = data.pop("images", None)
    cats = data.pop("categories", None)
    del data
    # categories: by name when the file lists them, else KINS's own ids
    if cats:
        cat_type = {}
        for c in cats:
            name = str(c.get("name", "")).strip().lower()
            cat_type[int(c["id"])] = KINS_NAME_TO_KITTI.get(name, "")
    else:
        cat_type = {k: KINS_NAME_TO_KITTI[v] for k, v in KINS_CATEGORIES.items()}
    # images: image_id -> frame id through file_name
    id_to_frame: dict[int, str] = {}
    heights: dict[str, tuple[int, int]] = {}
    unparsed = []
    if images is not None:
        seen: dict[str, int] = {}
        for im in images:
            fid = _frame_of_file_name(im.get("file_name", ""))
            if fid is None:
                unparsed.append(str(im.get("file_name")))
                continue
            iid = int(im["id"])
            if fid in seen and seen[fid] != iid:
                raise KinsFormatError(f"{path}: images {seen[fid]} and {iid} both name frame {fid} "
                                      f"(file_name {im.get('file_name')!r})")
            seen[fid] = iid
            id_to_frame[iid] = fid
            if "height" in im and "width" in im:
                heights[fid] = (int(im["height"]), int(im["width"]))
        if images and not id_to_frame:
            raise KinsFormatError(f"{path}: no images[].file_name holds a KITTI frame number "
                                  f"(e.g. {unparsed[:3]}); expected names like 000123.png")
        frames: dict[str, list[KinsAnnotation]] = {fid: [] for fid in id_to_frame.values()}
    else:
        warnings.warn(f"{path}: no 'images' list: taking annotation image_id as the KITTI frame number")
        frames = {}
    generation = "coco"
    orphans = 0
    per_cat: dict[str, int] = {}
    for i, a in enumerate(anns):
        aid = a.get("id", i)
        iid = a.get("image_id")
        if iid is None:
            raise KinsFormatError(f"{path}: annotation {aid} has no image_id")
        if images is not None:
            fid = id_to_frame.get(int(iid))
            if fid is None:
                orphans += 1
                continue
        else:
            fid = f"{int(iid):06d}"
        if "i_segm" in a or "a_segm" in a:
            generation = "kins2020"
            vis, amo = a.get("i_segm"), a.get("a_segm")
            box = a.get("a_bbox", a.get("bbox", a.get("i_bbox")))
        elif "inmodal_seg" in a:
            generation = "kins2019" if generation == "coco" else generation
            vis, amo = a.get("inmodal_seg"), a.get("segmentation")
            box = a.get("bbox", a.get("inmodal_bbox"))
        else:
            vis = amo = a.get("segmentation")
            box = a.get("bbox")
        if vis is None and amo is None:
            raise KinsFormatError(f"{path}: annotation {aid} has no mask (i_segm / inmodal_seg / segmentation)")
        vis = amo if vis is None else vis
        amo = vis if amo is None else amo
        try:
            cvis = _compact(vis)
            camo = cvis if amo is vis else _compact(amo)
        except (KeyError, TypeError, ValueError) as e:
            raise KinsFormatError(f"{path}: annotation {aid} has a bad segmentation: {e}") from None
        b = _box_xyxy(box, path, aid)
        if b is None:
            raise KinsFormatError(f"{path}: annotation {aid} has no box (a_bbox / bbox / i_bbox / inmodal_bbox)")
        ktype = cat_type.get(int(a.get("category_id", -1)), "")
        per_cat[ktype or "other"] = per_cat.get(ktype or "other", 0) + 1
        layer = a.get("layer_order", a.get("ico_id", 0))
        frames.setdefault(fid, []).append(KinsAnnotation(
            int(aid), ktype, b, cvis, camo, int(layer) if layer is not None else 0, int(a.get("oco_id", -1))))
        anns[i] = None          # drop the parsed tree as we go: memory stays near the compact index
    del anns
    stats = {"images": len(frames), "annotations": sum(len(v) for v in frames.values()), "orphans": orphans,
             "images_without_frame_number": len(unparsed), "by_type": dict(sorted(per_cat.items()))}
    return KinsIndex(path, generation, frames, heights, images is None, stats)


_CACHE: "OrderedDict[tuple, KinsIndex]" = OrderedDict()
_LOCK = threading.Lock()
_CACHE_SIZE = 2


def load_kins(path) -> KinsIndex:
    """The :class:`KinsIndex` of ``path``, parsed once per process (cached by resolved path, size and
    modification time, so a rewritten file is parsed again)."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise KinsFormatError(f"{p}: KINS json not found (dataset.kins_json, relative to training/)") from None
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    with _LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
        idx = parse_kins(p)
        _CACHE[key] = idx
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
        return idx


def clear_cache() -> None:
    with _LOCK:
        _CACHE.clear()


# ------------------------------------------------------------------------------------------ matching
@dataclass
class FrameMatch:
    """Label rows of one frame matched to its KINS annotations."""
    ann: list[KinsAnnotation | None]   # [N] per label row (None = no mask)
    reason: list[str]                  # [N] "" (matched), "no_frame", "no_category", "low_iou", "no_type"


def match_frame(index: KinsIndex, fid: str, types, bboxes, min_iou: float = MIN_IOU,
                image_shape=None) -> FrameMatch:
    """Match label rows (types [N], 2D boxes [N, 4] x1 y1 x2 y2) to the frame's annotations of the same
    category, greedily by IoU of the label box with the annotation's amodal box (clipped to the image
    when ``image_shape`` or the file's image size is known): KITTI 2D boxes are the projected 3D box
    clipped to the image, i.e. amodal. Pairs below ``min_iou`` are not matched."""
    n = len(types)
    anns = index.annotations(fid)
    if anns is None:
        return FrameMatch([None] * n, ["no_frame"] * n)
    out: list[KinsAnnotation | None] = [None] * n
    reason = [""] * n
    types = np.asarray(types)
    bboxes = np.asarray(bboxes, np.float64).reshape(n, 4)
    shape = image_shape or index.heights.get(fid)
    for t in set(types.tolist()):
        rows = np.flatnonzero(types == t)
        cand = [a for a in anns if a.kitti_type == t] if t else []
        if t not in KITTI_TO_KINS_ID:
            for r in rows:
                reason[r] = "no_type"
            continue
        if not cand:
            for r in rows:
                reason[r] = "no_category"
            continue
        boxes = np.stack([a.box for a in cand])
        if shape is not None:
            H, W = shape
            boxes = np.stack([np.clip(boxes[:, 0], 0, W), np.clip(boxes[:, 1], 0, H),
                              np.clip(boxes[:, 2], 0, W), np.clip(boxes[:, 3], 0, H)], 1)
        for r, ai in zip(rows, match_boxes_greedy(bboxes[rows], boxes, min_iou)):
            if ai >= 0:
                out[r] = cand[ai]
            else:
                reason[r] = "low_iou"
    return FrameMatch(out, reason)


def write_kins_json(path, frames: list[dict]) -> None:
    """Write a KINS-2020-style json (``i_segm`` / ``a_segm`` RLE, ``a_bbox`` / ``i_bbox``, KINS category ids).

    frames: list of {"image_id", "file_name", "height", "width", "masks": [(row, bbox, visible, amodal, layer
    [, kitti_type])]} (type "Car" when left out); visible / amodal are bool masks [H, W] or uncompressed RLE
    dicts (:func:`rle_encode`). ``bbox`` is the label's 2D box x1 y1 x2 y2 (written as x, y, w, h)."""
    write_kins_json_stream(path, lambda: iter(frames))


def write_kins_json_stream(path, frames: Callable[[], Iterable[dict]]) -> None:
    """:func:`write_kins_json` with ``frames()`` giving the frames anew on each call (it is read twice:
    images, then annotations), one at a time: memory does not grow with the number of frames. The bytes
    are those of ``json.dumps({"images", "annotations", "categories"}, separators=(",", ":"))``; written
    to a temporary file and renamed (:mod:`neurocs.utils.atomic`)."""
    def rle(m):
        return m if isinstance(m, dict) else rle_encode(m)

    def vis_box(r):
        x, y, w, h = mask_utils.toBbox(_to_rle(r, *r["size"])).tolist()
        return [float(x), float(y), float(w), float(h)]

    def dumps(obj) -> str:
        return json.dumps(obj, separators=(",", ":"))

    with atomic_path(path) as tmp, open(tmp, "w") as out:
        out.write('{"images":[')
        for i, f in enumerate(frames()):
            out.write(("," if i else "") + dumps({"id": int(f["image_id"]), "file_name": f["file_name"],
                                                  "height": f["height"], "width": f["width"]}))
        out.write('],"annotations":[')
        aid = 1
        for f in frames():
            for m in f["masks"]:
                row, bbox, vis, amo, layer = m[:5]
                ktype = m[5] if len(m) > 5 else "Car"
                x1, y1, x2, y2 = [float(v) for v in bbox]
                vis, amo = rle(vis), rle(amo)
                box = [x1, y1, x2 - x1, y2 - y1]
                out.write(("," if aid > 1 else "") + dumps(
                    {"id": aid, "image_id": int(f["image_id"]), "category_id": KITTI_TO_KINS_ID.get(ktype, 8),
                     "label_row": int(row), "bbox": box, "a_bbox": box, "i_bbox": vis_box(vis),
                     "i_segm": vis, "a_segm": amo, "area": int(sum(vis["counts"][1::2])),
                     "layer_order": int(layer), "iscrowd": 0}))
                aid += 1
        out.write('],"categories":' + dumps([{"id": k, "name": v} for k, v in KINS_CATEGORIES.items()]) + "}")


def read_kins_masks(path, frame, labels, image_shape, min_iou: float = 0.5):
    """Masks of one frame (``"000123"`` or 123) from a KINS json, matched to label rows of the same
    category by 2D IoU (:func:`match_frame`; the json is parsed once per process).

    Returns (visible [N, H, W] bool, amodal [N, H, W] bool, layer [N] int, -1 where unmatched)."""
    idx = load_kins(path)
    fid = f"{int(frame):06d}"
    H, W = image_shape
    n = len(labels)
    vis = np.zeros((n, H, W), bool)
    amo = np.zeros((n, H, W), bool)
    layer = np.full(n, -1, np.int64)
    m = match_frame(idx, fid, labels.type, labels.bbox, min_iou, (H, W))
    for r, a in enumerate(m.ann):
        if a is not None:
            vis[r] = idx.decode(a.visible, (H, W))
            amo[r] = vis[r] if a.amodal is a.visible else idx.decode(a.amodal, (H, W))
            layer[r] = a.layer
    return vis, amo, layer
