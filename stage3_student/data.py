"""Training data of the student: object-centric crops from cached images + label maps from the HDF5.

A training sample is one labelled instance of ``labels_<split>.h5`` (neurocs/data/labels_h5.py):

1. the GT 2D box jittered like a detector's box (:func:`stage3_student.model.jitter_box`: shift
   ``U(-jitter_pos, jitter_pos)`` x its size per axis, log-scale ``U(-jitter_scale, jitter_scale)``), enlarged
   by ``enlarge`` into the crop window; the image is cut and resized to ``S x S``
   (:func:`stage3_student.model.crop_image`, the exact transform used at test time);
2. the label maps (over the label file's own window) are resampled onto the same window with
   :func:`neurocs.data.dataset.resample_map`: the GT mask bilinearly (a soft mask), the NOCS as the
   mask-weighted average ``resample(nocs * m) / resample(m)`` so that no background value bleeds into the
   NOCS at the silhouette; NOCS is supervised where the resampled mask > 0.5 (``nocs_valid``);
3. augmentation that keeps the geometry honest: photometric jitter (brightness, contrast, saturation,
   channel gains) and, with probability 1/2, a horizontal flip. A flipped crop is the crop of the
   mirrored image (``u -> W - 1 - u``) over the mirrored window ``(W - x1, y0, W - x0, y1)`` and shows the
   mirrored car, i.e. a car at ``(-x, y, z)`` with yaw ``pi - ry`` seen by the mirrored camera
   :func:`flip_p2`; its NOCS target is ``(o_x, o_y, -o_z)`` (geometry.flip_nocs_horizontal). The sample
   carries the window, ``P2`` and the 3D box *in the frame of the crop it holds*, so the PnP inside
   training needs no special case for flips.
4. with ``box_context``, two more input channels (:func:`stage3_student.model.box_context`) from the GT
   2D boxes of the frame's other labelled instances (every instance of the category is labelled), cut
   over the same window and mirrored with the crop.

Images are decoded once (:class:`ImageCache`) and kept in memory (the synthetic train split is ~100
frames of 1242 x 375 = 140 MB); crops are built in numpy / OpenCV, in a prefetch thread (OpenCV and
torch release the GIL) or in DataLoader worker processes (``num_workers > 0``).
"""
from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from neurocs import geometry as geo
from neurocs.utils import seeds
from neurocs.data import kitti
from neurocs.data.dataset import resample_map
from neurocs.data.labels_h5 import open_label_file, read_index

from .model import box_context, crop_image, jitter_box

__all__ = ["LabelSet", "ImageCache", "CropParams", "Batch", "flip_p2", "flip_window", "flip_box",
           "make_sample", "collate", "BatchLoader", "amodal_target"]


# ---------------------------------------------------------------------------------------------- inputs

