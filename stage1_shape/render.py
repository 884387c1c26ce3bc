"""Rays through instance crops, ray-cube intersection, stratified sampling and volume rendering.

Ray parameter convention
------------------------
Rays start in the camera frame at camera 2's centre with *unit* directions, so the ray parameter ``t``
is the distance along the ray in metres. They are moved into the object frame
(``X_obj = R_y(ry)^T (X_cam - centre)``, geometry.cam_to_obj) and scaled by ``1/s`` (s = [l, h, w]) into
NOCS: ``x_nocs(t) = o_nocs + t * d_nocs`` with ``d_nocs = R^T d / s``, which is *not* unit. We keep ``t``
in metres (no renormalization), so the ray-cube intersection, the samples and the intervals
``delta`` are all in metres and the density ``sigma`` is in 1/metre, independent of the car's size.

Crop pixel convention
---------------------
Image coordinates put pixel (column u, row v)'s centre at integer (u, v) (the convention of P2). A crop
window (x0, y0, x1, y1) resampled to ``out_hw = (H, W)`` has its pixel (i, j) centred at
``u = x0 + (j + 0.5) (x1 - x0) / W - 0.5``, ``v = y0 + (i + 0.5) (y1 - y0) / H - 0.5`` (:func:`crop_pixel_uv`); the
dataset layer should crop images with the same mapping (e.g. cv2.remap on these uv).
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from neurocs import geometry
from neurocs.data.dataset import crop_pixel_centres

__all__ = [
    "CropRays", "RenderOutput", "RenderMaps", "crop_pixel_uv", "rays_for_crop", "ray_cube_intersection",
    "sample_along_rays", "composite", "render_instances", "render_rays", "render_rays_reference",
]


class CropRays(NamedTuple):
    origins_nocs: np.ndarray   # [R, 3] float32, NOCS (same point repeated: the camera centre)
    dirs_nocs: np.ndarray      # [R, 3] float32, NOCS per metre of ray (not unit)
    pix_uv: np.ndarray         # [R, 2] float32, image pixel coordinates of the ray (row-major over the crop)


@dataclass
class RenderOutput:
    """Volume-rendering results with leading dims [...] = [R] or [I, R]; S samples per ray."""

    rgb: Tensor          # [..., 3] colour (plus (1 - occupancy) * background when given)
    occupancy: Tensor    # [...] accumulated opacity m = sum_k w_k
    nocs: Tensor         # [..., 3] sum_k w_k x_k / m (-> 0 smoothly as m -> 0)
    depth: Tensor        # [...] sum_k w_k t_k, metres along the ray (not normalized by m)
    weights: Tensor      # [..., S] w_k = T_k alpha_k
    t: Tensor            # [..., S] sample positions, metres along the ray
    hit: Tensor          # [...] bool, the ray crosses the NOCS cube

    def __getitem__(self, idx) -> "RenderOutput":
        return RenderOutput(*(getattr(self, f.name)[idx] for f in fields(self)))


class RenderMaps(NamedTuple):
    """What inference reads of a rendering (:func:`render_rays`); leading dims [...] = [I, R]."""
    rgb: Tensor          # [..., 3] colour composited over black, sum_k w_k c_k
    occupancy: Tensor    # [...] accumulated opacity
    nocs: Tensor         # [..., 3] sum_k w_k x_k / max(m, 1e-6)
    depth: Tensor        # [...] sum_k w_k t_k, metres
    hit: Tensor          # [...] bool, the ray crosses the NOCS cube


def crop_pixel_uv(crop_window, out_hw) -> np.ndarray:
    """Image coordinates of the pixel centres of a resampled crop. crop_window = (x0, y0, x1, y1) in image
    pixels, out_hw = (H, W) -> [H * W, 2] (u, v), row-major (index = i * W + j)."""
    x0, y0, x1, y1 = (float(a) for a in crop_window)
    H, W = int(out_hw[0]), int(out_hw[1])
    if not (x1 > x0 and y1 > y0 and H > 0 and W > 0):
        raise ValueError(f"bad crop window {crop_window} or output size {out_hw}")
    # the one crop convention of the project (integer image coordinates are pixel centres)
    return crop_pixel_centres(crop_window, (H, W)).reshape(-1, 2)


def rays_for_crop(P2, crop_window, out_hw, center, ry, dims_hwl) -> CropRays:
    """Rays through the pixel centres of a crop window, in the NOCS space of one box.

    P2: [3, 4]; crop_window: (x0, y0, x1, y1) image pixels (the caller enlarges the 2D box if wanted);
    out_hw: (H, W); center: [3] box centre, camera frame (not the KITTI bottom centre); ry: yaw;
    dims_hwl: [3] label order. See the module docstring for the t-in-metres convention."""
    dims = np.asarray(dims_hwl, np.float64)
    if dims.shape != (3,) or np.any(dims <= 0):
        raise ValueError(f"dims_hwl must be 3 positive sizes, got {dims_hwl}")
    uv = crop_pixel_uv(crop_window, out_hw)                          # [R, 2]
    o_cam, d_cam = geometry.pixel_rays_cam(uv, P2)                    # [3], [R, 3] unit
    center = np.asarray(center, np.float64)
    o_obj = geometry.cam_to_obj(o_cam[None], center, ry)[0]           # [3]
    R = geometry.yaw_to_rotation(ry)
    d_obj = d_cam @ R                                                 # R^T d for each row
    s = geometry.dims_hwl_to_lhw(dims)
    o_n = np.broadcast_to(o_obj / s, d_obj.shape)
    return CropRays(o_n.astype(np.float32), (d_obj / s).astype(np.float32), uv.astype(np.float32))


def ray_cube_intersection(origins: Tensor, dirs: Tensor, half: float = 0.5) -> tuple[Tensor, Tensor, Tensor]:
    """Torch twin of geometry.ray_box_intersection_obj for the cube [-half, half]^3.

    origins, dirs: [..., 3] (dirs need not be unit; t is in units of |dirs|^-1).
    Returns (near [...] >= 0, far [...], hit [...] bool); hit requires far > max(near, 0).
    For rays that miss, near = far = 0."""
    with torch.no_grad():
        inv = 1.0 / dirs
        t0 = (-half - origins) * inv
        t1 = (half - origins) * inv
        lo = torch.where(torch.isnan(t0), torch.full_like(t0, -float("inf")), torch.minimum(t0, t1))
        hi = torch.where(torch.isnan(t1), torch.full_like(t1, float("inf")), torch.maximum(t0, t1))
        near = lo.amax(-1).clamp(min=0.0)
        far = hi.amin(-1)
        hit = far > near
        zero = torch.zeros_like(near)
        return torch.where(hit, near, zero), torch.where(hit, far, zero), hit


def sample_along_rays(near: Tensor, far: Tensor, n_samples: int, stratified: bool,
                      generator: torch.Generator | None = None, offsets: Tensor | None = None
                      ) -> tuple[Tensor, Tensor]:
    """Stratified samples in [near, far]: S equal bins, one sample per bin at ``edge_k + u_k * width``
    with u ~ U[0, 1) when stratified (or the given offsets [..., S]), u = 0.5 otherwise.

    near, far: [...] -> (t [..., S], delta [..., S]); delta = the bin width (far - near) / S, so
    sum_k delta_k = far - near (0 for missed rays)."""
    S = n_samples
    width = ((far - near) / S)[..., None]                              # [..., 1]
    k = torch.arange(S, device=near.device, dtype=near.dtype)
    if offsets is None:
        if stratified:
            offsets = torch.rand(near.shape + (S,), device=near.device, dtype=near.dtype, generator=generator)
        else:
            offsets = torch.full(near.shape + (S,), 0.5, device=near.device, dtype=near.dtype)
    t = near[..., None] + (k + offsets) * width
    return t, width.expand_as(t)


def composite(sigma: Tensor, rgb: Tensor, pts: Tensor, t: Tensor, delta: Tensor, hit: Tensor,
              background: Tensor | None = None, eps: float = 1e-6) -> RenderOutput:
    """Volume rendering along the last sample axis.

    sigma [..., S] (1/metre), rgb [..., S, 3], pts [..., S, 3] NOCS, t / delta [..., S] metres, hit [...].
    alpha_k = 1 - exp(-sigma_k delta_k), T_k = prod_{j<k} (1 - alpha_j) = exp(-sum_{j<k} sigma_j delta_j),
    w_k = T_k alpha_k. Missed rays (hit False) get w = 0."""
    sd = sigma * delta * hit[..., None].to(sigma.dtype)
    alpha = 1.0 - torch.exp(-sd)
    excl = torch.cumsum(sd, -1) - sd
    w = torch.exp(-excl) * alpha                                       # [..., S]
    m = w.sum(-1)
    col = (w[..., None] * rgb).sum(-2)
    if background is not None:
        col = col + (1.0 - m)[..., None] * background
    nocs = (w[..., None] * pts).sum(-2) / m.clamp(min=eps)[..., None]
    depth = (w * t).sum(-1)
    return RenderOutput(col, m, nocs, depth, w, t, hit)


def render_instances(model, lat, origins: Tensor, dirs: Tensor, n_samples: int = 48,
                     stratified: bool = True, generator: torch.Generator | None = None,
                     update_bases: Tensor | None = None, background: Tensor | None = None,
                     near: Tensor | None = None, far: Tensor | None = None,
                     offsets: Tensor | None = None) -> RenderOutput:
    """Render R rays for each of I instances in one batch.

    model: ShapeModel; lat: Latents with I rows (None = canonical); origins, dirs: [I, R, 3] NOCS
    (see rays_for_crop); near/far: [I, R] metres (computed from the cube when None; rays with
    far <= near count as misses); offsets: optional stratification offsets [I, R, S] (tests).
    Returns RenderOutput with leading [I, R]."""
    if origins.dim() != 3 or origins.shape != dirs.shape or origins.shape[-1] != 3:
        raise ValueError(f"origins / dirs must both be [I, R, 3], got {tuple(origins.shape)}, {tuple(dirs.shape)}")
    I, R, _ = origins.shape
    if near is None or far is None:
        near, far, hit = ray_cube_intersection(origins, dirs)
    else:
        hit = far > near
        near, far = torch.where(hit, near, torch.zeros_like(near)), torch.where(hit, far, torch.zeros_like(far))
    t, delta = sample_along_rays(near, far, n_samples, stratified, generator, offsets)   # [I, R, S]
    pts = origins[:, :, None, :] + t[..., None] * dirs[:, :, None, :]                      # [I, R, S, 3]
    sigma, rgb = model.query(pts.reshape(I, R * n_samples, 3), lat, update_bases)
    sigma = sigma.view(I, R, n_samples)
    rgb = rgb.view(I, R, n_samples, 3)
    return composite(sigma, rgb, pts, t, delta, hit, background)


@torch.no_grad()
def render_rays(model, lat, origins: Tensor, dirs: Tensor, n_samples: int, stop_transmittance: float = 0.0,
                color_min_weight: float = -1.0) -> RenderMaps:
    """Inference rendering (midpoint samples, no gradients) of R rays for each of I instances: origins,
    dirs [I, R, 3] NOCS, lat with I rows (None = canonical) -> :class:`RenderMaps` [I, R].

    Where the model's fused kernels serve (``ShapeModel.fused_renderer``: float32 on the CPU) one kernel
    per ray does samples, interpolation, decoders and compositing (:func:`stage1_shape.kernels.render`,
    no per-sample tensors), with two optional shortcuts: stop a ray once its transmittance is below
    ``stop_transmittance`` and skip the colour of samples of weight at most ``color_min_weight`` (the
    defaults evaluate everything: the same sums as ``render_instances(..., stratified=False)``, to float
    rounding). Elsewhere it is ``render_instances(..., stratified=False)`` (no shortcuts)."""
    if origins.dim() != 3 or origins.shape != dirs.shape or origins.shape[-1] != 3:
        raise ValueError(f"origins / dirs must both be [I, R, 3], got {tuple(origins.shape)}, {tuple(dirs.shape)}")
    if not model.fused_renderer(origins):
        o = render_instances(model, lat, origins, dirs, n_samples=n_samples, stratified=False)
        return RenderMaps(o.rgb, o.occupancy, o.nocs, o.depth, o.hit)
    from stage1_shape import kernels
    near, far, hit = ray_cube_intersection(origins, dirs)
    out = kernels.render(model.formed_grids(lat, "shape"), model.formed_grids(lat, "color"), model.density_mlp,
                         model.color_mlp, model.density_activation == "softplus", origins, dirs, near, far,
                         n_samples, stop_transmittance, color_min_weight)
    return RenderMaps(out[..., 4:7], out[..., 3], out[..., :3], out[..., 7], hit)


@torch.no_grad()
def render_rays_reference(query_fn, origins: Tensor, dirs: Tensor, n_samples: int,
                          offsets: Tensor | None = None, background: Tensor | None = None) -> RenderOutput:
    """Slow per-ray, per-sample Python loop (tests only). query_fn(pts [P, 3]) -> (sigma [P], rgb [P, 3]).
    origins, dirs: [R, 3]; offsets: [R, S] or None (midpoints). Transmittance as a running product."""
    R = origins.shape[0]
    S = n_samples
    out = {k: [] for k in ("rgb", "occ", "nocs", "depth", "w", "t", "hit")}
    for r in range(R):
        o = origins[r].double()
        d = dirs[r].double()
        # Slab test, written out per axis.
        t_lo, t_hi = 0.0, float("inf")
        for a in range(3):
            if float(d[a]) == 0.0:
                if abs(float(o[a])) > 0.5:
                    t_lo, t_hi = 1.0, 0.0
                continue
            ta, tb = (-0.5 - float(o[a])) / float(d[a]), (0.5 - float(o[a])) / float(d[a])
            t_lo, t_hi = max(t_lo, min(ta, tb)), min(t_hi, max(ta, tb))
        hit = t_hi > t_lo
        T, col, m, xs, dep = 1.0, torch.zeros(3, dtype=torch.float64), 0.0, torch.zeros(3, dtype=torch.float64), 0.0
        ws, ts = [], []
        width = (t_hi - t_lo) / S if hit else 0.0
        for k in range(S):
            u = 0.5 if offsets is None else float(offsets[r, k])
            tk = (t_lo + (k + u) * width) if hit else 0.0
            x = o + tk * d
            sig, c = query_fn(x[None].to(origins.dtype))
            alpha = 1.0 - np.exp(-float(sig[0]) * width) if hit else 0.0
            w = T * alpha
            col += w * c[0].double()
            xs += w * x
            m += w
            dep += w * tk
            T *= 1.0 - alpha
            ws.append(w)
            ts.append(tk)
        if background is not None:
            col += (1.0 - m) * background.double()
        out["rgb"].append(col)
        out["occ"].append(m)
        out["nocs"].append(xs / max(m, 1e-6))
        out["depth"].append(dep)
        out["w"].append(ws)
        out["t"].append(ts)
        out["hit"].append(hit)
    return RenderOutput(torch.stack(out["rgb"]), torch.tensor(out["occ"]), torch.stack(out["nocs"]),
                        torch.tensor(out["depth"]), torch.tensor(out["w"]), torch.tensor(out["t"]),
                        torch.tensor(out["hit"]))
