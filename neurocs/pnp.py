"""Batched 4-DoF PnP (yaw + box centre) with a robust random-sample initialization.

Problem
-------
For every object ``n`` with points ``i`` (padding masked out)::

    minimize_{theta, t}  sum_i  huber_delta( || w_i * (pi(R_y(theta) x_i + t + b) - p_i) || )

* ``x_i``  [N, K, 3]: object-frame points in metres (``x = o * [l, h, w]`` from NOCS ``o``), frame of
  :mod:`neurocs.geometry` (x along the length, y down, z along the width).
* ``R_y``  = :func:`neurocs.geometry.yaw_to_rotation`: ``[[c, 0, s], [0, 1, 0], [-s, 0, c]]``.
* ``t``    [N, 3]: the 3D box *centre* in the rectified camera-0 frame (not KITTI's bottom centre).
* ``b``    [3] or [N, 3]: camera-2 offset ``K^-1 P2[:, 3]`` (:func:`neurocs.geometry.split_p2`);
  projecting ``X`` with ``P2`` equals projecting ``X + b`` with ``K``.
* ``pi([X, Y, Z]) = [X / Z, Y / Z]``; ``Z`` is clamped to ``>= eps`` (points at/behind the camera give a
  large but finite residual and no depth derivative).
* ``p_i``  [N, K, 2]: normalized image points ``K^-1 [u, v, 1]`` (first two components).
* ``w_i``  [N, K, 2] or [N, K]: per-point (per-axis) weights, e.g. foreground prob / sigma in normalized
  units. The Huber function acts on the per-point *norm* of the weighted 2-vector residual:
  ``huber(e) = e^2 / 2`` for ``e <= delta`` and ``delta (e - delta / 2)`` beyond.
* ``mask`` [N, K] bool (optional): real points; padded points (mask False) never contribute, whatever
  their values (NaN padding included).

Solver
------
Levenberg-Marquardt on the 4 parameters ``q = (theta, tx, ty, tz)`` with the analytic Jacobian, Huber by
iteratively reweighted least squares (IRLS weight ``min(1, delta / e)``), Marquardt damping
``A = H + lam * diag(max(diag(H), floor))`` and a trust-region rule: a step is kept only if the robust
cost falls (then ``lam /= 10``), otherwise it is rejected and ``lam *= 10``. Each iteration evaluates
cost, ``H = J^T W J`` and ``g = J^T W r`` once, at the candidate (so an accepted candidate already carries
the normal equations of the next iteration). The iteration count is fixed; an object whose relative step
``||dq|| / (1 + ||t||)`` or (accepted) relative cost decrease falls below ``tol`` is frozen by a
per-object mask (and the numba path simply leaves its loop there: same iterates). The step test is
the main one: ``||dq|| / (1 + ||t||) < tol``; an accepted relative cost decrease below ``tol**2`` also
stops (the IRLS cost is flat along the yaw-depth valley of side-on cars, so a cost test at ``tol`` would
stop millimetres short).

Robust initialization (EPro-PnP's random-sample LM, "RSLMSolver"): per object ``num_proposals``
subsets of ``points_per_proposal`` points are drawn *with replacement* with probability proportional to
the scalar weight ``mean(w_i) * mask_i`` (inverse-CDF sampling, cheap for any K), each with a random yaw
in ``[-pi, pi)``. Given a yaw the projection equations are *linear* in ``t``::

    tx - p_u tz = p_u (Zr + b_z) - Xr - b_x,    ty - p_v tz = p_v (Zr + b_z) - y - b_y

(``Xr, Zr`` = rotated point), so each proposal's translation is the weighted linear least-squares solution
on its subset (exact for noise-free data; ``tz`` clamped to >= ``0.5`` m). Each proposal then takes
``proposal_iter`` LM steps on its subset, the proposal of lowest *all-point* robust cost is kept, and LM
refines it on all points for ``num_iter`` iterations. ``init_yaw`` (and optionally ``init_t``; without it
``t`` comes from the linear solve on all points) replaces the random start by plain LM.

Two implementations of exactly this algorithm:

* torch (any device, float32 or float64; the CUDA path): batched, branch-free, masks per object.
* numba (CPU, float64 inside whatever the input dtype): one fused kernel per object, parallel over
  objects; the all-point proposal cost is evaluated in chunks and abandoned as soon as its partial
  sum exceeds the best full cost so far (the sum is non-negative, so the arg-min is unchanged).

``backend="auto"`` takes numba for CPU tensors and torch otherwise. Both draw the same random proposals
from the given ``torch.Generator`` and are tested against each other and against the slow scipy
reference :func:`solve_pnp_reference`.

Default ``huber_delta = 0.01`` (normalized units): with unit weights that is ~7 px at KITTI's focal
length (~721 px), i.e. a few times the expected NOCS noise; with weights ~1/sigma the residual is in
units of sigma and a larger delta (e.g. 1-3) is appropriate — pass it explicitly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

try:  # numba is a declared dependency; the torch path works without it.
    import numba as nb
    _HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    nb = None
    _HAVE_NUMBA = False

__all__ = ["PnPResult", "solve_pnp_4dof", "reprojection_residual", "jacobian_wrt_t", "solve_pnp_reference",
           "DEFAULT_EPS", "DEFAULT_HUBER_DELTA"]

DEFAULT_EPS = 1e-3           # minimum depth (metres) in the projection; Z <= eps is clamped to eps
DEFAULT_HUBER_DELTA = 0.01   # normalized units (~7 px at f = 721 px for unit weights)
_INIT_MIN_DEPTH = 0.5        # metres: the linear translation guess is clamped to tz >= this
_LAM_MIN, _LAM_MAX = 1e-12, 1e12
_TINY = 1e-30


@dataclass
class PnPResult:
    """Result of :func:`solve_pnp_4dof` (N objects)."""
    yaw: Tensor         # [N] radians, wrapped to [-pi, pi), camera-y rotation (geometry.yaw_to_rotation)
    t: Tensor           # [N, 3] box centre, camera frame, metres
    cost: Tensor        # [N] final robust cost, sum over points of huber(||w (pi(.) - p)||)
    converged: Tensor   # [N] bool: relative step < tol (or cost change < tol^2) in the last iteration, finite,
                        #     and at least 2 real points
    covariance: Tensor  # [N, 4, 4] (J^T W J)^-1 of (theta, tx, ty, tz) at the solution (W = IRLS weights;
                        #     J includes the point weights); NaN where J^T W J is singular


# ----------------------------------------------------------------------------------------------------
# shared helpers (torch)
# ----------------------------------------------------------------------------------------------------

def _rotate_y(x: Tensor, yaw: Tensor):
    """x [..., K, 3], yaw [...] -> (Xr, Y, Zr) each [..., K]: R_y(yaw) x."""
    c = torch.cos(yaw)[..., None]
    s = torch.sin(yaw)[..., None]
    x0, x1, x2 = x.unbind(-1)
    return c * x0 + s * x2, x1, c * x2 - s * x0


def reprojection_residual(x_obj: Tensor, yaw: Tensor, t: Tensor, b: Tensor, p_norm: Tensor,
                          eps: float = DEFAULT_EPS) -> Tensor:
    """Unweighted residual ``pi(R_y(yaw) x + t + b) - p`` -> [N, K, 2] (normalized units).

    x_obj [N, K, 3] object frame metres; yaw [N]; t [N, 3] box centre camera frame; b [3] or [N, 3];
    p_norm [N, K, 2]. Depth is clamped to ``>= eps``."""
    b = torch.as_tensor(b, dtype=x_obj.dtype, device=x_obj.device).expand(t.shape)
    Xr, Y, Zr = _rotate_y(x_obj, yaw)
    tb = t + b
    iz = 1.0 / torch.clamp(Zr + tb[..., 2:3], min=eps)
    return torch.stack([(Xr + tb[..., 0:1]) * iz, (Y + tb[..., 1:2]) * iz], -1) - p_norm


def jacobian_wrt_t(x_obj: Tensor, yaw: Tensor, t: Tensor, b: Tensor, eps: float = DEFAULT_EPS) -> Tensor:
    """d(residual)/d(t) of :func:`reprojection_residual` -> [N, K, 2, 3] (the student's "Jacobian map").

    With ``[X, Y, Z] = R_y x + t + b``: ``du/dtx = 1/Z, du/dty = 0, du/dtz = -X/Z^2``,
    ``dv/dtx = 0, dv/dty = 1/Z, dv/dtz = -Y/Z^2`` (only these 4 entries are non-zero; the depth terms are
    zero for clamped points, Z <= eps). Unweighted."""
    b = torch.as_tensor(b, dtype=x_obj.dtype, device=x_obj.device).expand(t.shape)
    Xr, Y, Zr = _rotate_y(x_obj, yaw)
    tb = t + b
    Z = Zr + tb[..., 2:3]
    front = Z > eps
    iz = 1.0 / torch.clamp(Z, min=eps)
    u = torch.where(front, (Xr + tb[..., 0:1]) * iz, 0.0)
    v = torch.where(front, (Y + tb[..., 1:2]) * iz, 0.0)
    zero = torch.zeros_like(iz)
    row_u = torch.stack([iz, zero, -u * iz], -1)
    row_v = torch.stack([zero, iz, -v * iz], -1)
    return torch.stack([row_u, row_v], -2)


def _evaluate(x, p, w, b, q, delta, eps, normal=True):
    """Robust cost (and normal equations) at parameters q.

    x [..., K, 3], p [..., K, 2], w [..., K, 2] (0 for padding), b [..., 3], q [..., 4] = (yaw, t).
    Leading dims broadcast. Returns cost [...] and, if normal, H [..., 4, 4] = J^T W J, g [..., 4] = J^T W r.
    """
    Xr, Y, Zr = _rotate_y(x, q[..., 0])
    tb = q[..., 1:] + b
    X = Xr + tb[..., 0:1]
    Y = Y + tb[..., 1:2]
    Z = Zr + tb[..., 2:3]
    front = Z > eps
    iz = 1.0 / torch.clamp(Z, min=eps)
    u = X * iz
    v = Y * iz
    w0, w1 = w.unbind(-1)
    ru = w0 * (u - p[..., 0])
    rv = w1 * (v - p[..., 1])
    e = torch.sqrt(ru * ru + rv * rv)
    em = torch.clamp(e, max=delta)
    cost = (em * (e - 0.5 * em)).sum(-1)           # huber(e) = e^2/2 (e <= delta), delta (e - delta/2)
    if not normal:
        return cost
    om = delta / torch.clamp(e, min=delta)         # IRLS weight: 1 inside, delta / e outside
    uf = torch.where(front, u, 0.0)
    vf = torch.where(front, v, 0.0)
    a = w0 * iz
    c = w1 * iz
    zero = torch.zeros_like(a)
    # Weighted Jacobian rows of r = w * (pi(.) - p) w.r.t. (theta, tx, ty, tz):
    #   d(X)/d(theta) = Zr, d(Z)/d(theta) = -Xr, d(Y)/d(theta) = 0
    #   du = [ (Zr + u Xr) / Z, 1/Z, 0, -u/Z ],  dv = [ v Xr / Z, 0, 1/Z, -v/Z ]
    Ju = torch.stack([a * (Zr + uf * Xr), a, zero, -a * uf], -1)       # [..., K, 4]
    Jv = torch.stack([c * (vf * Xr), zero, c, -c * vf], -1)            # [..., K, 4]
    J = torch.cat([Ju, Jv], -2)                                        # [..., 2K, 4]
    r = torch.cat([ru, rv], -1)                                        # [..., 2K]
    om2 = torch.cat([om, om], -1)
    Jw = J * om2[..., None]
    H = Jw.transpose(-1, -2) @ J
    g = (Jw.transpose(-1, -2) @ r[..., None])[..., 0]
    return cost, H, g


def _damped_step(H, g, lam):
    """Solve (H + lam diag(max(diag H, floor))) dq = -g by Cholesky; dq = 0 where it fails."""
    d = torch.diagonal(H, dim1=-2, dim2=-1)
    floor = 1e-9 * d.amax(-1, keepdim=True) + _TINY
    D = torch.maximum(d, floor)
    A = H + torch.diag_embed(lam[..., None] * D)
    L, info = torch.linalg.cholesky_ex(A)
    step = torch.cholesky_solve(-g[..., None], L)[..., 0]
    ok = (info == 0) & torch.isfinite(step).all(-1)
    return torch.where(ok[..., None], step, 0.0)


def _lm_torch(x, p, w, b, q, delta, eps, lam0, n_iter, tol):
    """Batched LM from q [..., 4]. Returns (q, cost, H, converged)."""
    cost, H, g = _evaluate(x, p, w, b, q, delta, eps)
    lam = torch.full_like(cost, lam0)
    done = torch.zeros(cost.shape, dtype=torch.bool, device=cost.device)
    conv = torch.zeros_like(done)
    for _ in range(n_iter):
        step = _damped_step(H, g, lam)
        qc = q + step
        cost_c, H_c, g_c = _evaluate(x, p, w, b, qc, delta, eps)
        active = ~done
        finite_c = torch.isfinite(cost_c) & torch.isfinite(qc).all(-1)
        accept = active & finite_c & (cost_c < cost)
        rel_step = torch.linalg.vector_norm(step, dim=-1) / (1.0 + torch.linalg.vector_norm(q[..., 1:], dim=-1))
        rel_cost = (cost - cost_c) / torch.clamp(cost, min=_TINY)
        it_conv = torch.isfinite(cost) & ((rel_step < tol) | (accept & (rel_cost < tol * tol)))
        q = torch.where(accept[..., None], qc, q)
        cost = torch.where(accept, cost_c, cost)
        H = torch.where(accept[..., None, None], H_c, H)
        g = torch.where(accept[..., None], g_c, g)
        lam = torch.where(active, torch.where(accept, torch.clamp(lam * 0.1, min=_LAM_MIN),
                                              torch.clamp(lam * 10.0, max=_LAM_MAX)), lam)
        conv = torch.where(active, it_conv, conv)
        done = done | (active & it_conv)
    return q, cost, H, conv


def _linear_t(x, p, w, b, yaw):
    """Weighted linear least-squares translation given yaw (see module docstring).

    x [..., K, 3], p [..., K, 2], w [..., K, 2], b [..., 3], yaw [...] -> t [..., 3] with tz >= 0.5 m."""
    Xr, Y, Zr = _rotate_y(x, yaw)
    pu, pv = p.unbind(-1)
    au = w[..., 0] ** 2
    av = w[..., 1] ** 2
    ru = pu * (Zr + b[..., 2:3]) - Xr - b[..., 0:1]     # rhs of  tx - pu tz
    rv = pv * (Zr + b[..., 2:3]) - Y - b[..., 1:2]      # rhs of  ty - pv tz
    m00 = au.sum(-1)
    m11 = av.sum(-1)
    m02 = -(au * pu).sum(-1)
    m12 = -(av * pv).sum(-1)
    m22 = (au * pu * pu + av * pv * pv).sum(-1)
    r0 = (au * ru).sum(-1)
    r1 = (av * rv).sum(-1)
    r2 = -(au * pu * ru + av * pv * rv).sum(-1)
    return _solve3_sym(m00, m11, m22, m02, m12, r0, r1, r2)


def _solve3_sym(m00, m11, m22, m02, m12, r0, r1, r2):
    """Solve [[m00, 0, m02], [0, m11, m12], [m02, m12, m22]] t = r with a relative ridge; tz >= 0.5."""
    ridge = 1e-9 * (m00 + m11 + m22) + _TINY
    m00 = m00 + ridge
    m11 = m11 + ridge
    m22 = m22 + ridge
    # eliminate tx, ty: tx = (r0 - m02 tz)/m00, ty = (r1 - m12 tz)/m11
    s22 = m22 - m02 * m02 / m00 - m12 * m12 / m11
    s2 = r2 - m02 * r0 / m00 - m12 * r1 / m11
    tz = s2 / s22
    tz = torch.nan_to_num(tz, nan=_INIT_MIN_DEPTH)
    tz = torch.clamp(tz, min=_INIT_MIN_DEPTH)
    tx = (r0 - m02 * tz) / m00
    ty = (r1 - m12 * tz) / m11
    return torch.stack([tx, ty, tz], -1)


def _wrap(a: Tensor) -> Tensor:
    return torch.remainder(a + math.pi, 2.0 * math.pi) - math.pi


def _covariance(H: Tensor) -> Tensor:
    L, info = torch.linalg.cholesky_ex(H)
    ok = (info == 0)[..., None, None]
    L = torch.where(ok, L, torch.eye(4, dtype=H.dtype, device=H.device))   # cholesky_inverse raises on 0
    cov = torch.cholesky_inverse(L)
    return torch.where(ok, cov, torch.full_like(cov, float("nan")))


def _draw_proposals(wsc: Tensor, num_proposals: int, points_per_proposal: int, generator):
    """Random yaws [N, P] in [-pi, pi) and subset indices [N, P, S] drawn with replacement prop. to wsc.

    Drawn in float64 on the generator's device (CPU by default), returned on CPU."""
    N, K = wsc.shape
    gdev = generator.device if generator is not None else torch.device("cpu")
    yaw0 = (torch.rand(N, num_proposals, generator=generator, device=gdev, dtype=torch.float64) * 2.0 - 1.0) * math.pi
    u = torch.rand(N, num_proposals * points_per_proposal, generator=generator, device=gdev, dtype=torch.float64)
    cdf = torch.cumsum(wsc.to(device=gdev, dtype=torch.float64), -1)
    idx = torch.searchsorted(cdf, u * cdf[:, -1:], right=True).clamp_(max=K - 1)
    return yaw0, idx.reshape(N, num_proposals, points_per_proposal)


# ----------------------------------------------------------------------------------------------------
# public solver
# ----------------------------------------------------------------------------------------------------

def _prepare(x_obj, p_norm, weights, b, mask):
    if x_obj.ndim != 3 or x_obj.shape[-1] != 3:
        raise ValueError(f"solve_pnp_4dof: x_obj must be [N, K, 3], got {tuple(x_obj.shape)}")
    N, K, _ = x_obj.shape
    if p_norm.shape != (N, K, 2):
        raise ValueError(f"solve_pnp_4dof: p_norm must be [N, K, 2] = {(N, K, 2)}, got {tuple(p_norm.shape)}")
    dtype, dev = x_obj.dtype, x_obj.device
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"solve_pnp_4dof: x_obj must be float32 or float64, got {dtype}")
    w = torch.as_tensor(weights, dtype=dtype, device=dev)
    if w.shape == (N, K):
        w = w[..., None].expand(N, K, 2)
    if w.shape != (N, K, 2):
        raise ValueError(f"solve_pnp_4dof: weights must be [N, K] or [N, K, 2], got {tuple(w.shape)}")
    b = torch.as_tensor(b, dtype=dtype, device=dev)
    if b.shape == (3,):
        b = b.expand(N, 3)
    if b.shape != (N, 3):
        raise ValueError(f"solve_pnp_4dof: b must be [3] or [N, 3], got {tuple(b.shape)}")
    p = p_norm.to(dtype)
    if mask is not None:
        mask = torch.as_tensor(mask, device=dev)
        if mask.shape != (N, K) or mask.dtype != torch.bool:
            raise ValueError(f"solve_pnp_4dof: mask must be bool [N, K], got {mask.dtype} {tuple(mask.shape)}")
        m3 = mask[..., None]
        x_obj = torch.where(m3, x_obj, 0.0)
        p = torch.where(m3, p, 0.0)
        w = torch.where(m3, w, 0.0)
    if not (bool(torch.isfinite(x_obj).all()) and bool(torch.isfinite(p).all()) and bool(torch.isfinite(w).all())):
        bad = (~torch.isfinite(x_obj).all(-1) | ~torch.isfinite(p).all(-1) | ~torch.isfinite(w).all(-1)).any(-1)
        raise ValueError(f"solve_pnp_4dof: non-finite x_obj / p_norm / weights at real points of objects "
                         f"{torch.nonzero(bad)[:10, 0].tolist()} (mask them out)")
    if bool((w < 0).any()):
        raise ValueError("solve_pnp_4dof: weights must be >= 0")
    valid = (w > 0).any(-1)                       # [N, K]
    return x_obj.contiguous(), p.contiguous(), w.contiguous(), b.contiguous(), valid


