"""The slow, obviously correct reference beside the fast PnP paths: scipy's ``least_squares`` per object
(:func:`solve_pnp_reference`); the tests hold both paths of :mod:`neurocs.geometry.pnp.solver` against it."""
from __future__ import annotations

import numpy as np

from neurocs.geometry import yaw_to_rotation
from neurocs.geometry.pnp.solver import DEFAULT_EPS

__all__ = ["solve_pnp_reference"]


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
            R = yaw_to_rotation(q[0])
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


