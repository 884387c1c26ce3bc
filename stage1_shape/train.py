"""Stage-1 training logic: the pre-extracted instance bank, ray sampling, one training step, evaluation.

Pure functions and small dataclasses of tensors; only :mod:`stage1_shape.driver` sees the config and the
file system.

Instance bank
-------------
Every usable instance is extracted once into compact tensors (all on the training device):

* per instance: the encoder input (:func:`stage1_shape.encoder_input.encoder_input`), the camera centre in
  its NOCS space, its size ``[l, h, w]``, the high-quality flag, and the offset / count / grid size of its
  pixels in the flat per-pixel arrays;
* per *ray pixel*: the crop window resampled to a ray grid of at most ``max_side`` pixels on its longer
  side (never upsampled), with for each pixel the ray direction in NOCS per metre
  (:func:`stage1_shape.render.rays_for_crop`), the three-valued occupancy target (1 / 0 / -1, nearest),
  the RGB target in [0, 1] (bilinear), the completion NOCS target and its validity (nearest), the Lidar
  NOCS target (see :func:`lidar_targets`), and on the synthetic world the exact NOCS and mask (nearest).

All resampling uses :func:`neurocs.data.dataset.crop_resize` over the crop's own window ``(0, 0, w, h)``, whose
output pixel centres are :func:`neurocs.data.dataset.crop_pixel_centres`; rays go through exactly those image
points (:func:`stage1_shape.render.rays_for_crop`).

Ray sampling
------------
Rays are drawn per instance with replacement, with probability proportional to a per-pixel weight
``1 + fg_weight * [foreground] + boundary_weight * [mask boundary] + point_weight * [has an active 3D
target]``, and weight 0 for pixels that carry no loss at all: unknown pixels (target -1) and pixels whose
ray misses the box (their rendering is identically 0). The bias is mild (defaults 1, 1, 1): it spends more
rays where the mask edge and the NOCS targets are, without starving the background that carves the shape.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple, Sequence

import numpy as np
import torch
from torch import Tensor

from neurocs import geometry as geo
from neurocs.train.collective import shard_range
from neurocs.data.dataset import InstanceView, crop_resize
from stage1_shape import losses as L
from stage1_shape.encoder_input import encoder_input
from stage1_shape.model import Latents, ShapeModel
from stage1_shape.render import (RenderMaps, RenderOutput, composite, rays_for_crop, ray_cube_intersection,
                                 render_instances, render_rays, sample_along_rays)

__all__ = [
    "LOSS_NAMES", "LossWeights", "loss_weights", "ray_grid_hw", "crop_rays", "lidar_targets",
    "InstanceRecord", "extract_instance", "InstanceBank", "pack_bank", "sample_rays", "StepResult",
    "training_step", "render_with_points", "render_full", "EvalResult", "evaluate_bank", "is_high_quality",
    "GlobalBatch", "draw_global_batch", "ShardStep", "term_names", "term_counts", "training_step_shard",
]

LOSS_NAMES = ("occ", "rgb", "lidar", "depth", "kl", "prior")


# ----------------------------------------------------------------------------------------------------
# Loss weights by variant
# ----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms; a term with weight 0 is not computed at all."""
    occ: float
    rgb: float
    lidar: float
    depth: float
    kl: float
    prior: float

    def active(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) != 0.0}


def loss_weights(variant: str, w_occ: float, w_rgb: float, w_lidar: float, w_depth: float, kl: bool,
                 w_kl: float, dense_prior: bool, w_prior: float) -> LossWeights:
    """Which losses a variant uses (docs/DESIGN.md §1): Lidar NOCS in ML / MLC, completion NOCS in MC / MLC,
    KL when ``kl``, the dense prior when ``dense_prior`` and the variant uses no Lidar (M, MC)."""
    if variant not in ("M", "ML", "MC", "MLC"):
        raise ValueError(f"stage1.variant must be M, ML, MC or MLC, got {variant!r}")
    uses_lidar = "L" in variant
    uses_depth = "C" in variant
    return LossWeights(
        occ=w_occ, rgb=w_rgb,
        lidar=w_lidar if uses_lidar else 0.0,
        depth=w_depth if uses_depth else 0.0,
        kl=w_kl if kl else 0.0,
        prior=w_prior if (dense_prior and not uses_lidar) else 0.0,
    )