def solve_pnp_4dof(x_obj: Tensor, p_norm: Tensor, weights: Tensor, b: Tensor, mask: Tensor | None = None, *,
                   num_proposals: int = 64, points_per_proposal: int = 16, proposal_iter: int = 5,
                   num_iter: int = 15, huber_delta: float = DEFAULT_HUBER_DELTA, initial_damping: float = 1e-3,
                   init_yaw: Tensor | None = None, init_t: Tensor | None = None,
                   generator: torch.Generator | None = None, tol: float | None = None,
                   eps: float = DEFAULT_EPS, backend: str = "auto") -> PnPResult:
    """Batched robust 4-DoF PnP; conventions in the module docstring.

    x_obj [N, K, 3] object frame metres; p_norm [N, K, 2] normalized image points; weights [N, K, 2] or
    [N, K] (>= 0); b [3] or [N, 3] camera-2 offset; mask [N, K] bool or None.
    init_yaw [N] (and optionally init_t [N, 3]) skip the random start. tol defaults to 1e-7 (float64) or
    1e-5 (float32). backend: "auto" (numba on CPU, torch elsewhere), "torch" or "numba" (CPU only).
    Returns tensors in the dtype and on the device of x_obj.
    """
    x, p, w, b, valid = _prepare(x_obj, p_norm, weights, b, mask)
    N, K, _ = x.shape
    dtype, dev = x.dtype, x.device
    if tol is None:
        tol = 1e-7 if dtype == torch.float64 else 1e-5
    if init_t is not None and init_yaw is None:
        raise ValueError("solve_pnp_4dof: init_t given without init_yaw")
    if backend == "auto":
        backend = "numba" if (dev.type == "cpu" and _HAVE_NUMBA) else "torch"
    if backend not in ("torch", "numba"):
        raise ValueError(f"solve_pnp_4dof: unknown backend {backend!r}")
    if backend == "numba" and (dev.type != "cpu" or not _HAVE_NUMBA):
        raise ValueError("solve_pnp_4dof: the numba backend needs CPU tensors and numba")
    if N == 0:                                           # explicit empty-batch path
        return PnPResult(yaw=x.new_zeros(0), t=x.new_zeros(0, 3), cost=x.new_zeros(0),
                         converged=torch.zeros(0, dtype=torch.bool, device=dev), covariance=x.new_zeros(0, 4, 4))
    n_valid = valid.sum(-1)
    delta = float(huber_delta)

    if init_yaw is not None:
        yaw_i = torch.as_tensor(init_yaw, dtype=dtype, device=dev).reshape(N)
        if init_t is None:
            t_i = _linear_t(x, p, w, b, yaw_i)
        else:
            t_i = torch.as_tensor(init_t, dtype=dtype, device=dev).reshape(N, 3)
        q_init = torch.cat([yaw_i[:, None], t_i], -1)
        yaw0 = idx = None
    else:
        q_init = None
        wsc = w.mean(-1)
        yaw0, idx = _draw_proposals(wsc, num_proposals, points_per_proposal, generator)

    if backend == "numba":
        q, cost, conv, cov = _solve_numba(x, p, w, b, q_init, yaw0, idx, delta, eps, initial_damping,
                                          proposal_iter, num_iter, tol)
    else:
        q, cost, conv, cov = _solve_torch(x, p, w, b, q_init, yaw0, idx, delta, eps, initial_damping,
                                          proposal_iter, num_iter, tol)
    conv = conv & (n_valid >= 2) & torch.isfinite(q).all(-1) & torch.isfinite(cost)
    return PnPResult(yaw=_wrap(q[:, 0]), t=q[:, 1:].contiguous(), cost=cost, converged=conv, covariance=cov)


