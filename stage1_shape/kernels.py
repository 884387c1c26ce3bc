"""Fused CPU kernels (numba) of stage 1's hot loops: trilinear interpolation, the decoder MLPs and the
inference renderer.

Twins of the torch reference in :mod:`stage1_shape.model` (``trilinear_interp(..., backend="gather" /
"grid_sample")``, ``ShapeModel``'s ``density_mlp`` / ``color_mlp`` and ``render_instances``), tested against it in
``tests/test_stage1_kernels.py`` (values and every gradient, float tolerance). Why: on a CPU the torch
forms are bound by memory and allocations, not by arithmetic -- each op of an ``[N, 64]`` hidden layer
writes and re-reads ~19 MB per step (plus page faults for fresh allocations), and ``grid_sample``'s
backward zero-fills and re-layouts its gradient -- while the FLOPs of a sample are a few thousand
(``bench/bench_stage1.py`` prints both forms side by side).

* :func:`features` (every grid level at once; :func:`trilinear` is one level) -- the 8 corner weights
  are computed in the kernel (same formula as :func:`stage1_shape.model.trilinear_corners`), forward
  parallel over blocks of points straight into ``[I, P, L C]``; backward scatters ``w * grad`` into
  zeroed grid gradients, parallel over instances (each instance's grid gradient is written by one
  thread, in point order: deterministic for any number of threads); grids shared by all instances
  (``Ig = 1``) are accumulated serially. No gradient to the points.
* :func:`render` -- inference: one ray per loop (samples, interpolation, decoders, compositing), no
  per-sample tensors; optional early stop and colour skipping (see its docstring).
* :func:`decode` -- density ``act(W2 relu(W1 f_s + b1) + b2)`` and colour ``sigmoid(V2 relu(V1 [f_c, f_s]
  + c1) + c2)`` for one-hidden-layer MLPs (``mlp_layers = 1``) in one pass over the points: the hidden
  layers live in a per-thread scratch row, never in memory; backward recomputes them and accumulates the
  weight gradients per fixed block of points, summed in block order (deterministic for any number of
  threads). Reassociation (``fastmath={"reassoc", "contract"}``) lets LLVM vectorize the 64-wide sums.

Everything runs on float32 CPU tensors; :func:`available` says whether the kernels can serve a given
tensor (numba importable, CPU, float32). ``ShapeModel(kernels="auto")`` uses them there and the torch
forms elsewhere (CUDA, float64 tests).
"""
from __future__ import annotations

import torch
from torch import Tensor

try:  # numba is a declared dependency; the torch forms work without it.
    import numba as nb
    import numpy as np
    _HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    nb = None
    _HAVE_NUMBA = False

__all__ = ["available", "trilinear", "features", "decode", "density", "fusable", "render"]

_BLOCK = 256           # points per work item (forward) and per weight-gradient partial (decoder backward)
_FM = {"reassoc", "contract"}
if _HAVE_NUMBA:        # float32 constants: the kernels compute in float32 throughout, as torch does
    _Z, _ONE, _HALF, _T15, _T20 = (np.float32(v) for v in (0.0, 1.0, 0.5, 15.0, 20.0))


def available(t: Tensor) -> bool:
    """True when the fused kernels can run on tensors like ``t`` (numba installed, CPU, float32)."""
    return _HAVE_NUMBA and t.device.type == "cpu" and t.dtype == torch.float32


def _np(t: Tensor):
    return t.detach().contiguous().numpy()