def is_high_quality(height_px: float, occluded: int, min_height: float, max_occlusion: int) -> bool:
    """Bases learn only from instances at least ``min_height`` px tall and at most ``max_occlusion``
    occluded (KITTI occlusion level; -1 = unknown counts as not high quality)."""
    return bool(height_px >= min_height and 0 <= occluded <= max_occlusion)


# ----------------------------------------------------------------------------------------------------
# Per-instance extraction (numpy)
# ----------------------------------------------------------------------------------------------------
def ray_grid_hw(window, max_side: int) -> tuple[int, int]:
    """Ray grid (h, w) over a crop window: native resolution, downscaled (aspect kept) so that the
    longer side is at most ``max_side``."""
    x0, y0, x1, y1 = window
    w, h = x1 - x0, y1 - y0
    s = min(1.0, max_side / max(w, h))
    return max(1, int(round(h * s))), max(1, int(round(w * s)))


def crop_rays(P2, window, hw, center, ry, dims_hwl) -> tuple[np.ndarray, np.ndarray]:
    """Rays in the box's NOCS space through the pixel centres :func:`neurocs.data.dataset.crop_pixel_centres`
    of ``window`` at ``hw`` -> (origin [3], dirs [h*w, 3] NOCS per metre, row-major)
    (:func:`stage1_shape.render.rays_for_crop`, the one home of crop rays)."""
    rays = rays_for_crop(P2, window, hw, center, ry, dims_hwl)
    return rays.origins_nocs[0], rays.dirs_nocs


def lidar_targets(view: InstanceView, hw) -> tuple[np.ndarray, np.ndarray]:
    """Lidar NOCS targets on the ray grid: each Lidar point inside the box is assigned to the grid pixel
    whose area contains its projection; where several fall into one pixel the one nearest to the camera
    wins (it is the one the pixel sees). Returns (nocs [h, w, 3] float32, valid [h, w] bool); only
    pixels of the visible mask (on the grid) are kept."""
    h, w = hw
    nocs = np.zeros((h, w, 3), np.float32)
    valid = np.zeros((h, w), bool)
    if len(view.lidar_nocs) == 0:
        return nocs, valid
    x0, y0, x1, y1 = view.window
    uv = view.lidar_uv.astype(np.float64)
    # pixel-edge coordinates: image pixel k spans [k - 0.5, k + 0.5]; the window spans [x0 - 0.5, x1 - 0.5]
    j = np.floor((uv[:, 0] - (x0 - 0.5)) * w / (x1 - x0)).astype(np.int64)
    i = np.floor((uv[:, 1] - (y0 - 0.5)) * h / (y1 - y0)).astype(np.int64)
    ok = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    if not ok.any():
        return nocs, valid
    o = view.lidar_nocs[ok].astype(np.float64)
    x_cam = geo.obj_to_cam(geo.nocs_to_obj(o, view.dims), view.center, view.ry)
    dist = np.linalg.norm(x_cam, axis=-1)
    flat = i[ok] * w + j[ok]
    order = np.lexsort((dist, flat))                 # by pixel, then nearest first
    flat, o = flat[order], o[order]
    first = np.ones(len(flat), bool)
    first[1:] = flat[1:] != flat[:-1]
    flat, o = flat[first], o[first]
    nocs.reshape(-1, 3)[flat] = o
    valid.reshape(-1)[flat] = True
    vis = crop_resize(view.visible, (0, 0, view.visible.shape[1], view.visible.shape[0]), hw, nearest=True)
    valid &= vis
    nocs[~valid] = 0.0
    return nocs, valid