def _solve_torch(x, p, w, b, q_init, yaw0, idx, delta, eps, lam0, proposal_iter, num_iter, tol):
    N, K, _ = x.shape
    dtype, dev = x.dtype, x.device
    if q_init is None:
        P, S = idx.shape[1:]
        idx = idx.to(dev)
        yaw0 = yaw0.to(device=dev, dtype=dtype)
        flat = idx.reshape(N, P * S)
        xs = torch.gather(x, 1, flat[..., None].expand(N, P * S, 3)).reshape(N, P, S, 3)
        ps = torch.gather(p, 1, flat[..., None].expand(N, P * S, 2)).reshape(N, P, S, 2)
        ws = torch.gather(w, 1, flat[..., None].expand(N, P * S, 2)).reshape(N, P, S, 2)
        bp = b[:, None, :].expand(N, P, 3)
        tp = _linear_t(xs, ps, ws, bp, yaw0)
        qp = torch.cat([yaw0[..., None], tp], -1)                                  # [N, P, 4]
        if proposal_iter > 0:
            qp, _, _, _ = _lm_torch(xs, ps, ws, bp, qp, delta, eps, lam0, proposal_iter, tol)
        # all-point cost of every proposal, in chunks of proposals to bound the [N, Pc, K] temporaries
        chunk = max(1, min(P, (1 << 22) // max(1, N * K)))
        costs = []
        for j in range(0, P, chunk):
            qc = qp[:, j:j + chunk]
            costs.append(_evaluate(x[:, None], p[:, None], w[:, None], b[:, None], qc, delta, eps, normal=False))
        cost_all = torch.cat(costs, 1)
        cost_all = torch.where(torch.isfinite(cost_all), cost_all, torch.inf)
        best = torch.argmin(cost_all, 1)
        q_init = qp[torch.arange(N, device=dev), best]
    q, cost, H, conv = _lm_torch(x, p, w, b, q_init, delta, eps, lam0, num_iter, tol)
    return q, cost, conv, _covariance(H)


# ----------------------------------------------------------------------------------------------------
# numba CPU path: the same algorithm, one fused kernel, parallel over objects, float64 inside
# ----------------------------------------------------------------------------------------------------

# Reassociation lets LLVM vectorize the per-point sums (AVX-512: 8 float64 lanes); no nnan/ninf, so
# non-finite values keep their IEEE meaning and the finiteness checks stay valid.
_NB_FASTMATH = {"reassoc", "contract"}
_COST_CHUNK = 64

if _HAVE_NUMBA:
    @nb.njit(cache=True, fastmath=_NB_FASTMATH, error_model="numpy")
    def _nb_eval(x0, x1, x2, p0, p1, w0, w1, n, yaw, tx, ty, tz, delta, eps, Hg):
        """cost at (yaw, t+b) over points 0..n-1; Hg[0:10] = upper H (00,01,02,03,11,12,13,22,23,33), Hg[10:14] = g."""
        c = math.cos(yaw)
        s = math.sin(yaw)
        cost = 0.0
        h00 = 0.0; h01 = 0.0; h02 = 0.0; h03 = 0.0; h11 = 0.0; h13 = 0.0; h22 = 0.0; h23 = 0.0; h33 = 0.0
        g0 = 0.0; g1 = 0.0; g2 = 0.0; g3 = 0.0
        for k in range(n):
            Xr = c * x0[k] + s * x2[k]
            Zr = c * x2[k] - s * x0[k]
            X = Xr + tx
            Y = x1[k] + ty
            Z = Zr + tz
            fr = 1.0 if Z > eps else 0.0
            iz = 1.0 / max(Z, eps)
            u = X * iz
            v = Y * iz
            ru = w0[k] * (u - p0[k])
            rv = w1[k] * (v - p1[k])
            e = math.sqrt(ru * ru + rv * rv)
            em = min(e, delta)
            cost += em * (e - 0.5 * em)
            om = delta / max(e, delta)
            uf = fr * u
            vf = fr * v
            a = w0[k] * iz
            cc = w1[k] * iz
            ju0 = a * (Zr + uf * Xr)
            ju3 = -a * uf
            jv0 = cc * (vf * Xr)
            jv3 = -cc * vf
            oa = om * a
            oc = om * cc
            oju0 = om * ju0
            ojv0 = om * jv0
            h00 += oju0 * ju0 + ojv0 * jv0
            h01 += oju0 * a
            h02 += ojv0 * cc
            h03 += oju0 * ju3 + ojv0 * jv3
            h11 += oa * a
            h13 += oa * ju3
            h22 += oc * cc
            h23 += oc * jv3
            h33 += om * (ju3 * ju3 + jv3 * jv3)
            g0 += oju0 * ru + ojv0 * rv
            g1 += oa * ru
            g2 += oc * rv
            g3 += om * (ju3 * ru + jv3 * rv)
        Hg[0] = h00; Hg[1] = h01; Hg[2] = h02; Hg[3] = h03; Hg[4] = h11; Hg[5] = 0.0; Hg[6] = h13
        Hg[7] = h22; Hg[8] = h23; Hg[9] = h33
        Hg[10] = g0; Hg[11] = g1; Hg[12] = g2; Hg[13] = g3
        return cost

    @nb.njit(cache=True, fastmath=_NB_FASTMATH, error_model="numpy")
    def _nb_cost_bounded(x0, x1, x2, p0, p1, w0, w1, n, yaw, tx, ty, tz, delta, eps, bound):
        """Robust cost over points 0..n-1, abandoned (returns inf) once a chunk's partial sum exceeds bound."""
        c = math.cos(yaw)
        s = math.sin(yaw)
        total = 0.0
        for k0 in range(0, n, _COST_CHUNK):
            k1 = min(n, k0 + _COST_CHUNK)
            part = 0.0
            for k in range(k0, k1):
                X = c * x0[k] + s * x2[k] + tx
                Y = x1[k] + ty
                iz = 1.0 / max(c * x2[k] - s * x0[k] + tz, eps)
                ru = w0[k] * (X * iz - p0[k])
                rv = w1[k] * (Y * iz - p1[k])
                e = math.sqrt(ru * ru + rv * rv)
                em = min(e, delta)
                part += em * (e - 0.5 * em)
            total += part
            if not (total <= bound):
                return np.inf
        return total

    @nb.njit(cache=True, error_model="numpy")
    def _nb_chol4(Hg, lam, A, out_L):
        """Cholesky of H + lam diag(max(diag H, floor)) from packed Hg; returns False if not PD."""
        d0 = Hg[0]; d1 = Hg[4]; d2 = Hg[7]; d3 = Hg[9]
        floor = 1e-9 * max(max(d0, d1), max(d2, d3)) + 1e-30
        A[0, 0] = Hg[0] + lam * max(d0, floor); A[0, 1] = Hg[1]; A[0, 2] = Hg[2]; A[0, 3] = Hg[3]
        A[1, 1] = Hg[4] + lam * max(d1, floor); A[1, 2] = Hg[5]; A[1, 3] = Hg[6]
        A[2, 2] = Hg[7] + lam * max(d2, floor); A[2, 3] = Hg[8]
        A[3, 3] = Hg[9] + lam * max(d3, floor)
        for i in range(4):
            for j in range(i):
                A[i, j] = A[j, i]
        return _nb_chol_inplace(A, out_L)

    @nb.njit(cache=True, error_model="numpy")
    def _nb_chol_inplace(A, L):
        for i in range(4):
            for j in range(4):
                L[i, j] = 0.0
        for j in range(4):
            sacc = A[j, j]
            for k in range(j):
                sacc -= L[j, k] * L[j, k]
            if not (sacc > 0.0):
                return False
            L[j, j] = math.sqrt(sacc)
            for i in range(j + 1, 4):
                sacc = A[i, j]
                for k in range(j):
                    sacc -= L[i, k] * L[j, k]
                L[i, j] = sacc / L[j, j]
        return True

    @nb.njit(cache=True, error_model="numpy")
    def _nb_chol_solve(L, rhs, out):
        y = np.empty(4)
        for i in range(4):
            sacc = rhs[i]
            for k in range(i):
                sacc -= L[i, k] * y[k]
            y[i] = sacc / L[i, i]
        for i in range(3, -1, -1):
            sacc = y[i]
            for k in range(i + 1, 4):
                sacc -= L[k, i] * out[k]
            out[i] = sacc / L[i, i]

    @nb.njit(cache=True, error_model="numpy")
    def _nb_lm(x0, x1, x2, p0, p1, w0, w1, n, bx, by, bz, q, delta, eps, lam0, n_iter, tol, Hg, scratch):
        """LM from q (in place). Returns (cost, converged); Hg holds H, g at the returned q."""
        A = scratch[0]
        L = scratch[1]
        Hc = np.empty(14)
        rhs = np.empty(4)
        step = np.empty(4)
        cost = _nb_eval(x0, x1, x2, p0, p1, w0, w1, n, q[0], q[1] + bx, q[2] + by, q[3] + bz, delta, eps, Hg)
        lam = lam0
        conv = False
        for _ in range(n_iter):
            ok = _nb_chol4(Hg, lam, A, L)
            if ok:
                for i in range(4):
                    rhs[i] = -Hg[10 + i]
                _nb_chol_solve(L, rhs, step)
                for i in range(4):
                    if not math.isfinite(step[i]):
                        ok = False
            if not ok:
                for i in range(4):
                    step[i] = 0.0
            qc0 = q[0] + step[0]; qc1 = q[1] + step[1]; qc2 = q[2] + step[2]; qc3 = q[3] + step[3]
            cost_c = _nb_eval(x0, x1, x2, p0, p1, w0, w1, n, qc0, qc1 + bx, qc2 + by, qc3 + bz, delta, eps, Hc)
            finite_c = math.isfinite(cost_c) and math.isfinite(qc0) and math.isfinite(qc1) \
                and math.isfinite(qc2) and math.isfinite(qc3)
            accept = finite_c and cost_c < cost
            sn = math.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2 + step[3] ** 2)
            tn = math.sqrt(q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
            rel_step = sn / (1.0 + tn)
            rel_cost = (cost - cost_c) / max(cost, 1e-30)
            it_conv = math.isfinite(cost) and (rel_step < tol or (accept and rel_cost < tol * tol))
            if accept:
                q[0] = qc0; q[1] = qc1; q[2] = qc2; q[3] = qc3
                cost = cost_c
                for i in range(14):
                    Hg[i] = Hc[i]
                lam = max(lam * 0.1, 1e-12)
            else:
                lam = min(lam * 10.0, 1e12)
            conv = it_conv
            if it_conv:
                break
        return cost, conv

    @nb.njit(cache=True, error_model="numpy")
    def _nb_linear_t(x0, x1, x2, p0, p1, w0, w1, n, bx, by, bz, yaw, q):
        c = math.cos(yaw)
        s = math.sin(yaw)
        m00 = 0.0; m11 = 0.0; m02 = 0.0; m12 = 0.0; m22 = 0.0; r0 = 0.0; r1 = 0.0; r2 = 0.0
        for k in range(n):
            Xr = c * x0[k] + s * x2[k]
            Zr = c * x2[k] - s * x0[k]
            pu = p0[k]
            pv = p1[k]
            au = w0[k] * w0[k]
            av = w1[k] * w1[k]
            ru = pu * (Zr + bz) - Xr - bx
            rv = pv * (Zr + bz) - x1[k] - by
            m00 += au
            m11 += av
            m02 -= au * pu
            m12 -= av * pv
            m22 += au * pu * pu + av * pv * pv
            r0 += au * ru
            r1 += av * rv
            r2 -= au * pu * ru + av * pv * rv
        ridge = 1e-9 * (m00 + m11 + m22) + 1e-30
        m00 += ridge; m11 += ridge; m22 += ridge
        s22 = m22 - m02 * m02 / m00 - m12 * m12 / m11
        s2 = r2 - m02 * r0 / m00 - m12 * r1 / m11
        tz = s2 / s22
        if math.isnan(tz):
            tz = 0.5
        tz = max(tz, 0.5)
        q[0] = yaw
        q[1] = (r0 - m02 * tz) / m00
        q[2] = (r1 - m12 * tz) / m11
        q[3] = tz

    @nb.njit(parallel=True, cache=True, error_model="numpy")
    def _nb_solve(X, Pn, W, B, q_init, use_init, yaw0, idx, delta, eps, lam0, proposal_iter, num_iter, tol,
                  out_q, out_cost, out_conv, out_cov):
        """X [3, N, K], Pn [2, N, K], W [2, N, K], B [N, 3], q_init [N, 4], yaw0 [N, P], idx [N, P, S]."""
        N = X.shape[1]
        K = X.shape[2]
        P = idx.shape[1]
        S = idx.shape[2]
        for n in nb.prange(N):
            x0 = X[0, n]; x1 = X[1, n]; x2 = X[2, n]; p0 = Pn[0, n]; p1 = Pn[1, n]; w0 = W[0, n]; w1 = W[1, n]
            bx = B[n, 0]; by = B[n, 1]; bz = B[n, 2]
            scratch = np.empty((2, 4, 4))
            Hg = np.empty(14)
            q = np.empty(4)
            if use_init:
                for i in range(4):
                    q[i] = q_init[n, i]
            else:
                sx0 = np.empty(S); sx1 = np.empty(S); sx2 = np.empty(S); sp0 = np.empty(S); sp1 = np.empty(S)
                sw0 = np.empty(S); sw1 = np.empty(S)
                qp = np.empty(4)
                best = np.inf
                for i in range(4):
                    q[i] = np.nan
                for j in range(P):
                    for k in range(S):
                        ii = idx[n, j, k]
                        sx0[k] = x0[ii]; sx1[k] = x1[ii]; sx2[k] = x2[ii]; sp0[k] = p0[ii]; sp1[k] = p1[ii]
                        sw0[k] = w0[ii]; sw1[k] = w1[ii]
                    _nb_linear_t(sx0, sx1, sx2, sp0, sp1, sw0, sw1, S, bx, by, bz, yaw0[n, j], qp)
                    if proposal_iter > 0:
                        _nb_lm(sx0, sx1, sx2, sp0, sp1, sw0, sw1, S, bx, by, bz, qp, delta, eps, lam0,
                               proposal_iter, tol, Hg, scratch)
                    cj = _nb_cost_bounded(x0, x1, x2, p0, p1, w0, w1, K, qp[0], qp[1] + bx, qp[2] + by,
                                          qp[3] + bz, delta, eps, best)
                    if cj < best:
                        best = cj
                        for i in range(4):
                            q[i] = qp[i]
                if not (best < np.inf):       # every proposal non-finite: fall back to the first one
                    _nb_linear_t(x0, x1, x2, p0, p1, w0, w1, K, bx, by, bz, yaw0[n, 0], q)
            cost, conv = _nb_lm(x0, x1, x2, p0, p1, w0, w1, K, bx, by, bz, q, delta, eps, lam0, num_iter, tol,
                                Hg, scratch)
            for i in range(4):
                out_q[n, i] = q[i]
            out_cost[n] = cost
            out_conv[n] = conv
            # covariance = H^-1 at the solution
            A = scratch[0]
            L = scratch[1]
            ok = _nb_chol4(Hg, 0.0, A, L)
            e = np.zeros(4)
            col = np.empty(4)
            for j in range(4):
                if ok:
                    for i in range(4):
                        e[i] = 1.0 if i == j else 0.0
                    _nb_chol_solve(L, e, col)
                    for i in range(4):
                        out_cov[n, i, j] = col[i]
                else:
                    for i in range(4):
                        out_cov[n, i, j] = np.nan


def _solve_numba(x, p, w, b, q_init, yaw0, idx, delta, eps, lam0, proposal_iter, num_iter, tol):
    dtype = x.dtype
    N, K, _ = x.shape
    X = np.ascontiguousarray(x.detach().to(torch.float64).permute(2, 0, 1).numpy())
    Pn = np.ascontiguousarray(p.detach().to(torch.float64).permute(2, 0, 1).numpy())
    W = np.ascontiguousarray(w.detach().to(torch.float64).permute(2, 0, 1).numpy())
    B = np.ascontiguousarray(b.detach().to(torch.float64).numpy())
    if q_init is None:
        use_init = False
        qi = np.zeros((N, 4))
        y0 = np.ascontiguousarray(yaw0.cpu().numpy().astype(np.float64))
        ix = np.ascontiguousarray(idx.cpu().numpy().astype(np.int64))
    else:
        use_init = True
        qi = np.ascontiguousarray(q_init.detach().to(torch.float64).numpy())
        y0 = np.zeros((N, 1))
        ix = np.zeros((N, 1, 1), np.int64)
    out_q = np.empty((N, 4))
    out_cost = np.empty(N)
    out_conv = np.empty(N, np.bool_)
    out_cov = np.empty((N, 4, 4))
    _nb_solve(X, Pn, W, B, qi, use_init, y0, ix, float(delta), float(eps), float(lam0), int(proposal_iter),
              int(num_iter), float(tol), out_q, out_cost, out_conv, out_cov)
    to = lambda a: torch.from_numpy(a).to(dtype)  # noqa: E731
    return to(out_q), to(out_cost), torch.from_numpy(out_conv), to(out_cov)


# ----------------------------------------------------------------------------------------------------
# slow reference
# ----------------------------------------------------------------------------------------------------

def solve_pnp_reference(x_obj, p_norm, weights, b, huber_delta, init_yaw, init_t, eps: float = DEFAULT_EPS):
    """Slow, obviously correct reference: per object ``scipy.optimize.least_squares(loss="huber",
    f_scale=huber_delta)`` in numpy float64, from the given start, on the residual vector
    ``e_i = || w_i * (pi(R_y x_i + t + b) - p_i) ||`` (one entry per real point, so that scipy's Huber on
    each entry is the Huber of the per-point norm), finite-difference Jacobian, Jacobian-scaled variables,
    tolerances 1e-15 and one restart from its own solution.

    x_obj [N, K, 3], p_norm [N, K, 2], weights [N, K, 2] or [N, K] (0 = padding), b [3] or [N, 3],
    init_yaw [N], init_t [N, 3] -> (yaw [N] wrapped, t [N, 3]) numpy float64."""
    from scipy.optimize import least_squares

    x = np.asarray(x_obj, np.float64)
    pn = np.asarray(p_norm, np.float64)
    w = np.asarray(weights, np.float64)
    if w.ndim == 2:
        w = np.repeat(w[..., None], 2, -1)
    N = x.shape[0]
    b = np.broadcast_to(np.asarray(b, np.float64), (N, 3))
    yaw_out = np.zeros(N)
    t_out = np.zeros((N, 3))
    for n in range(N):
        keep = (w[n] > 0).any(-1)
        xn, pnn, wn, bn = x[n][keep], pn[n][keep], w[n][keep], b[n]

        def fun(q):
            c, s = np.cos(q[0]), np.sin(q[0])
            R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
            Xc = xn @ R.T + q[1:] + bn
            z = np.maximum(Xc[:, 2], eps)
            r = wn * (Xc[:, :2] / z[:, None] - pnn)
            return np.sqrt((r ** 2).sum(-1))

        q0 = np.concatenate([[float(np.asarray(init_yaw)[n])], np.asarray(init_t, np.float64)[n]])
        opts = dict(loss="huber", f_scale=huber_delta, method="trf", jac="3-point", x_scale="jac",
                    xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=5000)
        sol = least_squares(fun, q0, **opts)
        sol = least_squares(fun, sol.x, **opts)   # a restart: trf creeps along the flat yaw-depth valley
        yaw_out[n] = (sol.x[0] + np.pi) % (2 * np.pi) - np.pi
        t_out[n] = sol.x[1:]
    return yaw_out, t_out


# ----------------------------------------------------------------------------------------------------
# synthetic problems (tests and benchmarks)
# ----------------------------------------------------------------------------------------------------

KITTI_P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728],
                     [0.0, 721.5377, 172.854, 0.2163791],
                     [0.0, 0.0, 1.0, 0.002745884]])   # KITTI object calib, camera 2