if _HAVE_NUMBA:
    # ------------------------------------------------------------------------------------------------
    # trilinear interpolation
    # ------------------------------------------------------------------------------------------------
    @nb.njit(cache=True, inline="always", error_model="numpy")
    def _corner(p, N):
        """Lower corner index and fraction along one axis (trilinear_corners' formula)."""
        n1 = np.float32(N - 1)
        u = (p + _HALF) * n1
        if u < _Z:
            u = _Z
        elif u > n1:
            u = n1
        i0 = int(np.floor(u))
        if i0 > N - 2:
            i0 = N - 2
        return i0, u - np.float32(i0)

    @nb.njit(cache=True, inline="always", error_model="numpy")
    def _cell(px, py, pz, N, C):
        """The cell of a point in a flat (x, y, z, c) grid of N^3 nodes: index of its lower corner's
        channel 0, the strides of z, y, x, and the 8 corner weights w0 .. w7 (corner 4 dx + 2 dy + dz)."""
        x0, fx = _corner(px, N)
        y0, fy = _corner(py, N)
        z0, fz = _corner(pz, N)
        gx, gy, gz = _ONE - fx, _ONE - fy, _ONE - fz
        sz, sy, sx = C, N * C, N * N * C
        return (x0 * sx + y0 * sy + z0 * sz, sz, sy, sx, gx * gy * gz, gx * gy * fz, gx * fy * gz, gx * fy * fz,
                fx * gy * gz, fx * gy * fz, fx * fy * gz, fx * fy * fz)

    @nb.njit(cache=True, inline="always", error_model="numpy")
    def _gather(grids, Ns, C, i, px, py, pz, f):
        """f[l C + c] = trilinear interpolation of level l of instance i's grids (or the shared grid) at
        (px, py, pz)."""
        for lv in range(len(Ns)):
            grid = grids[lv]
            g = grid[0] if grid.shape[0] == 1 else grid[i]
            o, sz, sy, sx, w0, w1, w2, w3, w4, w5, w6, w7 = _cell(px, py, pz, Ns[lv], C)
            for c in range(C):
                k = o + c
                f[lv * C + c] = (w0 * g[k] + w1 * g[k + sz] + w2 * g[k + sy] + w3 * g[k + sy + sz]
                                 + w4 * g[k + sx] + w5 * g[k + sx + sz] + w6 * g[k + sx + sy]
                                 + w7 * g[k + sx + sy + sz])

    @nb.njit(parallel=True, cache=True, error_model="numpy")
    def _lev_fwd(grids, Ns, C, pts, out):
        """grids: L flat grids [Ig, N_l^3 C]; pts [I, P, 3]; out [I, P, L C] (level l in columns l C ..)."""
        I, P = pts.shape[0], pts.shape[1]
        nblk = (P + _BLOCK - 1) // _BLOCK
        for item in nb.prange(I * nblk):
            i = item // nblk
            a = (item - i * nblk) * _BLOCK
            for p in range(a, min(a + _BLOCK, P)):
                _gather(grids, Ns, C, i, pts[i, p, 0], pts[i, p, 1], pts[i, p, 2], out[i, p])

    @nb.njit(cache=True, inline="always", error_model="numpy")
    def _lev_scatter(ggrids, Ns, C, pts, gout, i, gi):
        """ggrids[l][gi] += the transposed interpolation of gout[i] (instance i's points, in order)."""
        for p in range(pts.shape[1]):
            px, py, pz = pts[i, p, 0], pts[i, p, 1], pts[i, p, 2]
            for lv in range(len(Ns)):
                g = ggrids[lv][gi]
                o, sz, sy, sx, w0, w1, w2, w3, w4, w5, w6, w7 = _cell(px, py, pz, Ns[lv], C)
                for c in range(C):
                    k = o + c
                    v = gout[i, p, lv * C + c]
                    g[k] += w0 * v
                    g[k + sz] += w1 * v
                    g[k + sy] += w2 * v
                    g[k + sy + sz] += w3 * v
                    g[k + sx] += w4 * v
                    g[k + sx + sz] += w5 * v
                    g[k + sx + sy] += w6 * v
                    g[k + sx + sy + sz] += w7 * v

    @nb.njit(parallel=True, cache=True, error_model="numpy")
    def _lev_bwd(ggrids, Ns, C, pts, gout):
        """Per-instance grids: ggrids[l] [I, N_l^3 C] (zeroed) += transposed interpolation; one thread per instance."""
        for i in nb.prange(pts.shape[0]):
            _lev_scatter(ggrids, Ns, C, pts, gout, i, i)

    @nb.njit(cache=True, error_model="numpy")
    def _lev_bwd_shared(ggrids, Ns, C, pts, gout):
        """Shared grids ([1, N_l^3 C]): every instance accumulated serially (instance, then point order)."""
        for i in range(pts.shape[0]):
            _lev_scatter(ggrids, Ns, C, pts, gout, i, 0)

    # ------------------------------------------------------------------------------------------------
    # decoder MLPs (one hidden layer each)
    # ------------------------------------------------------------------------------------------------
    @nb.njit(cache=True, inline="always", fastmath=_FM, error_model="numpy")
    def _act(raw, softplus):
        """trunc_exp (exp(min(x, 15))) or torch's softplus (x above 20)."""
        if softplus:
            return raw if raw > _T20 else np.log1p(np.exp(raw))
        return np.exp(min(raw, _T15))

    @nb.njit(cache=True, inline="always", fastmath=_FM, error_model="numpy")
    def _density_hidden(x, W1T, b1, h):
        """h = W1 x + b1 (pre-activation)."""
        H = b1.shape[0]
        for k in range(H):
            h[k] = b1[k]
        for j in range(x.shape[0]):
            xj = x[j]
            for k in range(H):
                h[k] += W1T[j, k] * xj

    @nb.njit(cache=True, inline="always", fastmath=_FM, error_model="numpy")
    def _color_hidden(x, y, V1T, c1, g):
        """g = V1 [y, x] + c1 (pre-activation; x = shape, y = colour feature)."""
        H = c1.shape[0]
        D = x.shape[0]
        for k in range(H):
            g[k] = c1[k]
        for j in range(D):
            yj = y[j]
            xj = x[j]
            for k in range(H):
                g[k] += V1T[j, k] * yj + V1T[D + j, k] * xj

    @nb.njit(cache=True, inline="always", fastmath=_FM, error_model="numpy")
    def _hidden(x, y, W1T, b1, V1T, c1, h, g, with_color):
        """Pre-activation hidden rows: h = W1 x + b1, g = V1 [y, x] + c1 (x = shape, y = colour feature)."""
        _density_hidden(x, W1T, b1, h)
        if with_color:
            _color_hidden(x, y, V1T, c1, g)

    @nb.njit(parallel=True, cache=True, fastmath=_FM, error_model="numpy")
    def _dec_fwd(fs, fc, W1T, b1, W2, b2, V1T, c1, V2, c2, softplus, with_color, sigma, rgb):
        """fs, fc [M, D] -> sigma [M], rgb [M, 3] (rgb untouched without colour)."""
        M = fs.shape[0]
        H = b1.shape[0]
        nblk = (M + _BLOCK - 1) // _BLOCK
        for blk in nb.prange(nblk):
            h = np.empty(H, fs.dtype)
            g = np.empty(H, fs.dtype)
            for p in range(blk * _BLOCK, min(blk * _BLOCK + _BLOCK, M)):
                _hidden(fs[p], fc[p], W1T, b1, V1T, c1, h, g, with_color)
                raw = b2[0]
                for k in range(H):
                    raw += W2[0, k] * max(h[k], _Z)
                sigma[p] = _act(raw, softplus)
                if with_color:
                    for o in range(3):
                        pre = c2[o]
                        for k in range(H):
                            pre += V2[o, k] * max(g[k], _Z)
                        rgb[p, o] = _ONE / (_ONE + np.exp(-pre))

    @nb.njit(parallel=True, cache=True, fastmath=_FM, error_model="numpy")
    def _dec_bwd(fs, fc, W1T, b1, W2, b2, V1T, c1, V2, c2, softplus, with_color, sigma, rgb, gsig, grgb,
                 gfs, gfc, part):
        """Input gradients gfs, gfc [M, D]; weight gradients per block into part [nblk, K] (layout: gW1T
        [D, H], gb1 [H], gW2 [H], gb2 [1], gV1T [2D, H], gc1 [H], gV2 [3, H], gc2 [3]). Two passes per
        block: the hidden gradients of its points into block-local rows, then the weight gradients as
        row sums over the block's points (each weight row accumulated in one scratch row)."""
        M, D = fs.shape
        H = b1.shape[0]
        nblk = (M + _BLOCK - 1) // _BLOCK
        o_b1 = D * H
        o_w2 = o_b1 + H
        o_b2 = o_w2 + H
        o_v1 = o_b2 + 1
        o_c1 = o_v1 + 2 * D * H
        o_v2 = o_c1 + H
        o_c2 = o_v2 + 3 * H
        for blk in nb.prange(nblk):
            h = np.empty(H, fs.dtype)
            g = np.empty(H, fs.dtype)
            GH = np.zeros((_BLOCK, H), fs.dtype)       # d loss / d (W1 x + b1) of the block's points
            GG = np.zeros((_BLOCK, H), fs.dtype)       # d loss / d (V1 [y, x] + c1)
            w2 = np.zeros(H, fs.dtype)
            v2 = np.zeros((3, H), fs.dtype)
            gp = np.zeros(3, fs.dtype)
            c2a = np.zeros(3, fs.dtype)
            b2a = _Z
            p0 = blk * _BLOCK
            n = min(_BLOCK, M - p0)
            for q in range(n):
                p = p0 + q
                x = fs[p]
                y = fc[p]
                _hidden(x, y, W1T, b1, V1T, c1, h, g, with_color)
                if softplus:
                    raw = b2[0]
                    for k in range(H):
                        raw += W2[0, k] * max(h[k], _Z)
                    da = _ONE if raw > _T20 else _ONE / (_ONE + np.exp(-raw))
                else:
                    da = sigma[p]              # d exp(min(x, 15)) = exp(min(x, 15)) (trunc_exp's gradient)
                gr = gsig[p] * da
                b2a += gr
                ghq = GH[q]
                for k in range(H):
                    w2[k] += gr * max(h[k], _Z)
                    ghq[k] = gr * W2[0, k] if h[k] > _Z else _Z
                if with_color:
                    for o in range(3):
                        s = rgb[p, o]
                        gp[o] = grgb[p, o] * s * (_ONE - s)
                        c2a[o] += gp[o]
                    ggq = GG[q]
                    p_0, p_1, p_2 = gp[0], gp[1], gp[2]
                    for k in range(H):
                        gk = max(g[k], _Z)
                        v2[0, k] += p_0 * gk
                        v2[1, k] += p_1 * gk
                        v2[2, k] += p_2 * gk
                        t = V2[0, k] * p_0 + V2[1, k] * p_1 + V2[2, k] * p_2
                        ggq[k] = t if g[k] > _Z else _Z
                    for j in range(D):
                        sx = _Z
                        sy = _Z
                        for k in range(H):
                            sx += W1T[j, k] * ghq[k] + V1T[D + j, k] * ggq[k]
                            sy += V1T[j, k] * ggq[k]
                        gfs[p, j] = sx
                        gfc[p, j] = sy
                else:
                    for j in range(D):
                        sx = _Z
                        for k in range(H):
                            sx += W1T[j, k] * ghq[k]
                        gfs[p, j] = sx
            acc = part[blk]
            row = np.zeros(H, fs.dtype)
            for j in range(D):
                row[:] = _Z
                for q in range(n):
                    xj = fs[p0 + q, j]
                    ghq = GH[q]
                    for k in range(H):
                        row[k] += xj * ghq[k]
                acc[j * H:(j + 1) * H] += row
            for q in range(n):
                acc[o_b1:o_b1 + H] += GH[q]
            acc[o_w2:o_w2 + H] += w2
            acc[o_b2] += b2a
            if with_color:
                for j in range(2 * D):
                    row[:] = _Z
                    for q in range(n):
                        xj = fc[p0 + q, j] if j < D else fs[p0 + q, j - D]
                        ggq = GG[q]
                        for k in range(H):
                            row[k] += xj * ggq[k]
                    acc[o_v1 + j * H:o_v1 + (j + 1) * H] += row
                for q in range(n):
                    acc[o_c1:o_c1 + H] += GG[q]
                for o in range(3):
                    acc[o_v2 + o * H:o_v2 + (o + 1) * H] += v2[o]
                    acc[o_c2 + o] += c2a[o]


    # ------------------------------------------------------------------------------------------------
    # inference rendering: samples, interpolation, decoders and compositing of one ray in one loop
    # ------------------------------------------------------------------------------------------------
    @nb.njit(parallel=True, cache=True, fastmath=_FM, error_model="numpy")
    def _render(gs, gc, Ns, C, W1T, b1, W2, b2, V1T, c1, V2, c2, softplus, org, dirs, near, far, S, stop_excl,
                color_min_w, out):
        """Midpoint volume rendering of rays [I, R] (origins / dirs NOCS, near / far metres; far <= near is a
        miss): out [I, R, 8] = NOCS (3), occupancy, colour over black (3), depth. A ray stops once
        sum_k sigma_k delta_k > stop_excl (transmittance below exp(-stop_excl)); colour is evaluated only
        at samples of weight > color_min_w (inf / -1: every sample, the torch path's sums)."""
        I, R = org.shape[0], org.shape[1]
        D = len(Ns) * C
        H = b1.shape[0]
        RB = 32
        nrb = (R + RB - 1) // RB
        for item in nb.prange(I * nrb):
            i = item // nrb
            a = (item - i * nrb) * RB
            fs = np.empty(D, org.dtype)
            fc = np.empty(D, org.dtype)
            h = np.empty(H, org.dtype)
            g = np.empty(H, org.dtype)
            for r in range(a, min(a + RB, R)):
                for q in range(8):
                    out[i, r, q] = _Z
                t0 = near[i, r]
                width = (far[i, r] - t0) / np.float32(S)
                if not width > _Z:
                    continue
                ox, oy, oz = org[i, r, 0], org[i, r, 1], org[i, r, 2]
                dx, dy, dz = dirs[i, r, 0], dirs[i, r, 1], dirs[i, r, 2]
                excl = _Z
                m = _Z
                nx = _Z
                ny = _Z
                nz = _Z
                cr = _Z
                cg = _Z
                cb = _Z
                dep = _Z
                for k in range(S):
                    t = t0 + (np.float32(k) + _HALF) * width
                    px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
                    _gather(gs, Ns, C, i, px, py, pz, fs)
                    _density_hidden(fs, W1T, b1, h)
                    raw = b2[0]
                    for j in range(H):
                        raw += W2[0, j] * max(h[j], _Z)
                    sd = _act(raw, softplus) * width
                    w = np.exp(-excl) * (_ONE - np.exp(-sd))
                    excl += sd
                    m += w
                    nx += w * px
                    ny += w * py
                    nz += w * pz
                    dep += w * t
                    if w > color_min_w:
                        _gather(gc, Ns, C, i, px, py, pz, fc)
                        _color_hidden(fs, fc, V1T, c1, g)
                        for o in range(3):
                            pre = c2[o]
                            for j in range(H):
                                pre += V2[o, j] * max(g[j], _Z)
                            rgb = _ONE / (_ONE + np.exp(-pre))
                            if o == 0:
                                cr += w * rgb
                            elif o == 1:
                                cg += w * rgb
                            else:
                                cb += w * rgb
                    if excl > stop_excl:
                        break
                inv = _ONE / max(m, np.float32(1e-6))
                out[i, r, 0] = nx * inv
                out[i, r, 1] = ny * inv
                out[i, r, 2] = nz * inv
                out[i, r, 3] = m
                out[i, r, 4] = cr
                out[i, r, 5] = cg
                out[i, r, 6] = cb
                out[i, r, 7] = dep


