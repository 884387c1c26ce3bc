"""Quality of the NOCS pseudo labels, measured against the synthetic world's exact NOCS.

Per instance of a label file, at map resolution (``S x S`` over the stored window; native crops resampled
with ``crop_resize(..., nearest=True)``):

* **evaluated pixels** = GT visible mask (the stored ``mask``) and the exact visible mask;
* **error** of a NOCS value ``o`` at a pixel = ``|| (o - o_exact) * [l, h, w] || * 100`` in centimetres;
* **rendered**: the stored NOCS at evaluated pixels whose rendered occupancy > 0.5; coverage = GT-mask
  pixels with occupancy > 0.5 / GT-mask pixels;
* **lidar** (the raw alternative a user would otherwise train on): every Lidar point inside the box
  (``InstanceView.lidar_nocs`` at ``lidar_uv``) whose nearest native pixel is visible (GT and exact mask),
  against the exact NOCS of that native pixel (so the figure measures the points themselves, not the
  resampling to the map); coverage = GT-mask *map* pixels holding at least one point / GT-mask pixels;
* **depth** (completion): ``depth_nocs`` where ``depth_valid``, both resampled like the masks.

Figures per split: median and 90th percentile of the error over all pixels (points) of all instances of
a bucket, and the pixel-weighted coverage, for the buckets ``all``, distance of the box centre (camera
depth ``z``: ``0-20``, ``20-40``, ``40+`` m) and KITTI occlusion level (``occ0``, ``occ1``, ``occ2``).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, NamedTuple

import numpy as np
from neurocs.utils.progress import progress_bar as tqdm  # tqdm on a terminal, a line every N s in a log

from neurocs import geometry as geo
from neurocs.data import labels_h5
from neurocs.data.dataset import InstanceView, KittiDataset, crop_resize, instance_view

__all__ = [
    "OCC_THRESHOLD", "DIST_BINS", "nocs_error_cm", "LidarSample", "lidar_sample", "InstanceQuality", "instance_quality", "map_pixel_of_uv",
    "SourceStats", "BucketStats", "QualityAccumulator", "SplitQuality", "evaluate_label_file",
    "format_table", "write_quality_json", "write_panel", "bucket_names",
]

OCC_THRESHOLD = 0.5                                   # a rendered pixel is labelled where occupancy > this
DIST_BINS = ((0.0, 20.0, "0-20m"), (20.0, 40.0, "20-40m"), (40.0, float("inf"), "40+m"))
SOURCES = ("rendered", "lidar", "depth")


def nocs_error_cm(pred: np.ndarray, exact: np.ndarray, size_lhw) -> np.ndarray:
    """|| (pred - exact) * [l, h, w] || * 100: [..., 3], [..., 3], [3] -> [...] centimetres."""
    d = (np.asarray(pred, np.float64) - np.asarray(exact, np.float64)) * np.asarray(size_lhw, np.float64)
    return np.linalg.norm(d, axis=-1) * 100.0


def map_pixel_of_uv(uv: np.ndarray, window, map_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Map pixel (row i, column j) that contains image point uv [M, 2] for a map of ``S x S`` over window.

    Inverse of ``crop_pixel_centres``: pixel j spans image u in ``[x0 + j sx - 0.5, x0 + (j + 1) sx - 0.5)``.
    Returns (i [M], j [M], inside [M] bool)."""
    x0, y0, x1, y1 = (float(v) for v in window)
    S = int(map_size)
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    j = np.floor((uv[:, 0] + 0.5 - x0) * S / (x1 - x0)).astype(np.int64)
    i = np.floor((uv[:, 1] + 0.5 - y0) * S / (y1 - y0)).astype(np.int64)
    inside = (i >= 0) & (i < S) & (j >= 0) & (j < S)
    return np.clip(i, 0, S - 1), np.clip(j, 0, S - 1), inside


class LidarSample(NamedTuple):
    i: np.ndarray          # [M] map row of each point (inside the map)
    j: np.ndarray          # [M] map column
    nocs: np.ndarray       # [M, 3] the points' NOCS
    exact: np.ndarray      # [M, 3] exact NOCS at each point's nearest native pixel
    valid: np.ndarray      # [M] bool: that native pixel is visible (GT and exact mask)