class InstanceRecord(NamedTuple):
    """One instance's extracted data (numpy); pixel arrays are [h * w, ...] row-major over the ray grid."""
    ref: tuple[str, int]        # (frame id, label row)
    crop: np.ndarray            # [4, S, S] float32 encoder input
    origin: np.ndarray          # [3] float32 camera centre, NOCS
    size_lhw: np.ndarray        # [3] float32 metres
    hq: bool                    # high-quality instance (may train the bases)
    hw: tuple[int, int]         # ray grid size
    window: tuple[int, int, int, int]
    dirs: np.ndarray            # [P, 3] float32 NOCS per metre
    occ: np.ndarray             # [P] int8 three-valued target
    visible: np.ndarray         # [P] bool GT visible mask
    rgb: np.ndarray             # [P, 3] float32 in [0, 1]
    lidar_nocs: np.ndarray      # [P, 3] float32
    lidar_valid: np.ndarray     # [P] bool
    depth_nocs: np.ndarray      # [P, 3] float32
    depth_valid: np.ndarray     # [P] bool
    exact_nocs: np.ndarray      # [P, 3] float32 (zeros without exact data)
    exact_valid: np.ndarray     # [P] bool (all False without exact data)


def extract_instance(view: InstanceView, crop_size: int, max_side: int, hq_min_height: float,
                     hq_max_occlusion: int) -> InstanceRecord:
    """Everything training and evaluation need of one instance (see the module docstring)."""
    hw = ray_grid_hw(view.window, max_side)
    h0, w0 = view.visible.shape
    loc = (0, 0, w0, h0)
    origin, dirs = crop_rays(view.P2, view.window, hw, view.center, view.ry, view.dims)
    P = hw[0] * hw[1]
    occ = crop_resize(view.occupancy, loc, hw, nearest=True).reshape(P).astype(np.int8)
    vis = crop_resize(view.visible, loc, hw, nearest=True).reshape(P)
    rgb = crop_resize(view.image.astype(np.float32) / 255.0, loc, hw).reshape(P, 3)
    dn = crop_resize(view.depth_nocs, loc, hw, nearest=True).reshape(P, 3)
    dv = crop_resize(view.depth_valid, loc, hw, nearest=True).reshape(P)
    ln, lv = lidar_targets(view, hw)
    if view.exact_nocs is not None and view.exact_mask is not None:
        en = crop_resize(view.exact_nocs, loc, hw, nearest=True).reshape(P, 3)
        ev = crop_resize(view.exact_mask, loc, hw, nearest=True).reshape(P)
    else:
        en, ev = np.zeros((P, 3), np.float32), np.zeros(P, bool)
    return InstanceRecord(
        ref=(view.frame_id, int(view.row)), crop=encoder_input(view, crop_size),
        origin=origin.astype(np.float32), size_lhw=view.size_lhw.astype(np.float32),
        hq=is_high_quality(view.height_px, view.occluded, hq_min_height, hq_max_occlusion), hw=hw,
        window=tuple(int(v) for v in view.window), dirs=dirs.astype(np.float32), occ=occ, visible=vis,
        rgb=rgb.astype(np.float32), lidar_nocs=ln.reshape(P, 3), lidar_valid=lv.reshape(P),
        depth_nocs=dn.astype(np.float32), depth_valid=dv & vis, exact_nocs=en.astype(np.float32),
        exact_valid=ev & vis)


