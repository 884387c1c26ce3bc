"""Category-level deformable latent-grid NeRF (docs/DESIGN.md §1, stage 1).

Grid convention
---------------
Every level is a dense grid of ``N^3`` nodes with ``C`` features, stored flat in (x, y, z, c) order:
node ``(i, j, k)`` sits at NOCS ``(-0.5 + i/(N-1), -0.5 + j/(N-1), -0.5 + k/(N-1))``, so the cube corners
are grid corners (``F.grid_sample(..., align_corners=True)`` after mapping ``[-0.5, 0.5] -> [-1, 1]``).
Points outside the cube are clamped to its surface (``padding_mode="border"``).

Deformation
-----------
Separate shape grids (feeding density) and colour grids (feeding RGB), each a canonical grid ``phi_mu``
plus ``B`` basis grids; instance ``i`` uses ``Phi_i = phi_mu + (sum_b z_ib phi_b) / B`` with its own
``z_shape`` / ``z_color``. Two equivalent strategies:

* ``"form"``: build every instance's grid with one GEMM ``[I, B] @ [B, N^3 C]`` per level, then
  interpolate once (default; faster on CPU for the grid sizes we use, see bench/bench_stage1.py);
* ``"mix"``: interpolate the canonical and all ``B`` basis grids at the sample points, then mix with z.

Decoders: density ``sigma = act(MLP_s(f_shape))`` in 1/metre (``act`` = truncated exp or softplus),
``rgb = sigmoid(MLP_c([f_color, f_shape]))`` -- the colour MLP also sees the shape feature (so colour can
follow parts, e.g. windows vs body), no view dependence.

Basis freezing: ``update_bases[I]`` (bool) marks instances whose loss may train the basis grids
(high-quality: >= 40 px tall, occlusion level 0). For the others the basis contribution acts as if
computed with ``phi.detach()``: gradients still reach ``z`` (and the encoder), the canonical grid and
the MLPs, but never the bases ("form": one GEMM whose basis-gradient GEMM zeroes those rows, see
:func:`deform_grid`; "mix": the interpolated basis features of those rows are detached). A batch with
no flagged row leaves the bases' ``.grad`` None, so with ``zero_grad(set_to_none=True)`` (the default)
torch's optimizers skip them on that step (a zero-filled grad would still let Adam's momentum move them).
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from stage1_shape import kernels as _kernels

__all__ = [
    "Latents", "ShapeModel", "deform_grid", "trilinear_corners", "trilinear_interp", "trunc_exp",
    "marching_tetrahedra", "extract_mesh", "save_mesh_ply",
]


# ----------------------------------------------------------------------------------------------------
# Activations
# ----------------------------------------------------------------------------------------------------
class _TruncExp(torch.autograd.Function):
    """exp(x) with the input clamped at 15 in forward and backward (instant-ngp's truncated exp)."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.exp(x.clamp(max=15.0))

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        return g * torch.exp(x.clamp(max=15.0))


def trunc_exp(x: Tensor) -> Tensor:
    """Truncated exponential density activation: ``exp(min(x, 15))``, gradient ``exp(min(x, 15))``."""
    return _TruncExp.apply(x)


# ----------------------------------------------------------------------------------------------------
# Trilinear interpolation (gather-based; backward of index_select is index_add_)
# ----------------------------------------------------------------------------------------------------
def trilinear_corners(pts: Tensor, res: int) -> tuple[Tensor, Tensor]:
    """Corner indices and weights of trilinear interpolation on an ``res^3`` grid over [-0.5, 0.5]^3.

    pts: [..., 3] NOCS. Returns (idx [..., 8] long, flat node index ``(i*res + j)*res + k`` into one
    grid; w [..., 8] weights summing to 1). Points outside the cube are clamped onto it."""
    if res < 2:
        raise ValueError(f"grid resolution must be >= 2, got {res}")
    u = ((pts.detach() + 0.5) * (res - 1)).clamp(0.0, res - 1.0)          # [..., 3] grid units
    i0 = u.floor().clamp(max=res - 2)
    f = u - i0                                                                # [..., 3] in [0, 1]
    i0 = i0.long()
    base = (i0[..., 0] * res + i0[..., 1]) * res + i0[..., 2]                 # [...]
    d = torch.tensor([0, 1], device=pts.device)
    # Corner c = 4*dx + 2*dy + dz.
    off = ((d[:, None, None] * res + d[None, :, None]) * res + d[None, None, :]).reshape(8)
    idx = base[..., None] + off                                               # [..., 8]
    fx, fy, fz = f[..., 0:1], f[..., 1:2], f[..., 2:3]
    wx = torch.cat([1 - fx, fx], -1)                                          # [..., 2]
    wy = torch.cat([1 - fy, fy], -1)
    wz = torch.cat([1 - fz, fz], -1)
    w = (wx[..., :, None, None] * wy[..., None, :, None] * wz[..., None, None, :]).flatten(-3)
    return idx, w


def _gather_interp(table: Tensor, idx: Tensor, w: Tensor) -> Tensor:
    """table [M, C]; idx [..., 8] rows of table; w [..., 8] -> [..., C]."""
    C = table.shape[-1]
    feats = table.index_select(0, idx.reshape(-1)).view(*idx.shape, C)        # [..., 8, C]
    return (feats * w[..., None]).sum(-2)


def _grid_sample_interp(grid: Tensor, pts: Tensor) -> Tensor:
    """grid [Ig, N^3, C] flat (x, y, z, c); pts [I, P, 3] -> [I, P, C] via channels-last F.grid_sample.

    The flat (x, y, z, c) memory *is* a channels-last-3d [Ig, C, D=x, H=y, W=z] tensor, so no copy is
    made; grid_sample's (x, y, z) sample coordinates address (W, H, D) = our (z, y, x)."""
    Ig, G, C = grid.shape
    N = round(G ** (1.0 / 3.0))
    I, P, _ = pts.shape
    inp = grid.view(Ig, N, N, N, C).permute(0, 4, 1, 2, 3)                      # [Ig, C, x, y, z]
    coords = (2.0 * pts.detach()).flip(-1)                                      # (z, y, x) in [-1, 1]
    coords = coords.reshape(Ig, (I * P) // Ig, 1, 1, 3)
    out = F.grid_sample(inp, coords, mode="bilinear", padding_mode="border", align_corners=True)
    return out.view(Ig, C, -1).transpose(1, 2).reshape(I, P, C)


def trilinear_interp(grid: Tensor, pts: Tensor, corners: tuple[Tensor, Tensor] | None = None,
                     backend: str = "grid_sample") -> Tensor:
    """Trilinear interpolation of per-instance grids (no gradient to the points).

    grid: [I or 1, N, N, N, C] in (x, y, z, c) order (see module docstring), or its flat view
    [I or 1, N^3, C]; pts: [I, P, 3] NOCS -> [I, P, C]. A grid with leading 1 is shared by all instances.
    backend: "grid_sample" (channels-last F.grid_sample on the grid's own memory; about 2x faster than
    gather on CPU, see bench/bench_stage1.py) or "gather" (index_select of the 8 corners; backward is
    index_add_). ``corners`` may pass precomputed :func:`trilinear_corners` for the gather backend."""
    if grid.dim() == 5:
        N = grid.shape[1]
        grid = grid.reshape(grid.shape[0], N ** 3, grid.shape[-1])
    else:
        N = round(grid.shape[1] ** (1.0 / 3.0))
    Ig, G, C = grid.shape
    if G != N ** 3:
        raise ValueError(f"grid of {G} nodes is not a cube")
    I, P, _ = pts.shape
    if Ig not in (1, I):
        raise ValueError(f"grid batch {Ig} does not match points batch {I}")
    if backend == "grid_sample":
        return _grid_sample_interp(grid, pts)
    if backend != "gather":
        raise ValueError(f"unknown interpolation backend {backend!r}")
    idx, w = corners if corners is not None else trilinear_corners(pts, N)
    if Ig > 1:
        idx = idx + (torch.arange(I, device=pts.device) * G).view(I, 1, 1)
    return _gather_interp(grid.reshape(Ig * G, C), idx, w)


class _MaskedDeform(torch.autograd.Function):
    """grid = mu + zb @ phi with the basis gradient taken only from rows with upd = True."""

    @staticmethod
    def forward(ctx, mu, zb, phi, upd):
        ctx.save_for_backward(zb, phi, upd)
        return torch.addmm(mu, zb, phi)

    @staticmethod
    def backward(ctx, g):
        zb, phi, upd = ctx.saved_tensors
        g_mu = g.sum(0, keepdim=True) if ctx.needs_input_grad[0] else None
        g_z = g @ phi.t() if ctx.needs_input_grad[1] else None
        g_phi = None
        if ctx.needs_input_grad[2] and bool(upd.any()):
            g_phi = (zb * upd[:, None].to(zb.dtype)).t() @ g
        return g_mu, g_z, g_phi, None


def deform_grid(mu: Tensor, zb: Tensor, phi: Tensor, update_bases: Tensor | None = None) -> Tensor:
    """Instance grids ``mu + zb @ phi`` ([1, G], [I, B], [B, G] -> [I, G]) with one GEMM.

    update_bases [I] bool (None = all): rows with False contribute nothing to phi's gradient (exactly:
    their coefficients are zeroed in the basis-gradient GEMM; with no True row phi gets no gradient at
    all), while z and mu get their full gradients -- as ``phi.detach()`` for those rows would give."""
    if update_bases is None:
        return torch.addmm(mu, zb, phi)
    return _MaskedDeform.apply(mu, zb, phi, update_bases.to(device=zb.device, dtype=torch.bool))


# ----------------------------------------------------------------------------------------------------
# Latents and encoder
# ----------------------------------------------------------------------------------------------------
@dataclass
class Latents:
    """Per-instance deformation coefficients and their Gaussian posterior q(z|I). All [I, B]."""

    z_shape: Tensor
    z_color: Tensor
    mu_shape: Tensor
    logvar_shape: Tensor
    mu_color: Tensor
    logvar_color: Tensor

    @property
    def num_instances(self) -> int:
        return self.z_shape.shape[0]

    def select(self, index) -> "Latents":
        """Rows ``index`` (int, slice, long or bool tensor) of every field; an int keeps the batch dim."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        return Latents(*(getattr(self, f.name)[index] for f in fields(self)))

    def detach(self) -> "Latents":
        return Latents(*(getattr(self, f.name).detach() for f in fields(self)))

    @staticmethod
    def canonical(num_instances: int, num_bases: int, device=None, dtype=torch.float32) -> "Latents":
        """z = 0 for every instance: the canonical shape and colour."""
        z = torch.zeros(num_instances, num_bases, device=device, dtype=dtype)
        return Latents(z, z, z, z, z, z)


class CropEncoder(nn.Module):
    """Small CNN over an object crop (RGB + visible mask) -> Gaussian posteriors for z_shape, z_color."""

    def __init__(self, num_bases: int, in_channels: int = 4, width: int = 32):
        super().__init__()
        self.num_bases = num_bases
        if num_bases == 0:           # nothing to predict: no parameters, forward returns [I, 0] tensors
            self.features, self.head = None, None
            return
        chans = [in_channels, width, 2 * width, 4 * width, 4 * width]
        layers: list[nn.Module] = []
        for a, b in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv2d(a, b, 3, stride=2, padding=1), nn.GroupNorm(8, b), nn.ReLU(inplace=True)]
        self.features = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.head = nn.Linear(chans[-1], 4 * num_bases)
        with torch.no_grad():
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()
            # log-variance starts at -2 (std 0.37): a mildly informative posterior.
            self.head.bias.view(4, num_bases)[[1, 3]] = -2.0

    def forward(self, crops: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """crops [I, 4, S, S] -> (mu_shape, logvar_shape, mu_color, logvar_color), each [I, B]."""
        if self.num_bases == 0:
            z = crops.new_zeros(crops.shape[0], 0)
            return z, z, z, z
        # channels-last input: oneDNN's NHWC convolutions, 1.2x the NCHW ones forward + backward on CPU
        # (bench/bench_stage1.py); the weights keep their layout
        h = self.head(self.features(crops.contiguous(memory_format=torch.channels_last))).view(-1, 4, self.num_bases)
        return h[:, 0], h[:, 1], h[:, 2], h[:, 3]


def _mlp(d_in: int, hidden: int, d_out: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = d_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU(inplace=True)]
        d = hidden
    mods.append(nn.Linear(d, d_out))
    return nn.Sequential(*mods)


# ----------------------------------------------------------------------------------------------------
# The shape model
# ----------------------------------------------------------------------------------------------------
class ShapeModel(nn.Module):
    """Deformable multi-resolution latent-grid NeRF over the NOCS cube, with a crop encoder.

    levels: grid resolutions (nodes per axis); feat_dim: features per level (D = len(levels) * feat_dim
    per grid family); num_bases: B (0 = canonical only; paper 64); hidden / mlp_layers: decoder MLPs;
    crop_size: expected encoder input S (any S >= 16 works; checked only for the channel count);
    deform: "form" or "mix" (same result, see module docstring); density_activation: "trunc_exp" or
    "softplus"; grid_init_std: std of the initial grid features; interp: torch trilinear back-end,
    "grid_sample" (channels-last, default) or "gather"; kernels: "auto" (the fused numba kernels of
    :mod:`stage1_shape.kernels` for interpolation and one-hidden-layer decoders wherever they can run:
    float32 CPU tensors; the torch forms elsewhere) or "torch" (always the torch forms, the reference).
    """

    def __init__(self, levels: Sequence[int] = (16, 32, 64), feat_dim: int = 4, num_bases: int = 16,
                 hidden: int = 64, crop_size: int = 64, deform: str = "form",
                 density_activation: str = "trunc_exp", mlp_layers: int = 1,
                 grid_init_std: float = 0.1, encoder_width: int = 32, interp: str = "grid_sample",
                 kernels: str = "auto"):
        super().__init__()
        if interp not in ("grid_sample", "gather"):
            raise ValueError(f"interp must be 'grid_sample' or 'gather', got {interp!r}")
        if kernels not in ("auto", "torch"):
            raise ValueError(f"kernels must be 'auto' or 'torch', got {kernels!r}")
        self.interp = interp
        self.kernels = kernels
        if deform not in ("form", "mix"):
            raise ValueError(f"deform must be 'form' or 'mix', got {deform!r}")
        if density_activation not in ("trunc_exp", "softplus"):
            raise ValueError(f"density_activation must be 'trunc_exp' or 'softplus', got {density_activation!r}")
        if num_bases < 0 or len(levels) == 0 or any(r < 2 for r in levels):
            raise ValueError(f"bad grid settings: levels={levels}, num_bases={num_bases}")
        self.levels = tuple(int(r) for r in levels)
        self.feat_dim = feat_dim
        self.num_bases = num_bases
        self.crop_size = crop_size
        self.deform = deform
        self.density_activation = density_activation
        C, B = feat_dim, num_bases

        def grids(n):  # n grids per level, flat [n, N^3 * C]
            return nn.ParameterList([nn.Parameter(torch.randn(n, r ** 3 * C) * grid_init_std) for r in self.levels])

        self.shape_mu = grids(1)
        self.color_mu = grids(1)
        self.shape_bases = grids(B)
        self.color_bases = grids(B)
        D = len(self.levels) * C
        self.density_mlp = _mlp(D, hidden, 1, mlp_layers)
        self.color_mlp = _mlp(2 * D, hidden, 3, mlp_layers)
        self.encoder = CropEncoder(B, 4, encoder_width)

    # -- parameters groups -------------------------------------------------------------------------
    def basis_parameters(self) -> list[nn.Parameter]:
        """The B basis grids (shape and colour, every level): trained only by high-quality instances."""
        return list(self.shape_bases) + list(self.color_bases)

    def shared_parameters(self) -> list[nn.Parameter]:
        """Everything except the bases and the encoder: canonical grids and the decoder MLPs."""
        return (list(self.shape_mu) + list(self.color_mu) + list(self.density_mlp.parameters())
                + list(self.color_mlp.parameters()))

    # -- encoder -----------------------------------------------------------------------------------
    def encode(self, crops: Tensor, sample: bool, generator: torch.Generator | None = None,
               eps: Tensor | None = None) -> Latents:
        """crops: [I, 4, S, S] (RGB in [0, 1] + visible mask). sample=True: reparameterized draw
        ``z = mu + exp(logvar / 2) * eps`` (training), eps [2, I, B] (shape, colour) drawn from generator
        unless given; False: z = mu (inference)."""
        if crops.dim() != 4 or crops.shape[1] != 4:
            raise ValueError(f"crops must be [I, 4, S, S] (RGB + mask), got {tuple(crops.shape)}")
        mu_s, lv_s, mu_c, lv_c = self.encoder(crops)
        if sample:
            if eps is None:
                eps = torch.randn((2,) + mu_s.shape, device=mu_s.device, dtype=mu_s.dtype, generator=generator)
            z_s = mu_s + torch.exp(0.5 * lv_s) * eps[0]
            z_c = mu_c + torch.exp(0.5 * lv_c) * eps[1]
        else:
            z_s, z_c = mu_s, mu_c
        return Latents(z_s, z_c, mu_s, lv_s, mu_c, lv_c)

    # -- grids -------------------------------------------------------------------------------------
    def _features(self, pts: Tensor, z: Tensor, mus, bases, update_bases: Tensor | None,
                  corners: list) -> Tensor:
        """Deformed-grid features at pts [I, P, 3] for one grid family -> [I, P, L * C]."""
        I = pts.shape[0]
        C, B = self.feat_dim, self.num_bases
        if z.shape != (I, B):
            raise ValueError(f"z must be [{I}, {B}], got {tuple(z.shape)}")
        if update_bases is not None:
            update_bases = update_bases.to(device=pts.device, dtype=torch.bool).view(I)
            all_upd, none_upd = bool(update_bases.all()), not bool(update_bases.any())
        else:
            all_upd, none_upd = True, False
        fused = self._fused(pts)
        interp = (lambda g, p, cr: _kernels.trilinear(g, p)) if fused else (  # noqa: E731
            lambda g, p, cr: trilinear_interp(g, p, cr, self.interp))
        if fused and (B == 0 or self.deform == "form"):   # every level in one kernel, straight into [I, P, L C]
            grids = [mu.view(1, -1, C) if B == 0 else
                     deform_grid(mu, z / B, phi, None if all_upd else update_bases).view(I, -1, C)
                     for mu, phi in zip(mus, bases)]
            return _kernels.features(grids, pts)
        out = []
        for mu, phi, cr in zip(mus, bases, corners):
            G = mu.shape[1] // C
            if B == 0:
                out.append(interp(mu.view(1, G, C), pts, cr))
            elif self.deform == "form":
                grid = deform_grid(mu, z / B, phi, None if all_upd else update_bases)  # [I, G*C]
                out.append(interp(grid.view(I, G, C), pts, cr))
            else:  # mix: interpolate [mu; phi_1..phi_B] as one shared grid of (B + 1) * C channels
                stack = torch.cat([mu, phi], 0).view(B + 1, G, C).permute(1, 0, 2).reshape(1, G, (B + 1) * C)
                f = interp(stack, pts, cr).view(I, pts.shape[1], B + 1, C)
                f_mu, f_b = f[:, :, 0], f[:, :, 1:]                                    # [I,P,C], [I,P,B,C]
                if not all_upd:
                    f_b = f_b.detach() if none_upd else torch.where(
                        update_bases.view(I, 1, 1, 1), f_b, f_b.detach())
                out.append(f_mu + torch.einsum("ipbc,ib->ipc", f_b, z) / B)
        return torch.cat(out, -1)

    def _fused(self, t: Tensor) -> bool:
        """Whether the fused kernels serve tensors like ``t`` (``kernels="auto"``, float32 on the CPU)."""
        return self.kernels == "auto" and _kernels.available(t)

    def _corners(self, pts: Tensor) -> list:
        """Gather backend: corner indices / weights per level, shared by the shape and colour grids."""
        if self.interp != "gather" or self._fused(pts):
            return [None] * len(self.levels)
        return [trilinear_corners(pts, r) for r in self.levels]

    def _fused_decoder(self, f_shape: Tensor) -> bool:
        return self._fused(f_shape) and _kernels.fusable(self.density_mlp, self.color_mlp)

    def _sigma(self, f_shape: Tensor) -> Tensor:
        if self._fused_decoder(f_shape):
            return _kernels.density(f_shape, self.density_mlp, self.color_mlp, self.density_activation == "softplus")
        raw = self.density_mlp(f_shape)[..., 0]
        return trunc_exp(raw) if self.density_activation == "trunc_exp" else F.softplus(raw)

    def _decode(self, f_shape: Tensor, f_color: Tensor) -> tuple[Tensor, Tensor]:
        """(sigma, rgb) from the shape and colour features [..., D]."""
        if self._fused_decoder(f_shape):
            return _kernels.decode(f_shape, f_color, self.density_mlp, self.color_mlp,
                                   self.density_activation == "softplus")
        return self._sigma(f_shape), torch.sigmoid(self.color_mlp(torch.cat([f_color, f_shape], -1)))

    def _check(self, pts: Tensor, lat: Latents | None) -> Latents:
        if pts.dim() != 3 or pts.shape[-1] != 3:
            raise ValueError(f"pts_nocs must be [I, P, 3], got {tuple(pts.shape)}")
        if lat is None:
            lat = Latents.canonical(pts.shape[0], self.num_bases, pts.device, pts.dtype)
        if lat.num_instances != pts.shape[0]:
            raise ValueError(f"latents for {lat.num_instances} instances, points for {pts.shape[0]}")
        return lat

    def query(self, pts_nocs: Tensor, lat: Latents | None, update_bases: Tensor | None = None
              ) -> tuple[Tensor, Tensor]:
        """pts_nocs: [I, P, 3]; lat: Latents for I instances (None = canonical) ->
        (sigma [I, P] density in 1/metre, rgb [I, P, 3] in (0, 1)).
        update_bases: [I] bool or None (= all True); False rows do not train the basis grids."""
        lat = self._check(pts_nocs, lat)
        corners = self._corners(pts_nocs)
        f_s = self._features(pts_nocs, lat.z_shape, self.shape_mu, self.shape_bases, update_bases, corners)
        f_c = self._features(pts_nocs, lat.z_color, self.color_mu, self.color_bases, update_bases, corners)
        return self._decode(f_s, f_c)

    def density(self, pts_nocs: Tensor, lat: Latents | None, update_bases: Tensor | None = None) -> Tensor:
        """Density only (no colour grids touched): [I, P, 3] -> [I, P] in 1/metre."""
        lat = self._check(pts_nocs, lat)
        f_s = self._features(pts_nocs, lat.z_shape, self.shape_mu, self.shape_bases, update_bases,
                             self._corners(pts_nocs))
        return self._sigma(f_s)

    def formed_grids(self, lat: Latents | None, family: str = "shape") -> list[Tensor]:
        """The grids the "form" strategy interpolates, per level: ``[I, N^3, C]`` (``mu + z @ phi / B`` by
        :func:`deform_grid`), or the canonical ``[1, N^3, C]`` when B = 0 (any ``deform``: the grids are
        the same function; the fused renderer reads them)."""
        mus, bases = (self.shape_mu, self.shape_bases) if family == "shape" else (self.color_mu, self.color_bases)
        C, B = self.feat_dim, self.num_bases
        if B == 0 or lat is None:
            if B == 0:
                return [mu.view(1, -1, C) for mu in mus]
            lat = Latents.canonical(1, B, mus[0].device, mus[0].dtype)
        z = lat.z_shape if family == "shape" else lat.z_color
        return [deform_grid(mu, z / B, phi).view(z.shape[0], -1, C) for mu, phi in zip(mus, bases)]

    def fused_renderer(self, t: Tensor) -> bool:
        """Whether :func:`stage1_shape.render.render_rays` can use the fused kernel for tensors like ``t``."""
        return self._fused(t) and _kernels.fusable(self.density_mlp, self.color_mlp)

    def deformed_grid(self, lat: Latents, family: str = "shape") -> list[Tensor]:
        """The explicit deformed grids ``phi_mu + z @ phi / B`` per level: [I, N, N, N, C] each (tests,
        inspection)."""
        z = lat.z_shape if family == "shape" else lat.z_color
        mus, bases = (self.shape_mu, self.shape_bases) if family == "shape" else (self.color_mu, self.color_bases)
        out = []
        for r, mu, phi in zip(self.levels, mus, bases):
            g = mu.expand(z.shape[0], -1) if self.num_bases == 0 else mu + z @ phi / self.num_bases
            out.append(g.reshape(z.shape[0], r, r, r, self.feat_dim))
        return out


# ----------------------------------------------------------------------------------------------------
# Mesh extraction: marching tetrahedra
# ----------------------------------------------------------------------------------------------------
# Cube corner c = 4*dx + 2*dy + dz; six tetrahedra around the main diagonal 0-7.
_TETS = np.array([[0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7], [0, 5, 1, 7]])


def marching_tetrahedra(values: np.ndarray, threshold: float, lo: float = -0.5, hi: float = 0.5
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Iso-surface ``values == threshold`` of a sampled field, inside = ``values > threshold``.

    values: [N, N, N] sampled at ``lo + (i, j, k) * (hi - lo) / (N - 1)`` on x, y, z. Each grid cube is
    split into 6 tetrahedra along its main diagonal (consistent across neighbouring cubes, so the mesh is
    closed where the surface does not leave the grid); vertices are linear interpolations on tetrahedron
    edges, shared between faces (deduplicated by grid edge). Faces are oriented with normals pointing
    from inside to outside. Returns (vertices [V, 3] float64, triangles [T, 3] int64)."""
    v = np.asarray(values, np.float64)
    if v.ndim != 3 or len(set(v.shape)) != 1 or v.shape[0] < 2:
        raise ValueError(f"values must be a cube [N, N, N] with N >= 2, got {v.shape}")
    N = v.shape[0]
    flat = v.ravel()
    inside = flat > threshold
    # Corner offsets into the flat grid.
    d = np.array([0, 1])
    off = ((d[:, None, None] * N + d[None, :, None]) * N + d[None, None, :]).ravel()         # [8]
    c = np.arange(N - 1)
    base = ((c[:, None, None] * N + c[None, :, None]) * N + c[None, None, :]).ravel()         # [(N-1)^3]
    # Only cubes with both inside and outside corners.
    cin = inside[base[:, None] + off]                                                          # [Q, 8]
    cnt = cin.sum(1)
    base = base[(cnt > 0) & (cnt < 8)]
    if base.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    tv = (base[:, None, None] + off[_TETS][None]).reshape(-1, 4)                               # [M, 4]
    tin = inside[tv]
    n_in = tin.sum(1)
    keep = (n_in > 0) & (n_in < 4)
    tv, tin, n_in = tv[keep], tin[keep], n_in[keep]
    order = np.argsort(~tin, axis=1, kind="stable")          # inside vertices first
    tv = np.take_along_axis(tv, order, 1)

    edges = []                                               # list of [F, 3, 2] (inside, outside) pairs
    refs = []                                                # [F, 2] a reference inside / outside vertex
    t1 = tv[n_in == 1]
    if len(t1):
        a, b_, c_, d_ = t1.T
        edges.append(np.stack([np.stack([a, b_], 1), np.stack([a, c_], 1), np.stack([a, d_], 1)], 1))
        refs.append(np.stack([a, b_], 1))
    t3 = tv[n_in == 3]
    if len(t3):
        a, b_, c_, d_ = t3.T                                 # d_ is the outside one
        edges.append(np.stack([np.stack([a, d_], 1), np.stack([b_, d_], 1), np.stack([c_, d_], 1)], 1))
        refs.append(np.stack([a, d_], 1))
    t2 = tv[n_in == 2]
    if len(t2):
        a, b_, c_, d_ = t2.T                                 # a, b inside; quad ac-ad-bd-bc
        ac, ad, bd, bc = (np.stack(p, 1) for p in ((a, c_), (a, d_), (b_, d_), (b_, c_)))
        edges.append(np.stack([ac, ad, bd], 1))
        edges.append(np.stack([ac, bd, bc], 1))
        r = np.stack([a, c_], 1)
        refs += [r, r]
    E = np.concatenate(edges, 0)                             # [F, 3, 2]
    R = np.concatenate(refs, 0)                              # [F, 2]

    def pos(idx):
        i = idx // (N * N)
        j = (idx // N) % N
        k = idx % N
        return lo + np.stack([i, j, k], -1) * ((hi - lo) / (N - 1))

    key = np.minimum(E[..., 0], E[..., 1]) * (N ** 3) + np.maximum(E[..., 0], E[..., 1])     # [F, 3]
    ukey, first, inv = np.unique(key.ravel(), return_index=True, return_inverse=True)
    e = E.reshape(-1, 2)[first]                              # [V, 2] (inside, outside)
    fa, fb = flat[e[:, 0]], flat[e[:, 1]]
    t = (threshold - fa) / (fb - fa)
    pa, pb = pos(e[:, 0]), pos(e[:, 1])
    verts = pa + t[:, None] * (pb - pa)
    tris = inv.reshape(-1, 3).astype(np.int64)
    # Orientation: normal along inside -> outside.
    p = verts[tris]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    io = pos(R[:, 1]) - pos(R[:, 0])
    flip = (n * io).sum(1) < 0
    tris[flip] = tris[flip][:, [0, 2, 1]]
    return verts, tris


@torch.no_grad()
def extract_mesh(model: ShapeModel, lat: Latents | None = None, resolution: int = 64,
                 threshold: float = 10.0, chunk: int = 262144) -> tuple[np.ndarray, np.ndarray]:
    """Marching-tetrahedra mesh of the density of one instance (lat with 1 row) or of the canonical
    shape (lat=None). threshold in 1/metre (10/m: a 7 cm sample step is then half opaque).
    Returns (vertices [V, 3] NOCS, triangles [T, 3])."""
    if lat is not None and lat.num_instances != 1:
        raise ValueError(f"extract_mesh needs latents of exactly one instance, got {lat.num_instances}")
    dev = next(model.parameters()).device
    g = torch.linspace(-0.5, 0.5, resolution, device=dev)
    pts = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(1, -1, 3)
    sig = torch.cat([model.density(pts[:, i:i + chunk], lat) for i in range(0, pts.shape[1], chunk)], 1)
    return marching_tetrahedra(sig.view(resolution, resolution, resolution).cpu().numpy(), threshold)


def save_mesh_ply(path, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Write a triangle mesh (vertices [V, 3], triangles [T, 3], optional colours [V, 3] in [0, 1]) as PLY."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                  o3d.utility.Vector3iVector(np.asarray(triangles, np.int32)))
    if colors is not None:
        m.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64))
    m.compute_vertex_normals()
    if not o3d.io.write_triangle_mesh(str(path), m):
        raise OSError(f"open3d could not write mesh to {path}")
