"""Tests of the batched 4-DoF PnP (neurocs/geometry/pnp/): hand-computed cases, round trips, outliers, the
scipy reference, masks, covariance, float32, numba vs torch, CUDA."""
import math

import numpy as np
import pytest
import torch

from neurocs.geometry import pnp
from neurocs.geometry.pnp import kernels, solver
from neurocs.geometry.pnp import reprojection_residual, jacobian_wrt_t, solve_pnp_4dof, solve_pnp_reference
from pnp_fixtures import synthetic_problem

BACKENDS = ["torch", "numba"]


def _tensors(pr, dtype=torch.float64):
    x = torch.as_tensor(pr.x_obj, dtype=dtype)
    p = torch.as_tensor(pr.p_norm, dtype=dtype)
    w = torch.ones(x.shape[:2], dtype=dtype)
    b = torch.as_tensor(pr.b, dtype=dtype)
    return x, p, w, b


def _errors(res, yaw, t):
    dyaw = np.abs((res.yaw.double().cpu().numpy() - yaw + np.pi) % (2 * np.pi) - np.pi)
    dt = np.linalg.norm(res.t.double().cpu().numpy() - t, axis=-1)
    return dyaw, dt


# ------------------------------------------------------------------ hand-computed and Jacobians

def test_residual_and_jacobian_hand_computed():
    # x = [1, 0, 0], yaw = 0 (R = I), t = [0, 0, 10], b = [0.06, 0, 0]:
    #   X = [1.06, 0, 10] -> u = 0.106, v = 0;  p = [0.05, 0.02] -> residual [0.056, -0.02]
    #   du/dtx = 1/Z = 0.1, du/dtz = -X/Z^2 = -0.0106, dv/dty = 0.1, dv/dtz = -Y/Z^2 = 0
    # second object: yaw = pi/2 -> R x = [0, 0, -1]; t = [0, 1, 5], b = 0: X = [0, 1, 4]
    #   -> u = 0, v = 0.25; p = [0, 0] -> residual [0, 0.25]; du/dtz = 0, dv/dtz = -1/16 = -0.0625
    x = torch.tensor([[[1.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]]], dtype=torch.float64)
    yaw = torch.tensor([0.0, math.pi / 2], dtype=torch.float64)
    t = torch.tensor([[0.0, 0.0, 10.0], [0.0, 1.0, 5.0]], dtype=torch.float64)
    b = torch.tensor([[0.06, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    p = torch.tensor([[[0.05, 0.02]], [[0.0, 0.0]]], dtype=torch.float64)
    r = reprojection_residual(x, yaw, t, b, p)
    torch.testing.assert_close(r, torch.tensor([[[0.056, -0.02]], [[0.0, 0.25]]], dtype=torch.float64),
                               rtol=0, atol=1e-12)
    J = jacobian_wrt_t(x, yaw, t, b)
    expected = torch.tensor([[[[0.1, 0.0, -0.0106], [0.0, 0.1, 0.0]]],
                             [[[0.25, 0.0, 0.0], [0.0, 0.25, -0.0625]]]], dtype=torch.float64)
    torch.testing.assert_close(J, expected, rtol=0, atol=1e-12)


def test_jacobian_wrt_t_matches_autograd():
    pr = synthetic_problem(3, 20, seed=3)
    x, p, _, b = _tensors(pr)
    yaw = torch.as_tensor(pr.yaw) + 0.1
    t = torch.as_tensor(pr.t) + 0.3
    J = jacobian_wrt_t(x, yaw, t, b)
    for n in range(3):
        Jn = torch.autograd.functional.jacobian(
            lambda tt: reprojection_residual(x[n:n + 1], yaw[n:n + 1], tt[None], b, p[n:n + 1])[0], t[n])
        torch.testing.assert_close(J[n], Jn, rtol=1e-10, atol=1e-12)
    assert (J[..., 0, 1] == 0).all() and (J[..., 1, 0] == 0).all()


@pytest.mark.parametrize("delta", [1e3, 0.03])   # all points quadratic / most points in the linear part
def test_normal_equations_match_autograd(delta):
    """g = J^T W r is the exact gradient of the Huber cost; H = sum_i om_i J_i^T J_i with J from autograd."""
    pr = synthetic_problem(2, 30, seed=4, noise_px=3.0, outlier_frac=0.3)
    x, p, _, b = _tensors(pr)
    w = torch.rand(2, 30, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) + 0.5
    q = torch.cat([torch.as_tensor(pr.yaw)[:, None] + 0.05, torch.as_tensor(pr.t) + 0.2], -1)
    cost, H, g = solver._evaluate(x, p, w, b.expand(2, 3), q, delta, pnp.DEFAULT_EPS)
    for n in range(2):
        def huber_cost(qq):
            return solver._evaluate(x[n], p[n], w[n], b, qq, delta, pnp.DEFAULT_EPS, normal=False)

        def wres(qq):
            return w[n] * reprojection_residual(x[n:n + 1], qq[0:1], qq[None, 1:], b, p[n:n + 1])[0]
        grad = torch.autograd.functional.jacobian(huber_cost, q[n])
        torch.testing.assert_close(g[n], grad, rtol=1e-9, atol=1e-12)
        Jr = torch.autograd.functional.jacobian(wres, q[n])                       # [K, 2, 4]
        e = wres(q[n]).norm(dim=-1)
        om = torch.clamp(delta / e, max=1.0)
        H_ref = torch.einsum("k,kri,krj->ij", om, Jr, Jr)
        torch.testing.assert_close(H[n], H_ref, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(cost[n], huber_cost(q[n]))
    if delta < 1:
        assert (e > delta).any() and (e < delta).any()   # both Huber branches were exercised


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed")
def test_numba_eval_matches_torch_eval():
    pr = synthetic_problem(4, 100, seed=5, noise_px=2.0, outlier_frac=0.3)
    x, p, _, b = _tensors(pr)
    w = torch.rand(4, 100, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    q = torch.cat([torch.as_tensor(pr.yaw)[:, None] - 0.2, torch.as_tensor(pr.t) * 1.1], -1)
    cost, H, g = solver._evaluate(x, p, w, b.expand(4, 3), q, 0.01, 1e-3)
    for n in range(4):
        Hg = np.empty(14)
        xn, pn, wn = x[n].numpy(), p[n].numpy(), w[n].numpy()
        c = kernels._nb_eval(*[np.ascontiguousarray(a) for a in (xn[:, 0], xn[:, 1], xn[:, 2], pn[:, 0], pn[:, 1],
                                                               wn[:, 0], wn[:, 1])], 100,
                         float(q[n, 0]), float(q[n, 1] + b[0]), float(q[n, 2] + b[1]), float(q[n, 3] + b[2]),
                         0.01, 1e-3, Hg)
        iu = np.triu_indices(4)
        np.testing.assert_allclose(c, cost[n].item(), rtol=1e-12)
        np.testing.assert_allclose(Hg[:10], H[n].numpy()[iu], rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(Hg[10:], g[n].numpy(), rtol=1e-10, atol=1e-16)


# ------------------------------------------------------------------ round trips

@pytest.mark.parametrize("backend", BACKENDS)
def test_round_trip_noise_free_robust_init(backend):
    """All yaws, 5-60 m, KITTI K and car sizes, visible faces: exact recovery from the random start."""
    N, K = (200, 256) if backend == "numba" else (64, 128)
    pr = synthetic_problem(N, K, seed=10)
    x, p, w, b = _tensors(pr)
    res = solve_pnp_4dof(x, p, w, b, generator=torch.Generator().manual_seed(0), backend=backend)
    dyaw, dt = _errors(res, pr.yaw, pr.t)
    print(f"[{backend}] noise-free round trip N={N}: max yaw err {dyaw.max():.2e} rad, max centre err "
          f"{dt.max():.2e} m, converged {res.converged.float().mean():.3f}")
    assert dyaw.max() < 1e-4, f"max yaw error {dyaw.max()} at object {dyaw.argmax()}"
    assert dt.max() < 1e-3, f"max centre error {dt.max()} m at object {dt.argmax()}"
    assert res.converged.all(), f"not converged: {torch.nonzero(~res.converged)[:, 0].tolist()}"
    assert (res.cost < 1e-12).all()


def test_outliers_30_percent_1000_cases():
    """30 % gross outliers (image points moved by 20-100 px in random directions), 1 px noise, Huber
    delta 0.01 (~7 px), all 1,000 cases in one call. The search is "right" when it ends in the minimum
    that LM reaches from the true pose (|yaw diff| < 0.01 rad and centre diff < 0.2 % of the depth), or
    in one at least as cheap. Required: >= 99 %. The estimator's own error against the truth (Huber's bias
    from the outliers) is reported and bounded by the medians."""
    N, K = 1000, 256
    pr = synthetic_problem(N, K, seed=11, noise_px=1.0, outlier_frac=0.3)
    x, p, w, b = _tensors(pr)
    res = solve_pnp_4dof(x, p, w, b, generator=torch.Generator().manual_seed(1))
    best = solve_pnp_4dof(x, p, w, b, init_yaw=torch.as_tensor(pr.yaw), init_t=torch.as_tensor(pr.t))
    dyaw_b, dt_b = _errors(res, best.yaw.numpy(), best.t.numpy())
    right = ((dyaw_b < 0.01) & (dt_b < 0.002 * pr.t[:, 2])) | (res.cost <= best.cost * (1 + 1e-9)).numpy()
    dyaw, dt = _errors(res, pr.yaw, pr.t)
    print(f"30% outliers, N={N}, K={K}: right minimum {right.mean() * 100:.1f} %, vs truth: median yaw err "
          f"{np.median(dyaw):.4f} rad, median centre err {np.median(dt):.3f} m "
          f"({np.median(dt / pr.t[:, 2]) * 100:.2f} % of depth), yaw err > 0.1 rad: {(dyaw > 0.1).mean() * 100:.1f} %, "
          f"converged {res.converged.float().mean():.3f}")
    assert right.mean() >= 0.99, f"only {right.mean():.3f} right; wrong objects {np.nonzero(~right)[0][:20]}"
    assert np.median(dyaw) < 0.02 and np.median(dt / pr.t[:, 2]) < 0.01   # measured: ~0.007 rad, ~0.65 %
    # plain LM from a start far from the truth is not enough (this is why the initialization exists)
    far = solve_pnp_4dof(x, p, w, b, init_yaw=torch.as_tensor(pr.yaw) + 2.0)
    dyaw_f, _ = _errors(far, best.yaw.numpy(), best.t.numpy())
    print(f"  plain LM from yaw + 2 rad: right minimum {(dyaw_f < 0.01).mean() * 100:.1f} %")
    assert (dyaw_f < 0.01).mean() < 0.9


@pytest.mark.parametrize("backend", BACKENDS)
def test_agrees_with_scipy_reference(backend):
    N, K = 6, 60
    pr = synthetic_problem(N, K, seed=12, noise_px=2.0, outlier_frac=0.2)
    x, p, _, b = _tensors(pr)
    w = torch.rand(N, K, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) + 0.5
    iy = torch.as_tensor(pr.yaw) + 0.05
    it = torch.as_tensor(pr.t) * 1.02
    res = solve_pnp_4dof(x, p, w, b, init_yaw=iy, init_t=it, num_iter=50, backend=backend)
    yaw_ref, t_ref = solve_pnp_reference(x.numpy(), p.numpy(), w.numpy(), b.numpy(), pnp.DEFAULT_HUBER_DELTA,
                                         iy.numpy(), it.numpy())
    dyaw, dt = _errors(res, yaw_ref, t_ref)
    print(f"[{backend}] vs scipy: max yaw diff {dyaw.max():.1e}, max centre diff {dt.max():.1e} m")
    assert dyaw.max() < 1e-6 and dt.max() < 1e-5, (dyaw, dt)
    assert res.converged.all()


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed")
def test_numba_and_torch_paths_agree_robust():
    N, K = 64, 200
    pr = synthetic_problem(N, K, seed=13, noise_px=1.0, outlier_frac=0.2)
    x, p, w, b = _tensors(pr)
    rt = solve_pnp_4dof(x, p, w, b, generator=torch.Generator().manual_seed(5), backend="torch")
    rn = solve_pnp_4dof(x, p, w, b, generator=torch.Generator().manual_seed(5), backend="numba")
    dyaw, dt = _errors(rn, rt.yaw.numpy(), rt.t.numpy())
    assert dyaw.max() < 1e-6 and dt.max() < 1e-5, f"max diff yaw {dyaw.max()} t {dt.max()} at {dt.argmax()}"
    torch.testing.assert_close(rn.cost, rt.cost, rtol=1e-6, atol=1e-12)
    assert (rn.converged == rt.converged).all()
    torch.testing.assert_close(rn.covariance, rt.covariance, rtol=1e-4, atol=1e-9)


# ------------------------------------------------------------------ edge cases

@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_batch(backend):
    x = torch.zeros(0, 10, 3, dtype=torch.float64)
    res = solve_pnp_4dof(x, torch.zeros(0, 10, 2, dtype=torch.float64), torch.zeros(0, 10), torch.zeros(3),
                         backend=backend)
    assert res.yaw.shape == (0,) and res.t.shape == (0, 3) and res.cost.shape == (0,)
    assert res.converged.shape == (0,) and res.covariance.shape == (0, 4, 4)


@pytest.mark.parametrize("backend", BACKENDS)
def test_points_behind_camera_stay_finite(backend):
    pr = synthetic_problem(8, 64, seed=14)
    x, p, w, b = _tensors(pr)
    # start right at the camera: many points at or behind it (Z <= eps) in the first evaluations
    res = solve_pnp_4dof(x, p, w, b, init_yaw=torch.as_tensor(pr.yaw), init_t=torch.zeros(8, 3), backend=backend)
    for f in (res.yaw, res.t, res.cost):
        assert torch.isfinite(f).all()
    # also the raw pieces at a pose with points behind the camera
    q = torch.cat([torch.as_tensor(pr.yaw)[:, None], torch.tensor([[0.0, 0.0, 0.5]]).double().expand(8, 3)], -1)
    Xr, _, Zr = solver._rotate_y(x, q[:, 0])
    assert ((Zr + 0.5) <= 0).any()
    cost, H, g = solver._evaluate(x, p, w[..., None].expand(8, 64, 2), b.expand(8, 3), q, 0.01, pnp.DEFAULT_EPS)
    assert torch.isfinite(cost).all() and torch.isfinite(H).all() and torch.isfinite(g).all()
    assert torch.isfinite(reprojection_residual(x, q[:, 0], q[:, 1:], b, p)).all()
    assert torch.isfinite(jacobian_wrt_t(x, q[:, 0], q[:, 1:], b)).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_mask_padding_equivalence(backend):
    N, K, Kpad = 12, 50, 80
    pr = synthetic_problem(N, K, seed=15, noise_px=1.0, outlier_frac=0.2)
    x, p, w, b = _tensors(pr)
    ref = solve_pnp_4dof(x, p, w, b, generator=torch.Generator().manual_seed(3), backend=backend)
    # padding at the end with garbage (NaN and huge values): the same random draws (the weight CDF is
    # unchanged); the sums run over more (zero) terms in another (SIMD) order, hence not bit-for-bit
    xp = torch.cat([x, torch.full((N, Kpad - K, 3), float("nan"), dtype=x.dtype)], 1)
    pp = torch.cat([p, torch.full((N, Kpad - K, 2), 1e6, dtype=x.dtype)], 1)
    wp = torch.cat([w, torch.ones(N, Kpad - K, dtype=x.dtype)], 1)
    mask = torch.arange(Kpad)[None].expand(N, Kpad) < K
    pad = solve_pnp_4dof(xp, pp, wp, b, mask, generator=torch.Generator().manual_seed(3), backend=backend)
    torch.testing.assert_close(pad.yaw, ref.yaw, rtol=0, atol=1e-7)
    torch.testing.assert_close(pad.t, ref.t, rtol=0, atol=1e-6)
    torch.testing.assert_close(pad.cost, ref.cost, rtol=1e-9, atol=1e-14)
    # interleaved zero-weight padding with plain LM from a given start: same solution
    perm = torch.randperm(Kpad, generator=torch.Generator().manual_seed(0))
    xi = torch.zeros(N, Kpad, 3, dtype=x.dtype)
    pi_ = torch.zeros(N, Kpad, 2, dtype=x.dtype)
    wi = torch.zeros(N, Kpad, dtype=x.dtype)
    sel = perm[:K]
    xi[:, sel], pi_[:, sel], wi[:, sel] = x, p, w
    xi[:, perm[K:]] = 5.0                      # zero weight: must not matter
    kw = dict(init_yaw=ref.yaw, init_t=ref.t + 0.1, backend=backend)
    a = solve_pnp_4dof(x, p, w, b, **kw)
    c = solve_pnp_4dof(xi, pi_, wi, b, **kw)
    # (another summation order: the stopping test, ||dq|| < 1e-7 (1 + ||t||), may fire one step apart)
    torch.testing.assert_close(c.yaw, a.yaw, rtol=0, atol=1e-7)
    torch.testing.assert_close(c.t, a.t, rtol=0, atol=1e-6)


def test_too_few_points_not_converged():
    pr = synthetic_problem(3, 20, seed=16)
    x, p, w, b = _tensors(pr)
    w[1] = 0.0           # no real point at all
    w[2, 1:] = 0.0       # one point
    for backend in BACKENDS:
        res = solve_pnp_4dof(x, p, w, b, generator=torch.Generator().manual_seed(0), backend=backend)
        assert res.converged.tolist() == [True, False, False]
        assert torch.isfinite(res.yaw).all() and torch.isfinite(res.t).all()


def test_covariance_matches_numeric_hessian():
    """Noise-free: at the solution r = 0, all points quadratic, so the cost Hessian is exactly J^T J."""
    pr = synthetic_problem(4, 100, seed=17)
    x, p, _, b = _tensors(pr)
    w = torch.full((4, 100), 50.0, dtype=torch.float64)   # keep every residual in the quadratic region
    res = solve_pnp_4dof(x, p, w, b, generator=torch.Generator().manual_seed(0))
    q0 = torch.cat([res.yaw[:, None], res.t], -1)
    h = 1e-4
    for n in range(4):
        def f(qq):
            return solver._evaluate(x[n], p[n], w[n, :, None].expand(100, 2), b, qq, pnp.DEFAULT_HUBER_DELTA,
                                 pnp.DEFAULT_EPS, normal=False).item()
        Hn = np.zeros((4, 4))
        for i in range(4):
            for j in range(4):
                ei = torch.zeros(4, dtype=torch.float64); ei[i] = h
                ej = torch.zeros(4, dtype=torch.float64); ej[j] = h
                Hn[i, j] = (f(q0[n] + ei + ej) - f(q0[n] + ei - ej) - f(q0[n] - ei + ej) + f(q0[n] - ei - ej)) / (4 * h * h)
        np.testing.assert_allclose(res.covariance[n].numpy(), np.linalg.inv(Hn), rtol=1e-4,
                                   atol=1e-6 * np.abs(np.linalg.inv(Hn)).max())


@pytest.mark.parametrize("backend", BACKENDS)
def test_float32_cpu(backend):
    pr = synthetic_problem(32, 128, seed=18, noise_px=0.5)
    x, p, w, b = _tensors(pr, torch.float32)
    res = solve_pnp_4dof(x, p, w, b, generator=torch.Generator().manual_seed(0), backend=backend)
    assert res.yaw.dtype == torch.float32 and res.t.dtype == torch.float32 and res.covariance.dtype == torch.float32
    dyaw, dt = _errors(res, pr.yaw, pr.t)
    print(f"[{backend}] float32, 0.5 px: max yaw err {dyaw.max():.1e}, max centre err {dt.max():.3f} m")
    assert dyaw.max() < 0.02 and (dt / pr.t[:, 2]).max() < 0.01
    assert res.converged.float().mean() > 0.9


def test_determinism_and_bad_inputs():
    pr = synthetic_problem(5, 40, seed=19, noise_px=1.0, outlier_frac=0.2)
    x, p, w, b = _tensors(pr)
    r1 = solve_pnp_4dof(x, p, w, b, generator=torch.Generator().manual_seed(7))
    r2 = solve_pnp_4dof(x, p, w, b, generator=torch.Generator().manual_seed(7))
    assert torch.equal(r1.yaw, r2.yaw) and torch.equal(r1.t, r2.t)
    with pytest.raises(ValueError, match="p_norm"):
        solve_pnp_4dof(x, p[:, :-1], w, b)
    with pytest.raises(ValueError, match="objects \\[2\\]"):
        xb = x.clone(); xb[2, 3, 0] = float("nan")
        solve_pnp_4dof(xb, p, w, b)
    with pytest.raises(ValueError, match="init_t"):
        solve_pnp_4dof(x, p, w, b, init_t=torch.zeros(5, 3, dtype=torch.float64))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    pr = synthetic_problem(64, 256, seed=20, noise_px=1.0, outlier_frac=0.2)
    x, p, w, b = _tensors(pr)
    cpu = solve_pnp_4dof(x, p, w, b, generator=torch.Generator().manual_seed(0), backend="torch")
    dev = torch.device("cuda")
    gpu = solve_pnp_4dof(x.to(dev), p.to(dev), w.to(dev), b.to(dev), generator=torch.Generator().manual_seed(0))
    assert gpu.yaw.device.type == "cuda"
    torch.testing.assert_close(gpu.yaw.cpu(), cpu.yaw, rtol=0, atol=1e-6)
    torch.testing.assert_close(gpu.t.cpu(), cpu.t, rtol=0, atol=1e-5)
    g32 = solve_pnp_4dof(x.float().to(dev), p.float().to(dev), w.float().to(dev), b.float().to(dev),
                         generator=torch.Generator().manual_seed(0))
    dyaw, dt = _errors(g32, pr.yaw, pr.t)
    assert np.median(dyaw) < 0.02 and np.median(dt / pr.t[:, 2]) < 0.01   # measured: ~0.007 rad, ~0.65 %
