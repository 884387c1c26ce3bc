"""The label HDF5 schema (docs/DESIGN.md §4): NOCS pseudo ground truth, one file per split.

Owned by the core so that stage 2 writes and stage 3 reads it without importing each other.

File ``labels_<imageset>.h5`` (:func:`label_file_name`; the split's ImageSets name, :mod:`neurocs.data.splits`) — fixed-size arrays indexed by instance ``i`` (N instances), maps of
``S x S`` pixels covering the crop ``window`` of the image (stretched; see
``neurocs.data.dataset.crop_resize`` / ``resample_map``):

====================  ======================  =============================================
dataset               dtype, shape            meaning
====================  ======================  =============================================
frame_id              S6 [N]                  KITTI frame id
row                   int32 [N]               label row in label_2 (instance id = row + 1)
window                int32 [N, 4]            x0 y0 x1 y1 (exclusive) in image pixels
box                   float64 [N, 7]          h w l x y z ry (label order, bottom centre)
bbox                  float64 [N, 4]          label 2D box x1 y1 x2 y2
truncated, occluded   float32 / int8 [N]      from the label
difficulty            int8 [N]                0 easy, 1 moderate, 2 hard, -1 none
P2                    float64 [N, 3, 4]       projection of image 2
nocs                  float16 [N, S, S, 3]    rendered NOCS in [-0.5, 0.5]
occupancy             float16 [N, S, S]       rendered accumulated opacity in [0, 1]
mask                  uint8 [N, S, S]         GT visible mask (1 = this instance)
rgb                   uint8 [N, S, S, 3]      rendered colour
done                  bool [N]                instance rendered and written (resumable runs)
====================  ======================  =============================================

Attributes: ``schema_version`` (= :data:`SCHEMA_VERSION`), ``split``, ``map_size``, ``stage1_key``,
``config`` (YAML text of the stage-2 section), ``complete`` (True only once every instance is done).
Maps are chunked one instance per chunk and gzip-compressed, so random instance reads are cheap.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

SCHEMA_VERSION = 1
# The schema's one list of datasets: name -> (dtype, shape of one instance's entry; "S" = map_size), in the
# order they are created. Creation, validation, reading and the tests all use this table.
DATASETS: dict[str, tuple[object, tuple]] = {
    "frame_id": ("S6", ()), "row": (np.int32, ()), "window": (np.int32, (4,)), "box": (np.float64, (7,)),
    "bbox": (np.float64, (4,)), "truncated": (np.float32, ()), "occluded": (np.int8, ()), "difficulty": (np.int8, ()),
    "P2": (np.float64, (3, 4)),
    "nocs": (np.float16, ("S", "S", 3)), "occupancy": (np.float16, ("S", "S")), "mask": (np.uint8, ("S", "S")),
    "rgb": (np.uint8, ("S", "S", 3)),
    "done": (bool, ()),
}
MAP_DATASETS = tuple(k for k, (_, shape) in DATASETS.items() if "S" in shape)   # nocs, occupancy, mask, rgb
INDEX_DATASETS = tuple(k for k in DATASETS if k not in MAP_DATASETS)             # the small per-instance arrays


def label_file_name(imageset: str) -> str:
    """The label file of an ImageSets split: ``labels_<imageset>.h5`` (written by stage 2, read by stage 3)."""
    return f"labels_{imageset}.h5"


class LabelFileError(RuntimeError):
    """A label file is missing, truncated, incomplete or of another schema. The message names it."""


@dataclass
class LabelInstance:
    frame_id: str
    row: int
    window: np.ndarray      # [4] int
    box: np.ndarray         # [7] h w l x y z ry
    bbox: np.ndarray        # [4]
    truncated: float
    occluded: int
    difficulty: int
    P2: np.ndarray          # [3, 4]
    nocs: np.ndarray        # [S, S, 3] float32
    occupancy: np.ndarray   # [S, S] float32
    mask: np.ndarray        # [S, S] bool
    rgb: np.ndarray         # [S, S, 3] uint8


def create_label_file(path: str | Path, n: int, map_size: int, split: str, stage1_key: str, config_yaml: str,
                      compression_level: int = 4) -> h5py.File:
    """Create an (incomplete) label file for n instances; the caller fills it and calls :func:`mark_complete`."""
    S = int(map_size)
    f = h5py.File(path, "w")
    f.attrs.update(schema_version=SCHEMA_VERSION, split=split, map_size=S, stage1_key=stage1_key,
                   config=config_yaml, complete=False, num_instances=n)
    gz = dict(compression="gzip", compression_opts=compression_level)
    for name, (dtype, shape) in DATASETS.items():
        shape = tuple(S if d == "S" else d for d in shape)
        if name in MAP_DATASETS:      # one instance per chunk, compressed
            kw = dict(chunks=(1, *shape), **gz) if n else {}
        elif name == "done":
            kw = dict(chunks=(min(max(n, 1), 4096),)) if n else {}
        else:
            kw = {}
        f.create_dataset(name, (n, *shape), dtype=dtype, **kw)
    return f


def mark_complete(f: h5py.File) -> None:
    done = f["done"][...]
    if not done.all():
        raise LabelFileError(f"{f.filename}: {int((~done).sum())} of {len(done)} instances not rendered")
    f.attrs["complete"] = True
    f.flush()


def open_label_file(path: str | Path, require_complete: bool = True) -> h5py.File:
    """Open and validate a label file: readable, this schema version, every dataset present, complete."""
    path = Path(path)
    if not path.exists():
        raise LabelFileError(f"{path}: label file not found")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        if "unable to lock file" in str(e):
            raise LabelFileError(f"{path}: in use: another process holds it open for writing (a stage 2 still "
                                 f"running?); wait for it to finish") from None
        raise LabelFileError(f"{path}: not a readable HDF5 file (truncated or corrupt?): {e}") from None
    try:
        ver = f.attrs.get("schema_version")
        if ver is None or int(ver) != SCHEMA_VERSION:
            raise LabelFileError(f"{path}: schema version {ver if ver is None else int(ver)}, this code reads version {SCHEMA_VERSION}; "
                                 "re-run stage 2 (neurocs-pipeline run --stages 2 --force)")
        need = tuple(DATASETS)
        missing = [k for k in need if k not in f]
        if missing:
            raise LabelFileError(f"{path}: missing datasets {missing}")
        n = len(f["row"])
        bad = [k for k in need if f[k].shape[0] != n]
        if bad:
            raise LabelFileError(f"{path}: datasets {bad} do not have {n} rows")
        if require_complete and not bool(f.attrs.get("complete", False)):
            raise LabelFileError(f"{path}: incomplete label file (stage 2 was interrupted); re-run stage 2")
    except LabelFileError:
        f.close()
        raise
    return f


def read_instance(f: h5py.File, i: int) -> LabelInstance:
    try:
        return _read_instance(f, i)
    except OSError as e:  # a damaged chunk: the gzip filter fails
        raise LabelFileError(f"{f.filename}: instance {i} cannot be read ({e}); the file is damaged: "
                             f"re-run stage 2 (neurocs-pipeline run --stages 2 --force)") from None


def _read_instance(f: h5py.File, i: int) -> LabelInstance:
    b = f["box"][i]
    return LabelInstance(
        frame_id=f["frame_id"][i].decode(), row=int(f["row"][i]), window=f["window"][i], box=b, bbox=f["bbox"][i],
        truncated=float(f["truncated"][i]), occluded=int(f["occluded"][i]), difficulty=int(f["difficulty"][i]),
        P2=f["P2"][i], nocs=f["nocs"][i].astype(np.float32), occupancy=f["occupancy"][i].astype(np.float32),
        mask=f["mask"][i].astype(bool), rgb=f["rgb"][i])


def read_index(f: h5py.File) -> dict[str, np.ndarray]:
    """The small per-instance arrays (everything but the maps) in memory."""
    out = {k: f[k][...] for k in INDEX_DATASETS if k != "frame_id"}
    out["frame_id"] = np.array([x.decode() for x in f["frame_id"][...]])
    return out