# ----------------------------------------------------------------------------------------------------
# autograd wrappers
# ----------------------------------------------------------------------------------------------------
class _Levels(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pts, Ns, C, *grids):
        I, P, _ = pts.shape
        pts = pts.detach().contiguous()
        out = torch.empty(I, P, len(grids) * C, dtype=grids[0].dtype)
        _lev_fwd(tuple(_np(g).reshape(g.shape[0], -1) for g in grids), Ns, C, pts.numpy(), out.numpy())
        ctx.save_for_backward(pts)
        ctx.meta = (Ns, C, [tuple(g.shape) for g in grids])
        return out

    @staticmethod
    def backward(ctx, gout):
        (pts,) = ctx.saved_tensors
        Ns, C, shapes = ctx.meta
        gg = [torch.zeros(sh[0], N ** 3 * C, dtype=gout.dtype) for sh, N in zip(shapes, Ns)]
        shared = shapes[0][0] == 1
        (_lev_bwd_shared if shared else _lev_bwd)(tuple(g.numpy() for g in gg), Ns, C, pts.numpy(), _np(gout))
        return (None, None, None, *(g.view(sh) for g, sh in zip(gg, shapes)))


def features(grids, pts: Tensor) -> Tensor:
    """All levels at once: grids L tensors [Ig, N_l^3, C] (Ig = I for every level, or 1 for every level),
    pts [I, P, 3] -> [I, P, L * C] (level l in columns l C .. l C + C - 1): ``torch.cat`` of
    :func:`trilinear` per level, without the per-level outputs."""
    grids = list(grids)
    Ig, _, C = grids[0].shape
    Ns = []
    for g in grids:
        N = round(g.shape[1] ** (1.0 / 3.0))
        if N ** 3 != g.shape[1] or g.shape[0] != Ig or g.shape[2] != C or g.dim() != 3:
            raise ValueError(f"features: grids {[tuple(x.shape) for x in grids]} are not cubes of one batch and C")
        Ns.append(N)
    if pts.dim() != 3 or pts.shape[-1] != 3 or Ig not in (1, pts.shape[0]):
        raise ValueError(f"features: points {tuple(pts.shape)} do not fit grids of batch {Ig}")
    return _Levels.apply(pts.to(grids[0].dtype), tuple(Ns), int(C), *grids)


