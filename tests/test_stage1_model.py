"""Tests of the stage-1 model, renderer and losses (tiny sizes; the whole file runs in seconds)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from neurocs import geometry
from stage1_shape import losses
from stage1_shape.model import (Latents, ShapeModel, extract_mesh, marching_tetrahedra, save_mesh_ply,
                                trilinear_interp, trunc_exp)
from stage1_shape.render import (composite, crop_pixel_uv, ray_cube_intersection, rays_for_crop,
                                 render_instances, render_rays_reference, sample_along_rays)

# A KITTI P2 (training frame 000000).
P2 = np.array([[7.215377e02, 0.0, 6.095593e02, 4.485728e01],
               [0.0, 7.215377e02, 1.728540e02, 2.163791e-01],
               [0.0, 0.0, 1.0, 2.745884e-03]])


def _maxdiff(a, b):
    d = (a - b).abs()
    return f"max |diff| {d.max().item():.3g} at {np.unravel_index(d.argmax().item(), tuple(d.shape))}"


def grid_sample_reference(grid5, pts):
    """Obvious reference: F.grid_sample with align_corners=True, border padding.
    grid5 [I, N, N, N, C] in (x, y, z, c) order; pts [I, P, 3] NOCS -> [I, P, C]."""
    inp = grid5.permute(0, 4, 3, 2, 1)                       # [I, C, D=z, H=y, W=x]
    g = (2.0 * pts)[:, :, None, None, :]                     # [I, P, 1, 1, 3] (x, y, z) in [-1, 1]
    out = F.grid_sample(inp, g, mode="bilinear", padding_mode="border", align_corners=True)
    return out[:, :, :, 0, 0].permute(0, 2, 1)


def _small_model(B=3, deform="form", seed=0, **kw):
    torch.manual_seed(seed)
    kw.setdefault("levels", (4, 6))
    kw.setdefault("feat_dim", 2)
    kw.setdefault("hidden", 8)
    kw.setdefault("encoder_width", 8)
    kw.setdefault("grid_init_std", 0.5)
    return ShapeModel(num_bases=B, deform=deform, **kw).double()


def _random_latents(I, B, seed=1):
    g = torch.Generator().manual_seed(seed)
    r = [torch.randn(I, B, generator=g, dtype=torch.float64) for _ in range(6)]
    return Latents(*r)


# ----------------------------------------------------------------------------------------------------
# interpolation and deformation
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["gather", "grid_sample"])
def test_trilinear_matches_grid_sample(backend):
    g = torch.Generator().manual_seed(0)
    I, N, C, P = 2, 5, 3, 200
    grid = torch.randn(I, N, N, N, C, generator=g, dtype=torch.float64)
    pts = torch.rand(I, P, 3, generator=g, dtype=torch.float64) * 1.2 - 0.6     # some outside the cube
    pts[:, 0] = torch.tensor([-0.5, -0.5, -0.5], dtype=torch.float64)           # exact corners
    pts[:, 1] = torch.tensor([0.5, 0.5, 0.5], dtype=torch.float64)
    pts[:, 2] = torch.tensor([0.25, -0.25, 0.0], dtype=torch.float64)           # exact grid nodes (N = 5)
    ref = grid_sample_reference(grid, pts)
    out = trilinear_interp(grid, pts, backend=backend)
    assert torch.allclose(out, ref, atol=1e-12), _maxdiff(out, ref)
    # Convention: node (i, j, k) sits at -0.5 + (i, j, k) / (N - 1).
    assert torch.allclose(out[:, 0], grid[:, 0, 0, 0]) and torch.allclose(out[:, 1], grid[:, -1, -1, -1])
    assert torch.allclose(out[:, 2], grid[:, 3, 1, 2])
    # A shared grid (leading 1) broadcasts over instances.
    shared = trilinear_interp(grid[:1], pts, backend=backend)
    assert torch.allclose(shared, grid_sample_reference(grid[:1].expand(I, -1, -1, -1, -1), pts), atol=1e-12)


@pytest.mark.parametrize("backend", ["gather", "grid_sample"])
def test_trilinear_gradient_matches_grid_sample(backend):
    g = torch.Generator().manual_seed(3)
    grid = torch.randn(2, 4, 4, 4, 2, generator=g, dtype=torch.float64, requires_grad=True)
    pts = torch.rand(2, 50, 3, generator=g, dtype=torch.float64) - 0.5
    w = torch.randn(2, 50, 2, generator=g, dtype=torch.float64)
    (ga,) = torch.autograd.grad((trilinear_interp(grid, pts, backend=backend) * w).sum(), grid)
    (gb,) = torch.autograd.grad((grid_sample_reference(grid, pts) * w).sum(), grid)
    assert torch.allclose(ga, gb, atol=1e-12), _maxdiff(ga, gb)


@pytest.mark.parametrize("interp", ["gather", "grid_sample"])
@pytest.mark.parametrize("deform", ["form", "mix"])
def test_deformed_grid_equation(deform, interp):
    """Phi = phi_mu + (sum_i z_i phi_i) / B, written as an explicit loop over bases."""
    B, I = 3, 2
    model = _small_model(B, deform, interp=interp)
    lat = _random_latents(I, B)
    pts = torch.rand(I, 40, 3, dtype=torch.float64) - 0.5
    feats = []
    for r, mu, phi in zip(model.levels, model.shape_mu, model.shape_bases):
        grids = []
        for i in range(I):
            Phi = mu[0].clone()
            for b in range(B):
                Phi = Phi + lat.z_shape[i, b] * phi[b] / B
            grids.append(Phi.view(r, r, r, model.feat_dim))
        feats.append(grid_sample_reference(torch.stack(grids), pts))
    f_ref = torch.cat(feats, -1)
    corners = model._corners(pts)
    f = model._features(pts, lat.z_shape, model.shape_mu, model.shape_bases, None, corners)
    assert torch.allclose(f, f_ref, atol=1e-12), _maxdiff(f, f_ref)
    # deformed_grid() gives the same explicit grids (checked on the last level, built above)
    dg = model.deformed_grid(lat, "shape")
    assert torch.allclose(dg[-1], torch.stack(grids), atol=1e-12)
    assert torch.allclose(trilinear_interp(dg[-1], pts), feats[-1], atol=1e-12)


@pytest.mark.parametrize("interp", ["gather", "grid_sample"])
def test_form_and_mix_agree_with_gradients(interp):
    B, I = 4, 3
    m_form = _small_model(B, "form", seed=5, interp=interp)
    m_mix = _small_model(B, "mix", seed=5, interp="gather")
    m_mix.load_state_dict(m_form.state_dict())
    lat = _random_latents(I, B, seed=2)
    pts = torch.rand(I, 30, 3, dtype=torch.float64) - 0.5
    upd = torch.tensor([True, False, True])
    outs = []
    for m in (m_form, m_mix):
        m.zero_grad()
        s, c = m.query(pts, lat, upd)
        (s.sum() + c.sum()).backward()
        outs.append((s, c, [p.grad.clone() for p in m.parameters() if p.grad is not None]))
    assert torch.allclose(outs[0][0], outs[1][0], atol=1e-11), _maxdiff(outs[0][0], outs[1][0])
    assert torch.allclose(outs[0][1], outs[1][1], atol=1e-11)
    assert len(outs[0][2]) == len(outs[1][2])
    for a, b in zip(outs[0][2], outs[1][2]):
        assert torch.allclose(a, b, atol=1e-10), _maxdiff(a, b)


def test_update_flag_does_not_change_forward():
    model = _small_model(3, "form")
    lat = _random_latents(2, 3)
    pts = torch.rand(2, 20, 3, dtype=torch.float64) - 0.5
    a = model.query(pts, lat, None)
    b = model.query(pts, lat, torch.tensor([False, True]))
    assert torch.equal(a[0], b[0]) or torch.allclose(a[0], b[0], atol=1e-14)
    assert torch.allclose(a[1], b[1], atol=1e-14)


def test_zero_bases_and_canonical():
    model = _small_model(0, "form")
    pts = torch.rand(2, 25, 3, dtype=torch.float64) - 0.5
    lat = Latents.canonical(2, 0, dtype=torch.float64)
    s, c = model.query(pts, lat)
    s0, c0 = model.query(pts, None)
    assert s.shape == (2, 25) and c.shape == (2, 25, 3)
    assert torch.equal(s, s0) and torch.equal(c, c0)
    f_ref = torch.cat([grid_sample_reference(mu.view(1, r, r, r, 2).expand(2, -1, -1, -1, -1), pts)
                       for r, mu in zip(model.levels, model.shape_mu)], -1)
    assert torch.allclose(model.density(pts, None), model._sigma(f_ref), atol=1e-12)
    # The encoder still works with B = 0.
    l2 = model.encode(torch.rand(2, 4, 32, 32, dtype=torch.float64), sample=True)
    assert l2.z_shape.shape == (2, 0)
    assert model.basis_parameters()[0].shape[0] == 0
    # With B > 0, z = 0 reproduces the canonical model.
    m3 = _small_model(3)
    assert torch.allclose(m3.query(pts, Latents.canonical(2, 3, dtype=torch.float64))[0], m3.query(pts, None)[0])


def test_deform_grid_mask_equals_detach():
    """The one-GEMM masked deformation has the gradients of the two-GEMM phi.detach() formulation."""
    from stage1_shape.model import deform_grid
    g = torch.Generator().manual_seed(9)
    mu = torch.randn(1, 10, generator=g, dtype=torch.float64, requires_grad=True)
    z = torch.randn(3, 4, generator=g, dtype=torch.float64, requires_grad=True)
    phi = torch.randn(4, 10, generator=g, dtype=torch.float64, requires_grad=True)
    upd = torch.tensor([True, False, True])
    w = torch.randn(3, 10, generator=g, dtype=torch.float64)
    ga = torch.autograd.grad((deform_grid(mu, z, phi, upd) * w).sum(), (mu, z, phi))
    m = upd[:, None].double()
    ref = mu + (z * m) @ phi + (z * (1 - m)) @ phi.detach()
    gb = torch.autograd.grad((ref * w).sum(), (mu, z, phi))
    for a, b in zip(ga, gb):
        assert torch.allclose(a, b, atol=1e-12), _maxdiff(a, b)
    assert torch.count_nonzero(ga[2]) > 0
    none = torch.autograd.grad((deform_grid(mu, z, phi, torch.zeros(3, dtype=torch.bool)) * w).sum(),
                               (mu, z, phi), allow_unused=True)
    assert none[2] is None and none[1] is not None


def test_trunc_exp():
    x = torch.tensor([0.0, 1.0, 20.0], requires_grad=True)
    y = trunc_exp(x)
    y.sum().backward()
    assert torch.allclose(y, torch.tensor([1.0, math.e, math.exp(15.0)]))
    assert torch.allclose(x.grad, torch.tensor([1.0, math.e, math.exp(15.0)]))


# ----------------------------------------------------------------------------------------------------
# gradients: encoder and basis freezing
# ----------------------------------------------------------------------------------------------------
def _render_loss(model, lat, upd, seed=0):
    g = torch.Generator().manual_seed(seed)
    I = lat.num_instances
    o = torch.tensor([0.0, 0.0, -2.0], dtype=torch.float64).expand(I, 16, 3)
    d = torch.cat([torch.rand(I, 16, 2, generator=g, dtype=torch.float64) * 0.4 - 0.2,
                   torch.ones(I, 16, 1, dtype=torch.float64)], -1)
    out = render_instances(model, lat, o, d, n_samples=8, stratified=True, generator=g, update_bases=upd)
    return (out.occupancy - 0.7).pow(2).sum() + out.rgb.sum() + out.nocs.pow(2).sum()


def test_gradients_reach_encoder_through_reparameterization():
    model = _small_model(3)
    crops = torch.rand(2, 4, 32, 32, dtype=torch.float64)
    lat = model.encode(crops, sample=True, generator=torch.Generator().manual_seed(7))
    # Same generator seed -> same eps -> same z; z = mu + exp(logvar / 2) * eps.
    lat2 = model.encode(crops, sample=True, generator=torch.Generator().manual_seed(7))
    assert torch.equal(lat.z_shape, lat2.z_shape)
    eps = (lat.z_shape - lat.mu_shape) / torch.exp(0.5 * lat.logvar_shape)
    assert eps.abs().max() > 0.0 and not torch.equal(lat.z_shape, lat.mu_shape)
    lat_mean = model.encode(crops, sample=False)
    assert torch.equal(lat_mean.z_shape, lat_mean.mu_shape)
    loss = _render_loss(model, lat, None) + losses.kl_loss(lat.mu_shape, lat.logvar_shape)
    loss.backward()
    for name, p in model.encoder.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient on encoder.{name}"


@pytest.mark.parametrize("deform", ["form", "mix"])
def test_bases_frozen_for_low_quality(deform):
    model = _small_model(3, deform)
    assert model.interp == "grid_sample"
    lat = _random_latents(2, 3)
    zs = lat.z_shape.clone().requires_grad_(True)
    lat = Latents(zs, lat.z_color.clone().requires_grad_(True), *[getattr(lat, k) for k in
                  ("mu_shape", "logvar_shape", "mu_color", "logvar_color")])
    _render_loss(model, lat, torch.tensor([False, False])).backward()
    for p in model.basis_parameters():
        assert p.grad is None or torch.count_nonzero(p.grad) == 0
    for p in model.shared_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0
    assert zs.grad.abs().sum() > 0 and lat.z_color.grad.abs().sum() > 0   # coefficients still learn

    # Mixed batch: the bases get exactly the gradient of the high-quality instance alone.
    model.zero_grad()
    _render_loss(model, lat, torch.tensor([True, False])).backward()
    g_mixed = [p.grad.clone() for p in model.basis_parameters()]
    assert all(g.abs().sum() > 0 for g in g_mixed)
    # Per-instance losses are independent and add up: grad([T, T]) = g0 + g1, grad([F, T]) = g1.
    lat_only1 = lat.detach()
    out_sep = []
    for upd in (torch.tensor([True, True]), torch.tensor([False, True])):
        model.zero_grad()
        _render_loss(model, lat_only1, upd).backward()
        out_sep.append([p.grad.clone() for p in model.basis_parameters()])
    for gm, ga, g1 in zip(g_mixed, *out_sep):
        assert torch.allclose(gm, ga - g1, atol=1e-10), _maxdiff(gm, ga - g1)


# ----------------------------------------------------------------------------------------------------
# volume rendering
# ----------------------------------------------------------------------------------------------------
def test_composite_hand_case():
    # sigma = [1, 2, 0.5] /m, delta = 0.5 m -> sigma*delta = [0.5, 1.0, 0.25]
    # alpha = 1 - exp(-sd) = [0.393469, 0.632121, 0.221199]
    # T = exp(-[0, 0.5, 1.5]) = [1, 0.606531, 0.223130]
    # w = T * alpha = [0.393469, 0.383400, 0.049356]; m = 1 - exp(-1.75) = 0.826226
    # colours red/green/blue -> rgb = w (+ 0.173774 white background)
    # x = (-0.25, 0, 0.25) on the NOCS x axis -> o_x = (-0.25 w0 + 0.25 w2) / m = -0.104122
    # t = [0.25, 0.75, 1.25] -> depth = sum w t = 0.447613
    sigma = torch.tensor([[1.0, 2.0, 0.5]], dtype=torch.float64)
    rgb = torch.eye(3, dtype=torch.float64)[None]
    pts = torch.zeros(1, 3, 3, dtype=torch.float64)
    pts[0, :, 0] = torch.tensor([-0.25, 0.0, 0.25])
    t = torch.tensor([[0.25, 0.75, 1.25]], dtype=torch.float64)
    delta = torch.full((1, 3), 0.5, dtype=torch.float64)
    out = composite(sigma, rgb, pts, t, delta, torch.tensor([True]),
                    background=torch.ones(3, dtype=torch.float64))
    assert torch.allclose(out.weights[0], torch.tensor([0.393469, 0.383400, 0.049356], dtype=torch.float64), atol=1e-6)
    assert abs(out.occupancy.item() - 0.826226) < 1e-6
    assert torch.allclose(out.rgb[0], torch.tensor([0.393469, 0.383400, 0.049356], dtype=torch.float64) + 0.173774, atol=1e-6)
    assert torch.allclose(out.nocs[0], torch.tensor([-0.104122, 0.0, 0.0], dtype=torch.float64), atol=1e-6)
    assert abs(out.depth.item() - 0.447613) < 1e-6
    # A missed ray renders nothing: m = 0, nocs = 0, rgb = background.
    miss = composite(sigma, rgb, pts, t, delta, torch.tensor([False]), background=torch.ones(3, dtype=torch.float64))
    assert miss.occupancy.item() == 0.0 and torch.equal(miss.nocs, torch.zeros(1, 3, dtype=torch.float64))
    assert torch.equal(miss.rgb, torch.ones(1, 3, dtype=torch.float64))


def test_sampling_bins():
    near, far = torch.tensor([1.0, 0.0]), torch.tensor([3.0, 0.0])
    t, d = sample_along_rays(near, far, 4, stratified=False)
    assert torch.allclose(t[0], torch.tensor([1.25, 1.75, 2.25, 2.75])) and torch.allclose(d[0], torch.full((4,), 0.5))
    assert torch.equal(d[1], torch.zeros(4))
    ts, _ = sample_along_rays(near, far, 4, stratified=True, generator=torch.Generator().manual_seed(0))
    edges = torch.tensor([1.0, 1.5, 2.0, 2.5, 3.0])
    assert bool(((ts[0] >= edges[:-1]) & (ts[0] < edges[1:])).all())


def test_vectorized_renderer_matches_reference():
    model = _small_model(3, "form", seed=2)
    I, R, S = 2, 6, 7
    lat = _random_latents(I, 3, seed=4)
    g = torch.Generator().manual_seed(11)
    origins = torch.tensor([0.1, -0.05, -1.5], dtype=torch.float64).repeat(I, R, 1)
    dirs = torch.randn(I, R, 3, generator=g, dtype=torch.float64) * 0.3
    dirs[..., 2] = 1.0
    dirs[0, 0] = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)     # parallel to z slab, x,y inside? -> misses (z=-1.5)
    origins[1, 1] = torch.tensor([0.1, 0.2, 0.0], dtype=torch.float64)  # starts inside the cube
    dirs[1, 2] = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)     # y = -0.05 inside, z = -1.5 outside: miss
    offsets = torch.rand(I, R, S, generator=g, dtype=torch.float64)
    bg = torch.tensor([0.2, 0.4, 0.6], dtype=torch.float64)
    out = render_instances(model, lat, origins, dirs, n_samples=S, offsets=offsets, background=bg)
    assert not out.hit[0, 0] and not out.hit[1, 2] and out.hit[1, 1] and int(out.hit.sum()) >= 6
    for i in range(I):
        li = lat.select(i)
        ref = render_rays_reference(lambda p: tuple(x[0] for x in model.query(p[None], li)),
                                    origins[i], dirs[i], S, offsets[i], bg)
        for name in ("rgb", "occupancy", "nocs", "depth", "weights", "hit"):
            a, b = getattr(out, name)[i], getattr(ref, name)
            if name == "hit":
                assert torch.equal(a, b)
                continue
            b = b.to(a.dtype)
            hit = ref.hit
            if name == "depth" or name == "weights":
                assert torch.allclose(a, b, atol=1e-10), f"{name}: {_maxdiff(a, b)}"
            else:
                assert torch.allclose(a[hit], b[hit], atol=1e-10), f"{name}: {_maxdiff(a, b)}"
    assert torch.equal(out.occupancy[0, 0], torch.zeros((), dtype=torch.float64))


def test_ray_cube_intersection_matches_numpy():
    g = np.random.default_rng(0)
    o = g.uniform(-2, 2, (500, 3))
    d = (g.uniform(-0.8, 0.8, (500, 3)) - o) * g.uniform(0.1, 3, (500, 1))   # aimed near the cube
    d[:20, 0] = 0.0                                           # parallel to a slab
    o[:10] = g.uniform(-0.4, 0.4, (10, 3))                    # starting inside
    tn, tf, hit = geometry.ray_box_intersection_obj(o, d, 0.5)
    near, far, hit_t = ray_cube_intersection(torch.from_numpy(o), torch.from_numpy(d))
    assert np.array_equal(hit, hit_t.numpy()) and 50 < hit.sum() < 450
    assert np.allclose(np.maximum(tn, 0)[hit], near.numpy()[hit]) and np.allclose(tf[hit], far.numpy()[hit])
    assert (near.numpy()[~hit] == 0).all() and (far.numpy()[~hit] == 0).all()


# ----------------------------------------------------------------------------------------------------
# rays through a known box
# ----------------------------------------------------------------------------------------------------
def test_crop_pixel_uv_convention():
    # window (10, 20)-(14, 22) in pixel-edge coordinates at native resolution = pixels 10..13, 20..21,
    # whose centres are at integer image coordinates
    uv = crop_pixel_uv((10.0, 20.0, 14.0, 22.0), (2, 4))
    assert np.allclose(uv[:4, 0], [10, 11, 12, 13]) and np.allclose(uv[:4, 1], 20)
    assert np.allclose(uv[4:, 1], 21)


def test_rays_through_known_box():
    dims = np.array([1.5, 1.6, 3.9])                           # h w l
    center = np.array([2.0, 1.0, 15.0])
    ry = 0.3
    (uc, vc), _ = geometry.project_rect_to_image(center, P2)
    win = (uc - 39.5, vc - 29.5, uc + 40.5, vc + 30.5)          # pixel (i, j) = (1, 1) of a 3x3 crop is the centre
    rays = rays_for_crop(P2, win, (3, 3), center, ry, dims)
    assert rays.origins_nocs.shape == (9, 3) and rays.dirs_nocs.shape == (9, 3) and rays.pix_uv.shape == (9, 2)
    assert np.allclose(rays.pix_uv[4], [uc, vc], atol=1e-3)
    o = torch.from_numpy(rays.origins_nocs).double()
    d = torch.from_numpy(rays.dirs_nocs).double()
    near, far, hit = ray_cube_intersection(o, d)
    assert bool(hit[4])
    # The centre ray passes through the box centre (NOCS origin): its closest approach is ~0.
    t_star = -(o[4] @ d[4]) / (d[4] @ d[4])
    assert (o[4] + t_star * d[4]).norm() < 1e-4 and near[4] < t_star < far[4]
    # t is metres: the NOCS point at t maps back to the camera-frame point at distance t from the camera,
    # which projects onto the ray's pixel.
    s = geometry.dims_hwl_to_lhw(dims)
    for r in range(9):
        for t in (5.0, float(t_star)):
            x_obj = (rays.origins_nocs[r].astype(np.float64) + t * rays.dirs_nocs[r]) * s
            x_cam = geometry.obj_to_cam(x_obj[None], center, ry)[0]
            _, b = geometry.split_p2(P2)
            assert abs(np.linalg.norm(x_cam + b) - t) < 1e-3
            uv, _ = geometry.project_rect_to_image(x_cam, P2)
            assert np.allclose(uv, rays.pix_uv[r], atol=1e-2)
    # Entry / exit points lie on the cube surface.
    for tt in (near[4], far[4]):
        p = o[4] + tt * d[4]
        assert abs(p.abs().max().item() - 0.5) < 1e-5
    # A pixel far outside the box misses.
    far_rays = rays_for_crop(P2, (uc + 300, vc - 100, uc + 310, vc - 90), (1, 1), center, ry, dims)
    _, _, hit2 = ray_cube_intersection(torch.from_numpy(far_rays.origins_nocs), torch.from_numpy(far_rays.dirs_nocs))
    assert not bool(hit2[0])


# ----------------------------------------------------------------------------------------------------
# mesh extraction
# ----------------------------------------------------------------------------------------------------
def _check_closed_sphere(verts, tris, radius, tol):
    r = np.linalg.norm(verts, axis=1)
    assert np.abs(r - radius).max() < tol, f"vertex radius off by {np.abs(r - radius).max():.4f}"
    # Closed 2-manifold of genus 0: every edge in exactly two faces, V - E + F = 2.
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), 1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts == 2).all()
    assert len(verts) - len(counts) + len(tris) == 2
    # Outward normals.
    p = verts[tris]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert ((n * p.mean(1)).sum(1) > 0).all()


def test_marching_tetrahedra_sphere(tmp_path):
    N = 24
    g = np.linspace(-0.5, 0.5, N)
    X = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1)
    vals = 0.3 - np.linalg.norm(X, axis=-1)                   # inside positive
    verts, tris = marching_tetrahedra(vals, 0.0)
    h = 1.0 / (N - 1)
    _check_closed_sphere(verts, tris, 0.3, 0.1 * h)
    import open3d as o3d
    save_mesh_ply(tmp_path / "s.ply", verts, tris)
    m = o3d.io.read_triangle_mesh(str(tmp_path / "s.ply"))
    assert len(m.vertices) == len(verts) and len(m.triangles) == len(tris)
    # Empty field -> empty mesh.
    v0, t0 = marching_tetrahedra(np.zeros((4, 4, 4)), 1.0)
    assert v0.shape == (0, 3) and t0.shape == (0, 3)


def test_extract_mesh_from_model_sphere():
    """A canonical-only model whose density grid holds exp(k (0.3 - |x|)) * thr: the mesh is that sphere,
    which also checks extract_mesh's coordinate convention end to end."""
    N, thr = 17, 10.0
    model = ShapeModel(levels=(N,), feat_dim=1, num_bases=0, hidden=4, mlp_layers=0, encoder_width=8)
    g = torch.linspace(-0.5, 0.5, N)
    X = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1)
    with torch.no_grad():
        model.shape_mu[0].copy_((math.log(thr) + 10.0 * (0.3 - X.norm(dim=-1))).reshape(1, -1))
        model.density_mlp[0].weight.fill_(1.0)
        model.density_mlp[0].bias.zero_()
    verts, tris = extract_mesh(model, None, resolution=33, threshold=thr)
    _check_closed_sphere(verts, tris, 0.3, 0.6 / (N - 1))
    lat = Latents.canonical(1, 0)
    v2, t2 = extract_mesh(model, lat, resolution=33, threshold=thr)
    assert np.allclose(v2, verts) and np.array_equal(t2, tris)