def lidar_sample(view: InstanceView, map_size: int) -> LidarSample:
    """The Lidar points of a view that fall inside its map, with the exact NOCS of their native pixel."""
    i, j, inside = map_pixel_of_uv(view.lidar_uv, view.window, map_size)
    uv = np.asarray(view.lidar_uv, np.float64)[inside]
    h, w = view.visible.shape
    cu = np.clip(np.round(uv[:, 0]).astype(np.int64) - view.window[0], 0, w - 1)
    cv = np.clip(np.round(uv[:, 1]).astype(np.int64) - view.window[1], 0, h - 1)
    valid = view.visible[cv, cu] & view.exact_mask[cv, cu]
    return LidarSample(i[inside], j[inside], view.lidar_nocs[inside].astype(np.float64),
                       view.exact_nocs[cv, cu].astype(np.float64), valid)


class InstanceQuality(NamedTuple):
    err: dict            # source -> [K] float64 errors in cm (pixels or points)
    labelled: dict       # source -> number of GT-mask pixels that get a label from the source
    mask_pixels: int     # GT-mask pixels at map resolution


def instance_quality(nocs: np.ndarray, occupancy: np.ndarray, mask: np.ndarray, exact_nocs: np.ndarray,
                     exact_mask: np.ndarray, size_lhw, lidar: LidarSample | None = None,
                     depth: tuple[np.ndarray, np.ndarray] | None = None) -> InstanceQuality:
    """Errors and coverage of one instance, everything at map resolution [S, S].

    nocs [S, S, 3] / occupancy [S, S]: the rendered label; mask [S, S] bool: GT visible mask;
    exact_nocs [S, S, 3] / exact_mask [S, S]: exact NOCS and visible mask resampled to the map;
    lidar: :class:`LidarSample` (errors at native pixels, coverage on the map); depth: (depth_nocs
    [S, S, 3], depth_valid [S, S] bool) resampled to the map."""
    mask = np.asarray(mask, bool)
    ev = mask & np.asarray(exact_mask, bool)
    err, lab = {}, {}
    on = np.asarray(occupancy) > OCC_THRESHOLD
    sel = ev & on
    err["rendered"] = nocs_error_cm(nocs[sel], exact_nocs[sel], size_lhw)
    lab["rendered"] = int((mask & on).sum())
    if lidar is not None:
        v = np.asarray(lidar.valid, bool)
        err["lidar"] = nocs_error_cm(lidar.nocs[v], lidar.exact[v], size_lhw)
        hit = np.zeros_like(mask)
        hit[lidar.i, lidar.j] = True
        lab["lidar"] = int((hit & mask).sum())
    if depth is not None:
        dn, dv = depth
        dv = np.asarray(dv, bool)
        err["depth"] = nocs_error_cm(dn[ev & dv], exact_nocs[ev & dv], size_lhw)
        lab["depth"] = int((mask & dv).sum())
    return InstanceQuality(err, lab, int(mask.sum()))


def view_quality(label: labels_h5.LabelInstance, view: InstanceView) -> InstanceQuality:
    """:func:`instance_quality` of a stored label against the exact NOCS of its view (same window)."""
    if view.exact_nocs is None or view.exact_mask is None:
        raise ValueError(f"instance {view.frame_id}/{view.row}: no exact NOCS (not the synthetic world)")
    S = label.nocs.shape[0]
    h, w = view.visible.shape
    win = (0, 0, w, h)
    ex_n = crop_resize(view.exact_nocs, win, (S, S), nearest=True)
    ex_m = crop_resize(view.exact_mask, win, (S, S), nearest=True)
    dn = crop_resize(view.depth_nocs, win, (S, S), nearest=True)
    dv = crop_resize(view.depth_valid, win, (S, S), nearest=True)
    return instance_quality(label.nocs, label.occupancy, label.mask, ex_n, ex_m,
                            geo.dims_hwl_to_lhw(label.box[:3]), lidar_sample(view, S), (dn, dv))


# ------------------------------------------------------------------------------------------------------
# Aggregation
# ------------------------------------------------------------------------------------------------------
@dataclass
class SourceStats:
    median_cm: float | None     # median error (None: no labelled pixel)
    p90_cm: float | None        # 90th-percentile error
    coverage: float | None      # labelled GT-mask pixels / GT-mask pixels
    samples: int                # pixels (points for Lidar) in the error figures


