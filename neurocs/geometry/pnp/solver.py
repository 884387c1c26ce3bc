"""The PnP's API (:func:`solve_pnp_4dof`, :class:`PnPResult`, the residual and its Jacobian) and its torch
path; the problem, conventions and algorithm are in the package docstring (:mod:`neurocs.geometry.pnp`), the numba
twin in :mod:`neurocs.geometry.pnp.kernels`."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from neurocs.geometry import rotate_y_xz
from neurocs.geometry.pnp.kernels import HAVE_NUMBA, solve_numba

__all__ = ["PnPResult", "solve_pnp_4dof", "reprojection_residual", "jacobian_wrt_t", "DEFAULT_EPS",
           "DEFAULT_HUBER_DELTA"]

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
    xr, zr = rotate_y_xz(c, s, x0, x2)
    return xr, x1, zr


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
        backend = "numba" if (dev.type == "cpu" and HAVE_NUMBA) else "torch"
    if backend not in ("torch", "numba"):
        raise ValueError(f"solve_pnp_4dof: unknown backend {backend!r}")
    if backend == "numba" and (dev.type != "cpu" or not HAVE_NUMBA):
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
        q, cost, conv, cov = solve_numba(x, p, w, b, q_init, yaw0, idx, delta, eps, initial_damping,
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


