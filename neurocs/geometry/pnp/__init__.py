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

Two implementations of exactly this algorithm, each in its own file:

* torch (``solver.py``, beside the API: any device, float32 or float64; the CUDA path): batched,
  branch-free, masks per object.
* numba (``kernels.py``: CPU, float64 inside whatever the input dtype): one fused kernel per object,
  parallel over objects; the all-point proposal cost is evaluated in chunks and abandoned as soon as its
  partial sum exceeds the best full cost so far (the sum is non-negative, so the arg-min is unchanged).

``backend="auto"`` takes numba for CPU tensors and torch otherwise. Both draw the same random proposals
from the given ``torch.Generator`` and are tested against each other and against the slow scipy
reference :func:`solve_pnp_reference` (``reference.py``). Synthetic KITTI-like problems for tests and
benchmarks are test fixtures (``tests/pnp_fixtures.py``).

Default ``huber_delta = 0.01`` (normalized units): with unit weights that is ~7 px at KITTI's focal
length (~721 px), i.e. a few times the expected NOCS noise; with weights ~1/sigma the residual is in
units of sigma and a larger delta (e.g. 1-3) is appropriate — pass it explicitly.
"""
from __future__ import annotations

from neurocs.geometry.pnp.reference import solve_pnp_reference
from neurocs.geometry.pnp.solver import (DEFAULT_EPS, DEFAULT_HUBER_DELTA, PnPResult, jacobian_wrt_t, reprojection_residual,
                                solve_pnp_4dof)

__all__ = ["PnPResult", "solve_pnp_4dof", "reprojection_residual", "jacobian_wrt_t", "solve_pnp_reference",
           "DEFAULT_EPS", "DEFAULT_HUBER_DELTA"]