# ----------------------------------------------------------------------------------------------------
# losses
# ----------------------------------------------------------------------------------------------------
def test_losses_hand_cases():
    # occupancy: pred [0.8, 0.1, 0.5, 0.3], target [1, 0, -1, 1] -> (0.04 + 0.01 + 0.49) / 3 = 0.18
    occ = losses.occupancy_loss(torch.tensor([0.8, 0.1, 0.5, 0.3]), torch.tensor([1.0, 0.0, -1.0, 1.0]))
    assert abs(occ.item() - 0.18) < 1e-6
    assert losses.occupancy_loss(torch.tensor([0.5]), torch.tensor([-1.0])).item() == 0.0
    # rgb: fg pixel 0 error (0.1, 0.2, 0.3) -> (0.01 + 0.04 + 0.09) / 3 = 0.046667; pixel 1 is background
    p = torch.tensor([[0.1, 0.2, 0.3], [1.0, 1.0, 1.0]])
    t = torch.zeros(2, 3)
    assert abs(losses.rgb_loss(p, t, torch.tensor([True, False])).item() - 0.14 / 3) < 1e-6
    # nocs: squared Euclidean error averaged over valid pixels: (0.14 + 3) / 2 = 1.57
    nl = losses.nocs_loss(p[None], t[None], torch.tensor([[True, True]]))
    assert abs(nl.item() - 1.57) < 1e-6
    x = torch.zeros(1, 2, 3, requires_grad=True)
    z = losses.nocs_loss(x, t[None], torch.tensor([[False, False]]))
    z.backward()
    assert z.item() == 0.0 and x.grad is not None
    # KL: mu = [1, 0], logvar = [0, ln 2] -> 0.5 (1 + 1 - 1 - 0 + 0 + 2 - 1 - ln 2) = 0.653426
    kl = losses.kl_loss(torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, math.log(2.0)]]))
    assert abs(kl.item() - 0.653426) < 1e-6
    assert losses.kl_loss(torch.zeros(3, 4), torch.zeros(3, 4)).item() == 0.0
    # dense prior: sigma = [0, 20] /m, d = 0.05 -> (1 + e^-1) / 2 = 0.683940
    dp = losses.dense_prior_loss(torch.tensor([0.0, 20.0]))
    assert abs(dp.item() - 0.683940) < 1e-6
    pts = losses.random_cube_points(2, 100, torch.Generator().manual_seed(0))
    assert pts.shape == (2, 100, 3) and pts.min() >= -0.5 and pts.max() < 0.5