def trilinear(grid: Tensor, pts: Tensor) -> Tensor:
    """Fused twin of :func:`stage1_shape.model.trilinear_interp`: grid [Ig, N^3, C] (Ig = I or 1, the
    model's (x, y, z, c) order), pts [I, P, 3] NOCS -> [I, P, C]; gradient to the grid only (one level
    of :func:`features`)."""
    return features([grid], pts)


def _mlp_weights(density_mlp, color_mlp):
    l1, l2 = density_mlp[0], density_mlp[2]
    m1, m2 = color_mlp[0], color_mlp[2]
    return l1.weight, l1.bias, l2.weight, l2.bias, m1.weight, m1.bias, m2.weight, m2.bias


def fusable(density_mlp, color_mlp) -> bool:
    """The decoder kernel covers one-hidden-layer MLPs (Linear, ReLU, Linear) of the model's layout."""
    import torch.nn as nn
    ok = lambda m: (len(m) == 3 and isinstance(m[0], nn.Linear) and isinstance(m[1], nn.ReLU)  # noqa: E731
                    and isinstance(m[2], nn.Linear))
    return ok(density_mlp) and ok(color_mlp)


class _Decode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, fs, fc, softplus, with_color, W1, b1, W2, b2, V1, c1, V2, c2):
        M, D = fs.shape
        fs_, fc_ = fs.detach().contiguous(), (fc if with_color else fs).detach().contiguous()
        w = [W1.detach().t().contiguous(), b1.detach().contiguous(), W2.detach().contiguous(), b2.detach().contiguous(),
             V1.detach().t().contiguous(), c1.detach().contiguous(), V2.detach().contiguous(), c2.detach().contiguous()]
        sigma = torch.empty(M, dtype=fs.dtype)
        rgb = torch.empty(M, 3, dtype=fs.dtype) if with_color else torch.empty(0, 3, dtype=fs.dtype)
        _dec_fwd(fs_.numpy(), fc_.numpy(), *[t.numpy() for t in w], bool(softplus), bool(with_color),
                 sigma.numpy(), rgb.numpy() if with_color else np.empty((M, 3), fs_.numpy().dtype))
        ctx.save_for_backward(fs_, fc_, sigma, rgb, *w)
        ctx.flags = (bool(softplus), bool(with_color))
        return (sigma, rgb) if with_color else (sigma,)

    @staticmethod
    def backward(ctx, gsig, grgb=None):
        fs, fc, sigma, rgb, W1T, b1, W2, b2, V1T, c1, V2, c2 = ctx.saved_tensors
        softplus, with_color = ctx.flags
        M, D = fs.shape
        H = b1.shape[0]
        if gsig is None:
            gsig = torch.zeros(M, dtype=fs.dtype)
        if with_color and grgb is None:
            grgb = torch.zeros(M, 3, dtype=fs.dtype)
        nblk = (M + _BLOCK - 1) // _BLOCK
        K = D * H + 2 * H + 1 + 2 * D * H + H + 3 * H + 3
        part = torch.zeros(nblk, K, dtype=fs.dtype)
        gfs = torch.empty(M, D, dtype=fs.dtype)
        gfc = torch.empty(M, D, dtype=fs.dtype)
        rgb_np = rgb.numpy() if with_color else np.zeros((M, 3), fs.numpy().dtype)
        grgb_np = _np(grgb) if with_color else rgb_np
        _dec_bwd(fs.numpy(), fc.numpy(), W1T.numpy(), b1.numpy(), W2.numpy(), b2.numpy(), V1T.numpy(), c1.numpy(),
                 V2.numpy(), c2.numpy(), softplus, with_color, sigma.numpy(), rgb_np, _np(gsig), grgb_np,
                 gfs.numpy(), gfc.numpy(), part.numpy())
        tot = torch.from_numpy(np.add.reduce(part.numpy(), axis=0))   # block order, whatever the thread count
        o = 0

        def take(n):
            nonlocal o
            o += n
            return tot[o - n:o]
        gW1 = take(D * H).view(D, H).t()
        gb1, gW2, gb2 = take(H), take(H).view(1, H), take(1)
        gV1 = take(2 * D * H).view(2 * D, H).t()
        gc1, gV2, gc2 = take(H), take(3 * H).view(3, H), take(3)
        if not with_color:
            return gfs, None, None, None, gW1, gb1, gW2, gb2, None, None, None, None
        return gfs, gfc, None, None, gW1, gb1, gW2, gb2, gV1, gc1, gV2, gc2