@dataclass
class LabelSet:
    """A label file held in memory (index arrays + maps)."""
    path: Path
    frame_id: np.ndarray     # [N] str
    row: np.ndarray          # [N] int
    window: np.ndarray       # [N, 4] int: the window the maps cover
    box: np.ndarray          # [N, 7] h w l x y z ry
    bbox: np.ndarray         # [N, 4] label 2D box
    P2: np.ndarray           # [N, 3, 4]
    nocs: np.ndarray         # [N, Sm, Sm, 3] float16
    mask: np.ndarray         # [N, Sm, Sm] uint8 GT visible mask
    labelled: np.ndarray | None = None  # [N, Sm, Sm] bool: the label exists (rendered occupancy > 0.5; sparse for raw sources)
    occluded: np.ndarray | None = None  # [N] int: the label file's KITTI occlusion level (0 fully visible ... 3)
    truncated: np.ndarray | None = None  # [N] float: the label file's KITTI truncation (0 ... 1)

    def hidden(self, i: int) -> bool:
        """Whether instance i's label says part of it is hidden: occluded (level >= 1) or truncated (> 0)."""
        if self.occluded is None or self.truncated is None:
            raise ValueError(f"{self.path}: this label set carries no occlusion / truncation levels "
                             f"(stage3.mask_target = amodal_occluded needs them)")
        return bool(self.occluded[i] >= 1 or self.truncated[i] > 0)

    def __len__(self) -> int:
        return len(self.row)

    @cached_property
    def _frame_rows(self) -> dict[str, np.ndarray]:
        """frame id -> the indices of its instances in this set (built once, on first use)."""
        order = np.argsort(self.frame_id, kind="stable")
        ids, starts = np.unique(self.frame_id[order], return_index=True)
        return dict(zip(ids.tolist(), np.split(order, starts[1:])))

    def other_boxes(self, i: int) -> np.ndarray:
        """[K, 4] the label 2D boxes of the other instances of instance i's frame (held in this set)."""
        rows = self._frame_rows[self.frame_id[i]]
        return self.bbox[rows[rows != i]]

    def subset(self, idx) -> "LabelSet":
        """The instances idx (in that order)."""
        idx = np.asarray(idx, np.int64)
        take = lambda a: None if a is None else a[idx]  # noqa: E731
        return LabelSet(path=self.path, frame_id=self.frame_id[idx], row=self.row[idx], window=self.window[idx],
                        box=self.box[idx], bbox=self.bbox[idx], P2=self.P2[idx], nocs=self.nocs[idx],
                        mask=self.mask[idx], labelled=take(self.labelled), occluded=take(self.occluded),
                        truncated=take(self.truncated))

    def frame_fraction(self, fraction: float, seed: int) -> "LabelSet":
        """The instances of a seeded random ``fraction`` of the frames (at least one frame), in file order:
        a learning-curve point with whole frames, so fewer instances means fewer scenes, not thinner ones."""
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"stage3.train_fraction = {fraction}: must be in (0, 1]")
        if fraction == 1.0:
            return self
        frames = np.unique(self.frame_id)
        order = np.random.default_rng(seed).permutation(len(frames))
        keep = set(frames[order[:max(1, int(round(fraction * len(frames))))]].tolist())
        return self.subset(np.flatnonzero([f in keep for f in self.frame_id]))

    def holdout(self, fraction: float, seed: int) -> tuple["LabelSet", list[str]]:
        """(the instances of the frames kept for training, the sorted ids of the held-out frames): a seeded
        random ``fraction`` of the frames (whole frames, at least one where fraction > 0, never all) that the
        student never sees, so stage 4 can measure its errors on unseen images of the train split."""
        if not 0.0 <= fraction < 1.0:
            raise ValueError(f"stage3.holdout_fraction = {fraction}: must be in [0, 1)")
        frames = np.unique(self.frame_id)
        if fraction == 0.0:
            return self, []
        if len(frames) < 2:
            raise ValueError(f"stage3.holdout_fraction = {fraction}: the train split has {len(frames)} frame(s) with "
                             f"instances; holding any out leaves nothing to train on (set it to 0)")
        n = min(max(1, int(round(fraction * len(frames)))), len(frames) - 1)
        out = set(frames[seeds.rng(seed, "stage3", "holdout").permutation(len(frames))[:n]].tolist())
        keep = self.subset(np.flatnonzero([f not in out for f in self.frame_id]))
        return keep, sorted(str(f) for f in out)

    @staticmethod
    def load(path: str | Path) -> "LabelSet":
        """Read a complete label file (validated by neurocs.data.labels_h5.open_label_file)."""
        path = Path(path)
        with open_label_file(path) as f:
            idx = read_index(f)
            nocs = f["nocs"][...]
            mask = f["mask"][...]
            labelled = f["occupancy"][...] > 0.5
        if len(idx["row"]) == 0:
            raise ValueError(f"{path}: the label file holds no instances")
        bad = np.flatnonzero(~np.isfinite(nocs.reshape(len(nocs), -1)).all(1))
        if len(bad):
            raise ValueError(f"{path}: non-finite NOCS in instances {bad[:10].tolist()}")
        return LabelSet(path=path, frame_id=idx["frame_id"], row=idx["row"].astype(np.int64),
                        window=idx["window"].astype(np.int64), box=idx["box"], bbox=idx["bbox"], P2=idx["P2"],
                        nocs=nocs, mask=mask, labelled=labelled, occluded=idx["occluded"].astype(np.int64),
                        truncated=idx["truncated"].astype(np.float64))


class ImageCache:
    """Decoded RGB images of the frames a label set refers to, read once from ``<image_dir>/<fid>.png``."""

    def __init__(self, image_dir: str | Path, frame_ids, progress: bool = False):
        from neurocs.utils.progress import progress_bar as tqdm  # tqdm on a terminal, a line every N s in a log
        self.image_dir = Path(image_dir)
        self.images: dict[str, np.ndarray] = {}
        for fid in tqdm(sorted(set(frame_ids)), desc="decode images", disable=not progress, leave=False):
            self.images[fid] = kitti.read_image(self.image_dir / f"{fid}.png")

    @classmethod
    def from_arrays(cls, image_dir: str | Path, images: dict[str, np.ndarray]) -> "ImageCache":
        """A cache of images already in memory (fid -> [H, W, 3] uint8)."""
        c = cls(image_dir, [])
        c.images = dict(images)
        return c

    def __getitem__(self, fid: str) -> np.ndarray:
        try:
            return self.images[fid]
        except KeyError:
            raise KeyError(f"frame {fid}: image not in the cache of {self.image_dir}") from None

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.images.values())