@dataclass
class BucketStats:
    instances: int
    mask_pixels: int
    sources: dict[str, SourceStats] = field(default_factory=dict)


def bucket_names(depth_z: float, occluded: int) -> list[str]:
    """Buckets an instance belongs to: all, its distance bin, its occlusion level (0/1/2)."""
    out = ["all"]
    out += [name for lo, hi, name in DIST_BINS if lo <= depth_z < hi]
    if occluded in (0, 1, 2):
        out.append(f"occ{occluded}")
    return out


class QualityAccumulator:
    """Collects per-instance errors into buckets; :meth:`result` gives the figures."""

    def __init__(self):
        self._err: dict[str, dict[str, list]] = {}
        self._lab: dict[str, dict[str, int]] = {}
        self._mask: dict[str, int] = {}
        self._n: dict[str, int] = {}

    def add(self, q: InstanceQuality, depth_z: float, occluded: int) -> None:
        for b in bucket_names(depth_z, occluded):
            self._n[b] = self._n.get(b, 0) + 1
            self._mask[b] = self._mask.get(b, 0) + q.mask_pixels
            for s in q.err:
                self._err.setdefault(b, {}).setdefault(s, []).append(q.err[s])
                lab = self._lab.setdefault(b, {})
                lab[s] = lab.get(s, 0) + q.labelled[s]

    def result(self) -> dict[str, BucketStats]:
        order = ["all"] + [n for _, _, n in DIST_BINS] + ["occ0", "occ1", "occ2"]
        out = {}
        for b in [o for o in order if o in self._n]:
            st = BucketStats(self._n[b], self._mask[b])
            for s in SOURCES:
                if s not in self._err.get(b, {}):
                    continue
                e = np.concatenate(self._err[b][s]) if self._err[b][s] else np.zeros(0)
                cov = self._lab[b][s] / self._mask[b] if self._mask[b] else None
                st.sources[s] = SourceStats(float(np.median(e)) if e.size else None,
                                            float(np.percentile(e, 90)) if e.size else None, cov, int(e.size))
            out[b] = st
        return out


@dataclass
class SplitQuality:
    split: str
    path: str
    buckets: dict[str, BucketStats]
    panel_items: list = field(default_factory=list, repr=False)   # (LabelInstance, InstanceView) for the PNG


def evaluate_label_file(path: str | Path, dataset: KittiDataset, progress: bool = True,
                        panel_count: int = 0) -> SplitQuality:
    """Quality of a complete label file against the exact NOCS of ``dataset`` (synthetic world; the
    views are rebuilt over the stored windows). ``panel_count`` instances (the largest masks, spread over
    the file) are kept for :func:`write_panel`."""
    acc = QualityAccumulator()
    with labels_h5.open_label_file(path) as f:
        split = str(f.attrs["split"])
        idx = labels_h5.read_index(f)
        n = len(idx["row"])
        by_frame: dict[str, list[int]] = {}
        for i in range(n):
            by_frame.setdefault(idx["frame_id"][i], []).append(i)
        keep: list = []
        for fid in tqdm(sorted(by_frame), desc=f"stage2 quality {split}", unit="frame", disable=not progress,
                        leave=False):
            frame = dataset.frame(fid)
            if frame.exact is None:
                raise ValueError(f"{path}: frame {fid} has no exact NOCS (quality needs the synthetic world)")
            for i in by_frame[fid]:
                lab = labels_h5.read_instance(f, i)
                view = instance_view(frame, lab.row, window=tuple(int(v) for v in lab.window))
                q = view_quality(lab, view)
                acc.add(q, float(view.center[2]), int(lab.occluded))
                if panel_count:
                    keep.append((q.mask_pixels, i, lab, view))
        items = []
        if panel_count and keep:
            keep.sort(key=lambda t: -t[0])
            top = keep[: max(panel_count * 3, panel_count)]
            pick = np.linspace(0, len(top) - 1, min(panel_count, len(top))).round().astype(int)
            items = [(top[k][2], top[k][3]) for k in sorted(set(pick.tolist()))]
    return SplitQuality(split, str(path), acc.result(), items)


# ------------------------------------------------------------------------------------------------------
# Output
# ------------------------------------------------------------------------------------------------------
def _fmt(v, pct=False):
    if v is None:
        return "    -"
    return f"{100 * v:5.1f}" if pct else f"{v:5.1f}"