def test_bad_inputs_raise():
    model = _small_model(2)
    with pytest.raises(ValueError, match="crops"):
        model.encode(torch.rand(1, 3, 16, 16, dtype=torch.float64), sample=False)
    with pytest.raises(ValueError, match="latents"):
        model.query(torch.rand(2, 5, 3, dtype=torch.float64), Latents.canonical(3, 2))
    with pytest.raises(ValueError, match="deform"):
        ShapeModel(deform="bogus")
    with pytest.raises(ValueError, match="dims_hwl"):
        rays_for_crop(P2, (0, 0, 10, 10), (2, 2), np.zeros(3), 0.0, [1.0, -1.0, 2.0])


@pytest.fixture
def one_thread():
    """Tiny workloads: one intra-op thread (2 threads on a busy 2-core machine were 6x slower)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_tiny_fit_sphere_occupancy(one_thread):
    """End to end: rays + encoder + renderer + losses + Adam learn a sphere's silhouette in a few steps."""
    torch.manual_seed(0)
    model = ShapeModel(levels=(8, 16), feat_dim=2, num_bases=2, hidden=16, encoder_width=8, grid_init_std=0.1)
    g = torch.Generator().manual_seed(1)
    I, R = 2, 128
    o = torch.tensor([0.0, 0.0, -2.0]).expand(I, R, 3)
    tgt_pt = torch.rand(I, R, 3, generator=g) - 0.5
    tgt_pt[..., 2] = 0.0
    d = tgt_pt - o
    d = d / d.norm(dim=-1, keepdim=True) * 0.25                     # 4 m per NOCS unit
    # Target: 1 where the ray passes within 0.3 of the centre, else 0; a third unknown (-1, skipped).
    t_star = -(o * d).sum(-1) / (d * d).sum(-1)
    dist = (o + t_star[..., None] * d).norm(dim=-1)
    target = (dist < 0.3).float()
    target[:, ::3] = -1.0
    crops = torch.rand(I, 4, 32, 32, generator=g)
    opt = torch.optim.Adam(model.parameters(), lr=0.05)
    first = None
    for it in range(25):
        lat = model.encode(crops, sample=True, generator=g)
        out = render_instances(model, lat, o, d, n_samples=16, stratified=True, generator=g)
        loss = losses.occupancy_loss(out.occupancy, target)
        first = loss.item() if first is None else first
        total = loss + 1e-3 * losses.kl_loss(lat.mu_shape, lat.logvar_shape)
        opt.zero_grad()
        total.backward()
        opt.step()
    with torch.no_grad():
        out = render_instances(model, model.encode(crops, sample=False), o, d, n_samples=16, stratified=False)
        final = losses.occupancy_loss(out.occupancy, target).item()
    print(f"occupancy loss {first:.4f} -> {final:.4f}")
    assert first > 0.1 and final < 0.03, (first, final)