def decode(f_shape: Tensor, f_color: Tensor, density_mlp, color_mlp, softplus: bool) -> tuple[Tensor, Tensor]:
    """Fused twin of the model's decoders: f_shape, f_color [..., D] -> (sigma [...] 1/metre, rgb [..., 3]);
    density ``exp(min(raw, 15))`` (trunc_exp) or softplus, colour ``sigmoid(color_mlp([f_color, f_shape]))``."""
    lead = f_shape.shape[:-1]
    D = f_shape.shape[-1]
    sigma, rgb = _Decode.apply(f_shape.reshape(-1, D), f_color.reshape(-1, D), softplus, True,
                               *_mlp_weights(density_mlp, color_mlp))
    return sigma.view(lead), rgb.view(*lead, 3)


def density(f_shape: Tensor, density_mlp, color_mlp, softplus: bool) -> Tensor:
    """The density alone (no colour work): f_shape [..., D] -> sigma [...]."""
    lead = f_shape.shape[:-1]
    D = f_shape.shape[-1]
    (sigma,) = _Decode.apply(f_shape.reshape(-1, D), f_shape.reshape(-1, D), softplus, False,
                             *_mlp_weights(density_mlp, color_mlp))
    return sigma.view(lead)


def render(grids_shape, grids_color, density_mlp, color_mlp, softplus: bool, origins: Tensor, dirs: Tensor,
           near: Tensor, far: Tensor, n_samples: int, stop_transmittance: float = 0.0,
           color_min_weight: float = -1.0) -> Tensor:
    """Fused twin of ``render_instances(..., stratified=False)`` for inference (no gradients): the formed
    grids per level (``[I or 1, N^3, C]``, shape and colour), the decoders, rays origins / dirs [I, R, 3]
    NOCS with near / far [I, R] metres (far <= near: a miss, all zeros) -> [I, R, 8] (NOCS 3, occupancy,
    colour over black 3, depth). Two optional shortcuts: a ray stops once its transmittance falls below
    ``stop_transmittance`` (what the rest of the ray could still add is below it: occupancy and colour
    change by at most that much, depth by at most that times the ray's far end), and colour is evaluated only at samples of weight above
    ``color_min_weight`` (the colour loses at most n_samples times that). The defaults (0, -1) evaluate
    every sample, as the torch path does."""
    import math
    gs = tuple(_np(g).reshape(g.shape[0], -1) for g in grids_shape)
    gc = tuple(_np(g).reshape(g.shape[0], -1) for g in grids_color)
    Ns = tuple(round(g.shape[1] ** (1.0 / 3.0)) for g in grids_shape)
    C = int(grids_shape[0].shape[-1])
    W1, b1, W2, b2, V1, c1, V2, c2 = (t.detach() for t in _mlp_weights(density_mlp, color_mlp))
    I, R, _ = origins.shape
    out = torch.empty(I, R, 8, dtype=torch.float32)
    stop = math.inf if stop_transmittance <= 0.0 else -math.log(stop_transmittance)
    _render(gs, gc, Ns, C, _np(W1.t()), _np(b1), _np(W2), _np(b2), _np(V1.t()), _np(c1), _np(V2), _np(c2),
            bool(softplus), _np(origins), _np(dirs), _np(near), _np(far), int(n_samples), np.float32(stop),
            np.float32(color_min_weight), out.numpy())
    return out