def format_table(results: Iterable[SplitQuality]) -> str:
    """A plain-text table: per split and bucket, median / p90 error (cm) and coverage (%) per source."""
    head = (f"{'split':8s} {'bucket':7s} {'inst':>5s} {'maskpx':>7s} |"
            + "|".join(f" {s:^23s} " for s in SOURCES))
    sub = f"{'':8s} {'':7s} {'':>5s} {'':>7s} |" + "|".join(f" {'med':>5s} {'p90':>5s} {'cov%':>5s} {'n':>5s} "
                                                             for _ in SOURCES)
    lines = ["NOCS error x size (cm) against the exact NOCS; cov = GT-mask pixels that get a label", head, sub,
             "-" * len(sub)]
    for r in results:
        for b, st in r.buckets.items():
            cells = []
            for s in SOURCES:
                x = st.sources.get(s)
                if x is None:
                    cells.append(f" {'':23s} ")
                else:
                    n = x.samples if x.samples < 100000 else f"{x.samples / 1e3:.0f}k"
                    cells.append(f" {_fmt(x.median_cm)} {_fmt(x.p90_cm)} {_fmt(x.coverage, True)} {n!s:>5s} ")
            lines.append(f"{r.split:8s} {b:7s} {st.instances:5d} {st.mask_pixels:7d} |" + "|".join(cells))
    return "\n".join(lines)


def quality_json(results: Iterable[SplitQuality]) -> dict:
    return {r.split: {"path": r.path, "buckets": {b: asdict(st) for b, st in r.buckets.items()}} for r in results}


def write_quality_json(path: str | Path, results: Iterable[SplitQuality]) -> None:
    from neurocs.data.kitti import atomic_write_text
    atomic_write_text(path, json.dumps(quality_json(results), indent=2) + "\n")


def _nocs_rgb(nocs, mask):
    try:
        from neurocs.viz import nocs_to_rgb
        return nocs_to_rgb(nocs, mask)
    except ImportError:  # the viz module is optional
        rgb = np.clip(np.round((np.asarray(nocs, np.float64) + 0.5) * 255), 0, 255).astype(np.uint8)
        rgb[~np.asarray(mask, bool)] = 0
        return rgb


def error_colour(err_cm: np.ndarray, valid: np.ndarray, max_cm: float = 20.0) -> np.ndarray:
    """Error map [S, S] cm -> RGB uint8 (cv2 TURBO colormap over [0, max_cm]); invalid pixels black."""
    import cv2
    v = np.clip(np.nan_to_num(err_cm) / max_cm, 0, 1)
    rgb = cv2.applyColorMap(np.round(v * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[:, :, ::-1].copy()
    rgb[~valid] = 0
    return rgb


def write_panel(path: str | Path, items, scale: int = 2, max_cm: float = 20.0) -> None:
    """PNG panel, one row per (LabelInstance, InstanceView): image crop | GT mask | rendered NOCS (occupancy
    > 0.5) | exact NOCS | error map (0 .. max_cm cm, TURBO)."""
    import cv2
    from neurocs.data.kitti import write_png

    rows, names = [], []
    for lab, view in items:
        S = lab.nocs.shape[0]
        h, w = view.visible.shape
        win = (0, 0, w, h)
        img = crop_resize(view.image, win, (S, S))
        m = lab.mask
        gt = np.repeat((m * 255).astype(np.uint8)[..., None], 3, -1)
        on = lab.occupancy > OCC_THRESHOLD
        ex_n = crop_resize(view.exact_nocs, win, (S, S), nearest=True)
        ex_m = crop_resize(view.exact_mask, win, (S, S), nearest=True)
        err = nocs_error_cm(lab.nocs, ex_n, geo.dims_hwl_to_lhw(lab.box[:3]))
        tiles = [img, gt, _nocs_rgb(lab.nocs, on), _nocs_rgb(ex_n, ex_m), error_colour(err, on & ex_m & m, max_cm)]
        rows.append([cv2.resize(t, (S * scale, S * scale), interpolation=cv2.INTER_NEAREST) for t in tiles])
        names.append(f"{lab.frame_id}/{lab.row}")
    if not rows:
        return
    from neurocs.viz import titled_grid
    write_png(path, titled_grid(rows, ["crop", "GT mask", "label NOCS", "exact NOCS",
                                       f"error 0-{max_cm:g} cm"], row_titles=names))