# ---------------------------------------------------------------------------------------------- flips

def flip_p2(P2: np.ndarray, width: int) -> np.ndarray:
    """Projection of the mirrored world (``x' = -x``) into the mirrored image (``u' = W - 1 - u``):
    ``P2' = A P2 M`` with ``A = [[-1, 0, W-1], [0, 1, 0], [0, 0, 1]]`` and ``M = diag(-1, 1, 1, 1)``, i.e. row 0
    becomes ``[fx, -skew, W-1-cx, (W-1) P2[2,3] - P2[0,3]]`` and ``b' = (-b_x, b_y, b_z)``. [3, 4] -> [3, 4]."""
    P = np.asarray(P2, np.float64)
    A = np.array([[-1.0, 0.0, width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    M = np.diag([-1.0, 1.0, 1.0, 1.0])
    return A @ P @ M


def flip_window(window, width: int) -> np.ndarray:
    """Window (x0, y0, x1, y1; pixel edges, x1 exclusive) in the mirrored image: (W - x1, y0, W - x0, y1)."""
    x0, y0, x1, y1 = window
    return np.array([width - x1, y0, width - x0, y1], dtype=np.asarray(window).dtype)


def flip_box(box7: np.ndarray) -> np.ndarray:
    """KITTI box (h w l x y z ry) of the mirrored car: x -> -x, ry -> pi - ry (geometry.flip_ry_horizontal)."""
    b = np.array(box7, np.float64, copy=True)
    b[..., 3] = -b[..., 3]
    b[..., 6] = geo.flip_ry_horizontal(b[..., 6])
    return b


# ---------------------------------------------------------------------------------------------- samples

@dataclass(frozen=True)
class CropParams:
    crop_size: int = 64
    enlarge: float = 1.0
    mask_context: bool = False
    jitter_pos: float = 0.0
    jitter_scale: float = 0.0
    flip_aug: bool = False
    photometric_aug: bool = False
    box_context: bool = False
    mask_target: str = "visible"  # stage3.mask_target: visible | amodal | amodal_occluded (see make_sample)

    @staticmethod
    def from_config(sec, augment: bool) -> "CropParams":
        return CropParams(crop_size=sec.crop_size, enlarge=sec.enlarge, mask_context=sec.mask_context,
                          jitter_pos=sec.jitter_pos if augment else 0.0,
                          jitter_scale=sec.jitter_scale if augment else 0.0,
                          flip_aug=sec.flip_aug and augment, photometric_aug=sec.photometric_aug and augment,
                          box_context=sec.box_context, mask_target=sec.mask_target)


def amodal_target(mask_target: str) -> bool:
    """Whether a ``stage3.mask_target`` teaches the amodal silhouette (for every car or for the hidden ones):
    its exact validation set then judges the mask on the exact amodal mask."""
    return mask_target in ("amodal", "amodal_occluded")


def _photometric(crop: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """uint8 [S, S, 3] -> float32 [0, 1]: brightness x U(0.75, 1.25), contrast U(0.75, 1.25) about the mean,
    saturation U(0.7, 1.3) about the grey value, per-channel gain U(0.95, 1.05)."""
    x = crop.astype(np.float32) * (1.0 / 255.0)
    x = x * rng.uniform(0.75, 1.25)
    m = x.mean()
    x = (x - m) * rng.uniform(0.75, 1.25) + m
    g = x.mean(-1, keepdims=True)
    x = (x - g) * rng.uniform(0.7, 1.3) + g
    x = x * rng.uniform(0.95, 1.05, 3).astype(np.float32)
    return np.clip(x, 0.0, 1.0)


def make_sample(image: np.ndarray, labels: LabelSet, i: int, params: CropParams, rng: np.random.Generator | None,
                flip: bool | None = None) -> dict:
    """One crop with its targets (numpy). rng None = no randomness (no jitter / flip / photometric).

    flip forces (True/False) or disables the random choice. Returns a dict:
    crop [S, S, 3] float32 [0, 1] (+ 2 box-context channels with ``params.box_context``); nocs [S, S, 3] float32; mask [S, S] float32 (soft GT mask);
    nocs_valid [S, S] bool; window [4] float64; P2 [3, 4]; box [7] (h w l x y z ry) — window, P2 and box
    in the (possibly mirrored) frame of the crop; flipped bool; index int."""
    S = params.crop_size
    H, W = image.shape[:2]
    bbox = labels.bbox[i]
    if rng is not None and (params.jitter_pos > 0 or params.jitter_scale > 0):
        shift = rng.uniform(-params.jitter_pos, params.jitter_pos, 2)
        ls = rng.uniform(-params.jitter_scale, params.jitter_scale)
        bbox = jitter_box(bbox, shift, ls)
    crop, win = crop_image(image, bbox, S, params.enlarge, params.mask_context)
    ctx = box_context(win, bbox, labels.other_boxes(i), S) if params.box_context else None
    m = labels.mask[i].astype(np.float32)
    if params.mask_target == "amodal" or (params.mask_target == "amodal_occluded" and labels.hidden(i)):
        # the amodal target: the mask is the visible mask united with where the label exists (a NeRF label's
        # rendered silhouette, which fills what occluders hide), and NOCS is supervised wherever the label is;
        # amodal_occluded: only for an instance its label calls occluded or truncated (a fully visible
        # car's amodal mask is its visible mask: the label's silhouette would only add its own errors)
        lab = m if labels.labelled is None else labels.labelled[i].astype(np.float32)
        m = np.maximum(m, lab)
    else:
        # NOCS is supervised where the GT mask and the label both exist (sparse for Lidar/completion labels)
        lab = m if labels.labelled is None else m * labels.labelled[i]
    # a label-weighted average, valid where that weight survives the resampling (> 0.25 keeps single pixels)
    stack = np.concatenate([labels.nocs[i].astype(np.float32) * lab[..., None], lab[..., None]], -1)
    rs = resample_map(stack, labels.window[i], win, (S, S))
    mask = resample_map(m, labels.window[i], win, (S, S))
    nocs = rs[..., :3] / np.maximum(rs[..., 3], 1e-6)[..., None]
    valid = (rs[..., 3] > 0.25) & (mask > 0.5)
    nocs = np.where(valid[..., None], np.clip(nocs, -0.5, 0.5), 0.0).astype(np.float32)
    if flip is None:
        flip = bool(params.flip_aug and rng is not None and rng.random() < 0.5)
    window = np.asarray(win, np.float64)
    P2 = labels.P2[i].astype(np.float64)
    box = labels.box[i].astype(np.float64)
    if flip:
        crop = crop[:, ::-1]
        ctx = None if ctx is None else ctx[:, ::-1]
        nocs = geo.flip_nocs_horizontal(nocs[:, ::-1]).astype(np.float32)
        mask = mask[:, ::-1]
        valid = valid[:, ::-1]
        window = flip_window(window, W)
        P2 = flip_p2(P2, W)
        box = flip_box(box)
    if params.photometric_aug and rng is not None:
        x = _photometric(np.ascontiguousarray(crop), rng)
    else:
        x = crop.astype(np.float32) * (1.0 / 255.0)
    if ctx is not None:
        x = np.concatenate([x, ctx], -1)
    return dict(crop=np.ascontiguousarray(x), nocs=np.ascontiguousarray(nocs), mask=np.ascontiguousarray(mask),
                nocs_valid=np.ascontiguousarray(valid), window=window, P2=P2, box=box, flipped=bool(flip), index=int(i))


@dataclass
class Batch:
    crops: Tensor        # [B, 3 (+2 box context), S, S] float32 in [0, 1]
    nocs: Tensor         # [B, S, S, 3] NOCS target
    mask: Tensor         # [B, S, S] soft GT mask
    nocs_valid: Tensor   # [B, S, S] bool
    window: Tensor       # [B, 4] float64 crop window (frame of the crop)
    P2: Tensor           # [B, 3, 4] float64
    box: Tensor          # [B, 7] float64 h w l x y z ry
    flipped: Tensor      # [B] bool
    index: Tensor        # [B] int64 instance index in the label set

    def __len__(self) -> int:
        return self.crops.shape[0]

    def to(self, device) -> "Batch":
        return Batch(**{k: getattr(self, k).to(device, non_blocking=True) for k in self.__dataclass_fields__})


def collate(samples: list[dict]) -> Batch:
    st = lambda k: torch.from_numpy(np.stack([s[k] for s in samples]))  # noqa: E731
    return Batch(crops=st("crop").permute(0, 3, 1, 2).contiguous(), nocs=st("nocs"), mask=st("mask"),
                 nocs_valid=st("nocs_valid"), window=st("window"), P2=st("P2"), box=st("box"),
                 flipped=torch.tensor([s["flipped"] for s in samples]),
                 index=torch.tensor([s["index"] for s in samples], dtype=torch.int64))


# ---------------------------------------------------------------------------------------------- loader

class _EpochDataset(torch.utils.data.Dataset):
    def __init__(self, images: ImageCache, labels: LabelSet, params: CropParams, order: np.ndarray, seed_key):
        self.images, self.labels, self.params, self.order, self.seed_key = images, labels, params, order, seed_key

    def __len__(self):
        return len(self.order)

    def __getitem__(self, k):
        i = int(self.order[k])
        rng = None if self.seed_key is None else seeds.rng(*self.seed_key, i)
        return make_sample(self.images[self.labels.frame_id[i]], self.labels, i, self.params, rng)


class BatchLoader:
    """Batches of one epoch, deterministic given (seed, epoch) whatever the number of workers.

    ``augment`` False gives the plain evaluation crops in index order. ``num_workers == 0`` builds batches
    in one prefetch thread (``prefetch`` batches ahead; 0 = synchronously); ``> 0`` uses a torch DataLoader
    with worker processes. ``wait_s`` accumulates the time the consumer waited for a batch."""

    def __init__(self, images: ImageCache, labels: LabelSet, params: CropParams, batch_size: int, *,
                 seed: int = 0, epoch: int = 0, augment: bool = True, drop_last: bool = True,
                 num_workers: int = 0, prefetch: int = 2, indices: np.ndarray | None = None,
                 shard: tuple[int, int] = (0, 1)):
        """shard (i, n): build only the contiguous share i of n of every global batch
        (:func:`neurocs.train.collective.shard_range`; a DDP rank's rows). ``global_sizes`` holds the size of
        each global batch."""
        n = len(labels) if indices is None else len(indices)
        base = np.arange(len(labels)) if indices is None else np.asarray(indices)
        if augment:
            order = base[seeds.rng(seed, epoch, 7).permutation(n)]
        else:
            order = base
        bs = int(batch_size)
        nb = n // bs if (drop_last and n >= bs) else -(-n // bs)
        self.order = order[: nb * bs] if (drop_last and n >= bs) else order
        self.batches = [self.order[k * bs:(k + 1) * bs] for k in range(nb)]
        self.global_sizes = [len(x) for x in self.batches]
        self.shard = (int(shard[0]), int(shard[1]))
        self._positions = None                          # positions into order of each (sharded) batch
        if self.shard[1] > 1:
            from neurocs.train.collective import shard_range
            self._positions = []
            for k, g in enumerate(self.global_sizes):
                a, b = shard_range(g, *self.shard)
                self._positions.append(np.arange(k * bs + a, k * bs + b))
            self.batches = [self.order[p] for p in self._positions]
        self.ds = _EpochDataset(images, labels, params, self.order, (seed, epoch) if augment else None)
        self.batch_size = bs
        self.num_workers = int(num_workers)
        self.prefetch = int(prefetch)
        self.wait_s = 0.0

    def __len__(self) -> int:
        return len(self.batches)

    def _build(self, k: int) -> Batch:
        if self._positions is not None:
            return collate([self.ds[int(j)] for j in self._positions[k]])
        bs = self.batch_size
        return collate([self.ds[j] for j in range(k * bs, min((k + 1) * bs, len(self.order)))])

    def __iter__(self):
        if self.num_workers > 0:
            if self._positions is not None:
                dl = torch.utils.data.DataLoader(self.ds, batch_sampler=[p.tolist() for p in self._positions],
                                                 num_workers=self.num_workers, collate_fn=collate,
                                                 persistent_workers=False)
            else:
                dl = torch.utils.data.DataLoader(self.ds, batch_size=self.batch_size, shuffle=False, drop_last=False,
                                                 num_workers=self.num_workers, collate_fn=collate,
                                                 persistent_workers=False)
            it = iter(dl)
            for _ in range(len(self)):
                t0 = time.perf_counter()
                b = next(it)
                self.wait_s += time.perf_counter() - t0
                yield b
            return
        if self.prefetch <= 0:
            for k in range(len(self)):
                t0 = time.perf_counter()
                b = self._build(k)
                self.wait_s += time.perf_counter() - t0
                yield b
            return
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()

        def work():
            try:
                for k in range(len(self)):
                    if stop.is_set():
                        return
                    q.put(self._build(k))
                q.put(None)
            except BaseException as e:  # surfaced in the consumer
                q.put(e)

        th = threading.Thread(target=work, daemon=True)
        th.start()
        try:
            while True:
                t0 = time.perf_counter()
                b = q.get()
                self.wait_s += time.perf_counter() - t0
                if b is None:
                    return
                if isinstance(b, BaseException):
                    raise b
                yield b
        finally:
            stop.set()
            while th.is_alive():
                try:
                    q.get_nowait()
                except queue.Empty:
                    th.join(timeout=0.05)