# ----------------------------------------------------------------------------------------------------
# The packed bank (torch)
# ----------------------------------------------------------------------------------------------------
@dataclass
class InstanceBank:
    """All instances packed into flat tensors on one device. N instances, P pixels in total."""
    refs: list                  # N (frame id, label row)
    windows: list               # N crop windows
    crops: Tensor               # [N, 4, S, S] float32
    origin: Tensor              # [N, 3] NOCS
    size_lhw: Tensor            # [N, 3] metres
    hq: Tensor                  # [N] bool
    start: Tensor               # [N] long: first pixel of each instance
    count: Tensor               # [N] long: pixels of each instance (= h * w)
    hw: Tensor                  # [N, 2] long ray grid size
    dirs: Tensor                # [P, 3]
    occ: Tensor                 # [P] int8
    visible: Tensor             # [P] bool
    rgb: Tensor                 # [P, 3]
    lidar_nocs: Tensor          # [P, 3]
    lidar_valid: Tensor         # [P] bool
    depth_nocs: Tensor          # [P, 3]
    depth_valid: Tensor         # [P] bool
    exact_nocs: Tensor          # [P, 3]
    exact_valid: Tensor         # [P] bool
    hit: Tensor                 # [P] bool: the ray crosses the box
    cum_weight: Tensor          # [P] float64 inclusive cumulative sampling weight (over the whole bank)

    @property
    def num_instances(self) -> int:
        return int(self.start.shape[0])

    @property
    def num_pixels(self) -> int:
        return int(self.dirs.shape[0])

    def pixels(self, i: int) -> slice:
        s = int(self.start[i])
        return slice(s, s + int(self.count[i]))


def boundary_mask(occ: np.ndarray) -> np.ndarray:
    """[h, w] int8 three-valued -> [h, w] bool: known pixels with a 4-neighbour of the other known class."""
    fg, bg = occ == 1, occ == 0
    out = np.zeros(occ.shape, bool)
    for a, b in ((fg, bg), (bg, fg)):
        nb = np.zeros(occ.shape, bool)
        nb[1:] |= b[:-1]
        nb[:-1] |= b[1:]
        nb[:, 1:] |= b[:, :-1]
        nb[:, :-1] |= b[:, 1:]
        out |= a & nb
    return out


def sampling_weights(occ: np.ndarray, hit: np.ndarray, has_point: np.ndarray, hw, fg_weight: float,
                     boundary_weight: float, point_weight: float) -> np.ndarray:
    """Per-pixel ray-sampling weights (module docstring). occ [P] int8, hit / has_point [P] bool."""
    known = occ >= 0
    w = 1.0 + fg_weight * (occ == 1) + boundary_weight * boundary_mask(occ.reshape(hw)).reshape(-1) \
        + point_weight * has_point
    return np.where(known & hit, w, 0.0)


