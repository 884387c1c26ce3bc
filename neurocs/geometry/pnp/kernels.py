"""The numba twin of the torch path (:mod:`neurocs.geometry.pnp.solver`): the same algorithm on the CPU, one fused
kernel per object, parallel over objects, float64 inside (the package docstring, :mod:`neurocs.geometry.pnp`)."""
from __future__ import annotations

import math

import numpy as np
import torch

from neurocs.geometry import rotate_y_xz

try:  # numba is a declared dependency; the torch path works without it.
    import numba as nb
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    nb = None
    HAVE_NUMBA = False

__all__ = ["HAVE_NUMBA", "solve_numba"]

# Reassociation lets LLVM vectorize the per-point sums (AVX-512: 8 float64 lanes); no nnan/ninf, so
# non-finite values keep their IEEE meaning and the finiteness checks stay valid.
_NB_FASTMATH = {"reassoc", "contract"}
_COST_CHUNK = 64

if HAVE_NUMBA:
    # R_y of neurocs.geometry, inlined into each kernel (numba IR): the one definition of the rotation. The
    # kernels' on-disk cache does not see edits of geometry.py: clear __pycache__ after changing it.
    _rot_y = nb.njit(inline="always")(rotate_y_xz)

    @nb.njit(cache=True, fastmath=_NB_FASTMATH, error_model="numpy")
    def _nb_eval(x0, x1, x2, p0, p1, w0, w1, n, yaw, tx, ty, tz, delta, eps, Hg):
        """cost at (yaw, t+b) over points 0..n-1; Hg[0:10] = upper H (00,01,02,03,11,12,13,22,23,33), Hg[10:14] = g."""
        c = math.cos(yaw)
        s = math.sin(yaw)
        cost = 0.0
        h00 = 0.0; h01 = 0.0; h02 = 0.0; h03 = 0.0; h11 = 0.0; h13 = 0.0; h22 = 0.0; h23 = 0.0; h33 = 0.0
        g0 = 0.0; g1 = 0.0; g2 = 0.0; g3 = 0.0
        for k in range(n):
            Xr, Zr = _rot_y(c, s, x0[k], x2[k])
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
                Xr, Zr = _rot_y(c, s, x0[k], x2[k])
                X = Xr + tx
                Y = x1[k] + ty
                iz = 1.0 / max(Zr + tz, eps)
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
            Xr, Zr = _rot_y(c, s, x0[k], x2[k])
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


def solve_numba(x, p, w, b, q_init, yaw0, idx, delta, eps, lam0, proposal_iter, num_iter, tol):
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