@dataclass
class SyntheticPnP:
    """Synthetic correspondences (see :func:`synthetic_problem`); numpy float64."""
    x_obj: np.ndarray     # [N, K, 3] object frame metres (outliers: a wrong point inside the box)
    p_norm: np.ndarray    # [N, K, 2] normalized image points (with noise)
    yaw: np.ndarray       # [N] true yaw
    t: np.ndarray         # [N, 3] true box centre, camera frame
    lhw: np.ndarray       # [N, 3] box size (l, h, w)
    b: np.ndarray         # [3] camera-2 offset
    K: np.ndarray         # [3, 3] intrinsics
    outlier: np.ndarray   # [N, K] bool


def synthetic_problem(N: int, K: int, *, seed: int = 0, noise_px: float = 0.0, outlier_frac: float = 0.0,
                      outlier_mode: str = "image", depth_range=(5.0, 60.0),
                      P2: np.ndarray = KITTI_P2) -> SyntheticPnP:
    """KITTI-like cars: yaw ~ U[-pi, pi), depth ~ U(depth_range), centre x/z ~ U[-0.6, 0.6], centre
    y ~ 1.65 - h/2 + N(0, 0.1) m, l ~ U[3.5, 4.8], h ~ U[1.4, 1.7], w ~ U[1.5, 1.9]. Points uniform on
    the box faces visible from camera 2 (area weighted), projected with P2 = K [I | b], plus isotropic
    Gaussian pixel noise (noise_px) in normalized units (/ f). A fraction outlier_frac of the points is
    corrupted: outlier_mode "image" moves the image point by 20-100 px in a random direction (a gross
    outlier); "nocs" replaces the 3D point by a uniform random point inside the box (a wrong NOCS, which
    is a coherent, milder error that biases any robust M-estimator towards the box centre)."""
    from .geometry import split_p2, yaw_to_rotation

    rng = np.random.default_rng(seed)
    Kmat, b = split_p2(P2)
    yaw = rng.uniform(-np.pi, np.pi, N)
    z = rng.uniform(*depth_range, N)
    lhw = np.stack([rng.uniform(3.5, 4.8, N), rng.uniform(1.4, 1.7, N), rng.uniform(1.5, 1.9, N)], -1)
    t = np.stack([z * rng.uniform(-0.6, 0.6, N), 1.65 - lhw[:, 1] / 2 + rng.normal(0, 0.1, N), z], -1)
    R = yaw_to_rotation(yaw)                                            # [N, 3, 3]
    cam_obj = np.einsum("nji,nj->ni", R, -b[None] - t)                  # camera-2 centre in object frame
    half = lhw / 2
    # faces: axis a, sign sg; visible iff the camera is outside that face's plane
    x = np.zeros((N, K, 3))
    for n in range(N):
        faces, areas = [], []
        for a in range(3):
            for sg in (-1.0, 1.0):
                if sg * cam_obj[n, a] > half[n, a]:
                    o1, o2 = [i for i in range(3) if i != a]
                    faces.append((a, sg, o1, o2))
                    areas.append(4 * half[n, o1] * half[n, o2])
        areas = np.asarray(areas)
        f = rng.choice(len(faces), K, p=areas / areas.sum())
        pts = rng.uniform(-1, 1, (K, 3)) * half[n]
        for i, (a, sg, _, _) in enumerate(faces):
            pts[f == i, a] = sg * half[n, a]
        x[n] = pts
    Xc = np.einsum("nij,nkj->nki", R, x) + t[:, None] + b
    p = Xc[..., :2] / Xc[..., 2:3]
    p = p + rng.normal(0, 1, p.shape) * noise_px / Kmat[0, 0]
    outlier = rng.random((N, K)) < outlier_frac
    if outlier_mode == "nocs":
        wrong = rng.uniform(-0.5, 0.5, (N, K, 3)) * lhw[:, None]
        x = np.where(outlier[..., None], wrong, x)
    elif outlier_mode == "image":
        ang = rng.uniform(-np.pi, np.pi, (N, K))
        rad = rng.uniform(20.0, 100.0, (N, K)) / Kmat[0, 0]
        p = np.where(outlier[..., None], p + rad[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1), p)
    else:
        raise ValueError(f"synthetic_problem: unknown outlier_mode {outlier_mode!r}")
    return SyntheticPnP(x_obj=x, p_norm=p, yaw=yaw, t=t, lhw=lhw, b=b, K=Kmat, outlier=outlier)