def pack_bank(records: Sequence[InstanceRecord], device, *, use_lidar: bool, use_depth: bool,
              fg_weight: float = 1.0, boundary_weight: float = 1.0, point_weight: float = 1.0) -> InstanceBank:
    """Pack records into an :class:`InstanceBank` on ``device``. Instances whose sampling weights are all
    zero (no ray with a loss hits the box) must be filtered before (see :func:`usable`)."""
    if not records:
        raise ValueError("no instances to pack")
    counts = np.array([len(r.occ) for r in records], np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    cat = lambda name: np.concatenate([getattr(r, name) for r in records], 0)  # noqa: E731
    origin = np.stack([r.origin for r in records])
    dirs = cat("dirs")
    o_pix = np.repeat(origin, counts, 0)
    _, _, hit = ray_cube_intersection(torch.from_numpy(o_pix), torch.from_numpy(dirs))
    hit = hit.numpy()
    has_point = np.zeros(len(dirs), bool)
    if use_lidar:
        has_point |= cat("lidar_valid")
    if use_depth:
        has_point |= cat("depth_valid")
    occ = cat("occ")
    w = np.concatenate([
        sampling_weights(occ[s:s + c], hit[s:s + c], has_point[s:s + c], r.hw, fg_weight, boundary_weight,
                         point_weight) for r, s, c in zip(records, starts, counts)])
    totals = np.add.reduceat(w, starts)
    if np.any(totals <= 0):
        bad = [records[k].ref for k in np.flatnonzero(totals <= 0)[:5]]
        raise ValueError(f"instances without any sampleable ray (filter with usable()): {bad}")
    t = lambda a, dt=None: torch.as_tensor(a, dtype=dt).to(device)  # noqa: E731
    return InstanceBank(
        refs=[r.ref for r in records], windows=[r.window for r in records],
        crops=t(np.stack([r.crop for r in records])), origin=t(origin), size_lhw=t(np.stack([r.size_lhw for r in records])),
        hq=t(np.array([r.hq for r in records], bool)), start=t(starts, torch.long), count=t(counts, torch.long),
        hw=t(np.array([r.hw for r in records], np.int64)), dirs=t(dirs), occ=t(occ), visible=t(cat("visible")),
        rgb=t(cat("rgb")), lidar_nocs=t(cat("lidar_nocs")), lidar_valid=t(cat("lidar_valid")),
        depth_nocs=t(cat("depth_nocs")), depth_valid=t(cat("depth_valid")), exact_nocs=t(cat("exact_nocs")),
        exact_valid=t(cat("exact_valid")), hit=t(hit), cum_weight=t(np.cumsum(w), torch.float64))


def usable(rec: InstanceRecord) -> bool:
    """True when some known pixel's ray hits the box (else the instance carries no loss)."""
    o = torch.from_numpy(np.broadcast_to(rec.origin, rec.dirs.shape).copy())
    _, _, hit = ray_cube_intersection(o, torch.from_numpy(rec.dirs))
    return bool(((rec.occ >= 0) & hit.numpy()).any())


def sample_rays(bank: InstanceBank, inst: Tensor, rays_per_instance: int, generator: torch.Generator | None
                ) -> Tensor:
    """Pixel indices [I, R] into the bank, drawn with replacement per instance with probability
    proportional to the sampling weights (inverse-CDF on the bank's cumulative weights)."""
    start, count = bank.start[inst], bank.count[inst]
    cw = bank.cum_weight
    zero = torch.zeros(1, dtype=cw.dtype, device=cw.device)
    before = torch.cat([zero, cw])                                   # before[k] = cum weight of pixels < k
    lo = before[start]
    hi = before[start + count]
    u = torch.rand(inst.shape[0], rays_per_instance, dtype=cw.dtype, device=cw.device, generator=generator)
    target = lo[:, None] + u * (hi - lo)[:, None]
    # first k with cw[k] > target: pixel k covers [before[k], cw[k]) -> zero-weight pixels are never drawn
    idx = torch.searchsorted(cw, target.contiguous(), right=True)
    return torch.minimum(torch.maximum(idx, start[:, None]), (start + count - 1)[:, None])


# ----------------------------------------------------------------------------------------------------
# One training step
# ----------------------------------------------------------------------------------------------------
def render_with_points(model: ShapeModel, lat: Latents, origins: Tensor, dirs: Tensor, n_samples: int,
                       generator: torch.Generator | None, update_bases: Tensor | None, extra_pts: Tensor | None,
                       offsets: Tensor | None = None) -> tuple[RenderOutput, Tensor | None]:
    """:func:`stage1_shape.render.render_instances` (stratified, offsets [I, R, S] drawn from generator
    unless given) plus the density at extra points [I, Q, 3] (the dense prior's) in the *same* model
    query, so every instance's deformed grids are formed once per step. Returns (RenderOutput [I, R],
    sigma [I, Q] or None). Same result as the two separate calls (tested)."""
    if extra_pts is None:
        return render_instances(model, lat, origins, dirs, n_samples=n_samples, stratified=True,
                                generator=generator, update_bases=update_bases, offsets=offsets), None
    I, R, _ = origins.shape
    near, far, hit = ray_cube_intersection(origins, dirs)
    t, delta = sample_along_rays(near, far, n_samples, True, generator, offsets)               # [I, R, S]
    pts = origins[:, :, None, :] + t[..., None] * dirs[:, :, None, :]                          # [I, R, S, 3]
    allp = torch.cat([pts.reshape(I, R * n_samples, 3), extra_pts], 1)
    sigma, rgb = model.query(allp, lat, update_bases)
    RS = R * n_samples
    out = composite(sigma[:, :RS].view(I, R, n_samples), rgb[:, :RS].view(I, R, n_samples, 3), pts, t, delta, hit)
    return out, sigma[:, RS:]


class StepResult(NamedTuple):
    loss: Tensor                # scalar, weighted sum (graph attached)
    terms: dict                 # name -> float, unweighted value of every active term
    rays: int                   # rays rendered


def training_step(model: ShapeModel, bank: InstanceBank, weights: LossWeights, *, instances_per_batch: int,
                  rays_per_instance: int, n_samples: int, prior_points: int, prior_d: float,
                  generator: torch.Generator | None) -> StepResult:
    """One step of one process: :func:`training_step_shard` for a world of one. Samples instances and
    rays, encodes z (reparameterized), renders with stratified samples, and returns the weighted loss.
    Basis grids get gradients only from high-quality instances."""
    core = ShardStep(model, weights, n_samples, prior_d, 1)
    loss, terms, names, rays = training_step_shard(core, core, bank, instances_per_batch=instances_per_batch,
                                                   rays_per_instance=rays_per_instance, prior_points=prior_points,
                                                   generator=generator, rank=0)
    return StepResult(loss, {k: float(v) for k, v in zip(names, terms[1:])}, rays)


# ----------------------------------------------------------------------------------------------------
# One training step on a rank's share of the global batch (torchrun + DDP)
# ----------------------------------------------------------------------------------------------------
class GlobalBatch(NamedTuple):
    """The random draws of one step for the whole global batch, in the order :func:`training_step` makes
    them (so a rank that slices it sees exactly the samples of the single-process step)."""
    inst: Tensor                # [I] long instances
    pix: Tensor                 # [I, R] long pixel indices into the bank
    eps: Tensor                 # [2, I, B] reparameterization noise (shape, colour)
    prior_pts: Tensor | None    # [I, Q, 3] dense-prior points (None when the prior is off)
    offsets: Tensor             # [I, R, S] stratification offsets in [0, 1)


def draw_global_batch(bank: InstanceBank, num_bases: int, weights: LossWeights, *, instances_per_batch: int,
                      rays_per_instance: int, n_samples: int, prior_points: int,
                      generator: torch.Generator | None) -> GlobalBatch:
    """Every random draw of :func:`training_step`, same shapes, same order, same generator: randperm,
    ray sampling, z noise (``ShapeModel.encode``), dense-prior points, stratification offsets."""
    dev = bank.dirs.device
    N = bank.num_instances
    I = min(instances_per_batch, N)
    inst = torch.randperm(N, generator=generator, device=dev)[:I]
    pix = sample_rays(bank, inst, rays_per_instance, generator)
    eps = torch.randn((2, I, num_bases), device=dev, dtype=bank.crops.dtype, generator=generator)
    prior = L.random_cube_points(I, prior_points, generator=generator, device=dev) if weights.prior else None
    offsets = torch.rand((I, rays_per_instance, n_samples), device=dev, dtype=bank.dirs.dtype, generator=generator)
    return GlobalBatch(inst, pix, eps, prior, offsets)


class ShardStep(torch.nn.Module):
    """The loss of one rank's instances [a, b) of a global batch, as a module for DistributedDataParallel
    (a single process is the one rank of a world of one).

    ``forward`` returns (loss, terms): loss = world * (this rank's share of the global weighted loss), so
    DDP's gradient average over ranks is the gradient of the global loss; terms [1 + T] = this rank's
    share of the weighted total and of each unweighted term (sum over ranks = the global values). Each term
    is the function of :mod:`stage1_shape.losses` on the rank's rows times (the rank's count / the global
    count ``dens``, see :func:`term_counts`); for a world of one every factor is exactly 1."""

    def __init__(self, model: ShapeModel, weights: LossWeights, n_samples: int, prior_d: float, world: int):
        super().__init__()
        self.model = model
        self.weights, self.n_samples, self.prior_d, self.world = weights, int(n_samples), float(prior_d), int(world)
        self.names = term_names(weights)

    def forward(self, crops, eps, origins, dirs, offsets, prior_pts, upd, occ_t, rgb_t, lidar_t, lidar_v,
                depth_t, depth_v, dens: Tensor):
        """Shapes of the rank's n instances: crops [n, 4, S, S], eps [2, n, B], origins / dirs [n, R, 3],
        offsets [n, R, S], prior_pts [n, Q, 3] or None, upd [n] bool, targets [n, R(, 3)], dens [T]."""
        model, weights = self.model, self.weights
        lat = model.encode(crops, sample=True, eps=eps)
        out, prior_sigma = render_with_points(model, lat, origins, dirs, self.n_samples, None, upd, prior_pts,
                                              offsets)
        fg = occ_t == 1
        terms: dict[str, Tensor] = {"occ": L.occupancy_loss(out.occupancy, occ_t), "rgb": L.rgb_loss(out.rgb, rgb_t, fg)}
        if weights.lidar:
            terms["lidar"] = L.nocs_loss(out.nocs, lidar_t, lidar_v & fg)
        if weights.depth:
            terms["depth"] = L.nocs_loss(out.nocs, depth_t, depth_v & fg)
        if weights.kl:
            terms["kl"] = L.kl_loss(lat.mu_shape, lat.logvar_shape) + L.kl_loss(lat.mu_color, lat.logvar_color)
        if weights.prior:
            terms["prior"] = L.dense_prior_loss(prior_sigma, self.prior_d)
        counts = term_counts(self.names, occ_t, lidar_v, depth_v, prior_pts.shape[1] if prior_pts is not None else 0)
        share = [terms[k] * f for k, f in zip(self.names, counts.to(dens) / dens)]
        total = sum(getattr(weights, k) * v for k, v in zip(self.names, share))
        return self.world * total, torch.stack([total, *share]).detach()


def term_counts(names: Sequence[str], occ_t: Tensor, lidar_v: Tensor, depth_v: Tensor, prior_points: int) -> Tensor:
    """[T] float32: what each loss of :mod:`stage1_shape.losses` averages over (at least 1), for the
    instances of ``occ_t`` [n, R]: known pixels (occ), foreground pixels (rgb), foreground pixels with a
    Lidar / completion point, instances (kl), prior points (prior)."""
    f = torch.float32
    fg = occ_t == 1
    n = torch.tensor(float(occ_t.shape[0]))
    c = {"occ": (occ_t >= 0).sum().to(f).clamp(min=1.0), "rgb": fg.sum().to(f).clamp(min=1.0), "kl": n,
         "prior": n * prior_points,
         "lidar": lambda: (lidar_v & fg).sum().to(f).clamp(min=1.0),
         "depth": lambda: (depth_v & fg).sum().to(f).clamp(min=1.0)}
    return torch.stack([(c[k]() if callable(c[k]) else c[k]).to(occ_t.device) for k in names])


def term_names(weights: LossWeights) -> tuple[str, ...]:
    """The active terms in :func:`training_step`'s order."""
    return tuple(k for k in LOSS_NAMES if k in ("occ", "rgb") or getattr(weights, k))


def training_step_shard(step: torch.nn.Module, core: ShardStep, bank: InstanceBank, *, instances_per_batch: int,
                        rays_per_instance: int, prior_points: int, generator: torch.Generator | None, rank: int
                        ) -> tuple[Tensor, Tensor, tuple[str, ...], int]:
    """One step of rank ``rank`` of ``world`` on its contiguous share of the global batch.

    step: ``core`` (a :class:`ShardStep`) or the DDP module wrapping it. Returns (loss to backpropagate (world-scaled share),
    terms [1 + T] this rank's share of the weighted total and of every unweighted term (all-reduce SUM over
    ranks = the global values), the T term names, rays of the global batch). Instances per rank differ by
    at most one; every rank needs one."""

    weights, world, n_samples = core.weights, core.world, core.n_samples
    g = draw_global_batch(bank, core.model.num_bases, weights, instances_per_batch=instances_per_batch,
                          rays_per_instance=rays_per_instance, n_samples=n_samples, prior_points=prior_points,
                          generator=generator)
    I = g.inst.shape[0]
    if I < world:
        raise ValueError(f"stage1: {I} instances per step cannot be shared by {world} processes "
                         "(raise stage1.instances_per_batch or use fewer processes)")
    names = core.names
    den = term_counts(names, bank.occ[g.pix], bank.lidar_valid[g.pix], bank.depth_valid[g.pix], prior_points)
    a, b = shard_range(I, rank, world)
    inst, pix = g.inst[a:b], g.pix[a:b]
    n = b - a
    origins = bank.origin[inst][:, None, :].expand(n, rays_per_instance, 3)
    loss, terms = step(bank.crops[inst], g.eps[:, a:b], origins, bank.dirs[pix], g.offsets[a:b],
                       None if g.prior_pts is None else g.prior_pts[a:b], bank.hq[inst], bank.occ[pix],
                       bank.rgb[pix], bank.lidar_nocs[pix], bank.lidar_valid[pix], bank.depth_nocs[pix],
                       bank.depth_valid[pix], den)
    return loss, terms, names, I * rays_per_instance


# ----------------------------------------------------------------------------------------------------
# Full-crop rendering and evaluation
# ----------------------------------------------------------------------------------------------------
@torch.no_grad()
def render_full(model: ShapeModel, bank: InstanceBank, i: int, n_samples: int, chunk: int = 16384,
                lat: Latents | None = None) -> RenderMaps:
    """Render every ray pixel of instance i with the mean of q(z|I) (or ``lat``) and midpoint samples
    (:func:`stage1_shape.render.render_rays`: the fused kernel on CPU, every sample evaluated). Returns
    RenderMaps with leading [P_i]."""
    sl = bank.pixels(i)
    if lat is None:
        lat = model.encode(bank.crops[i:i + 1], sample=False)
    dirs = bank.dirs[sl]
    outs = []
    for a in range(0, dirs.shape[0], chunk):
        d = dirs[a:a + chunk][None]
        o = bank.origin[i][None, None].expand_as(d)
        outs.append(RenderMaps(*(t[0] for t in render_rays(model, lat, o, d, n_samples))))
    return RenderMaps(*(torch.cat(parts, 0) for parts in zip(*outs)))


class EvalResult(NamedTuple):
    instances: int              # instances evaluated
    mean_iou: float             # mean over instances of IoU(rendered occupancy > 0.5, GT mask) on known pixels
    nocs_median_cm: float       # median over visible pixels of |(o - o_exact) * s| in cm (nan without exact)
    nocs_p90_cm: float          # 90th percentile of the same
    nocs_pixels: int            # pixels in the NOCS statistics
    iou_per_instance: list      # [instances] float


def evaluate_bank(model: ShapeModel, bank: InstanceBank, n_samples: int, max_instances: int = 0) -> EvalResult:
    """Occupancy IoU and exact-NOCS error of the mean-z renderings (first ``max_instances``; 0 = all).

    IoU counts only known pixels (target 1 or 0: inside the image, not covered by an object in front,
    not DontCare), since the model renders the whole car while the mask shows only its visible part.
    The NOCS error is measured on pixels of the GT visible mask that the exact NOCS covers."""
    model.eval()
    n = bank.num_instances if max_instances <= 0 else min(max_instances, bank.num_instances)
    ious, errs = [], []
    for i in range(n):
        out = render_full(model, bank, i, n_samples)
        sl = bank.pixels(i)
        occ = bank.occ[sl]
        known = occ >= 0
        pred = (out.occupancy > 0.5) & known
        gt = occ == 1
        union = (pred | gt).sum().item()
        if union > 0:
            ious.append((pred & gt).sum().item() / union)
        ev = bank.exact_valid[sl]
        if ev.any():
            e = ((out.nocs[ev] - bank.exact_nocs[sl][ev]) * bank.size_lhw[i]).norm(dim=-1) * 100.0
            errs.append(e.cpu())
    model.train()
    e = torch.cat(errs).double() if errs else torch.zeros(0, dtype=torch.float64)
    med = float(e.quantile(0.5)) if len(e) else math.nan
    p90 = float(e.quantile(0.9)) if len(e) else math.nan
    return EvalResult(n, float(np.mean(ious)) if ious else math.nan, med, p90, int(len(e)), ious)
