"""The fused numba kernels of stage 1 (stage1_shape/kernels.py) against their torch twins: values and every
gradient, float32 kernels against float64 references (tolerance: float32 rounding of sums of a few
hundred terms, ~1e-5 relative), and bit-identical results for any number of threads."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from stage1_shape import kernels as K
from stage1_shape.model import ShapeModel, trilinear_interp, trunc_exp

pytestmark = pytest.mark.skipif(not K._HAVE_NUMBA, reason="numba not installed")


def _rel(a, b):
    """Largest difference relative to the reference's largest magnitude, and where."""
    a, b = a.detach().double(), b.detach().double()
    d = (a - b).abs()
    return float(d.max() / b.abs().max().clamp(min=1e-30)), np.unravel_index(int(d.argmax()), tuple(d.shape))


def test_trilinear_hand_computed():
    # 2^3 grid, one channel, value at node (i, j, k) = i + 10 j + 100 k; trilinear is exact on it.
    # NOCS (0.25, -0.5, 0.0) -> grid units (0.75, 0, 0.5) -> 0.75 + 0 + 50 = 50.75; outside points clamp.
    g = torch.tensor([[i + 10.0 * j + 100.0 * k] for i in range(2) for j in range(2) for k in range(2)])
    pts = torch.tensor([[[0.25, -0.5, 0.0], [0.9, 0.9, -3.0], [-0.5, 0.5, 0.5]]])
    out = K.trilinear(g.view(1, 8, 1), pts)
    assert torch.allclose(out[0, :, 0], torch.tensor([50.75, 11.0, 110.0]), atol=1e-5), out


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("N,C", [(2, 1), (5, 3), (8, 4)])
def test_trilinear_matches_gather_reference(shared, N, C):
    gen = torch.Generator().manual_seed(N * 10 + C)
    I, P = 3, 700
    Ig = 1 if shared else I
    grid = torch.randn(Ig, N ** 3, C, generator=gen)
    pts = torch.rand(I, P, 3, generator=gen) * 1.4 - 0.7          # some outside the cube: clamped
    gout = torch.randn(I, P, C, generator=gen)
    g32 = grid.clone().requires_grad_(True)
    out = K.trilinear(g32, pts)
    (ga,) = torch.autograd.grad(out, g32, gout)
    g64 = grid.double().requires_grad_(True)
    ref = trilinear_interp(g64, pts.double(), backend="gather")
    (gb,) = torch.autograd.grad(ref, g64, gout.double())
    e, at = _rel(out, ref)
    assert e < 1e-5, f"forward: rel {e:.3g} at {at}"
    e, at = _rel(ga, gb)
    assert e < 1e-5, f"grid gradient: rel {e:.3g} at {at}"


def _decoder_reference(model, fs, fc, softplus):
    raw = model.density_mlp(fs)[..., 0]
    sigma = F.softplus(raw) if softplus else trunc_exp(raw)      # its gradient is exp(min(x, 15)) beyond 15 too
    return sigma, torch.sigmoid(model.color_mlp(torch.cat([fc, fs], -1)))


@pytest.mark.parametrize("softplus", [False, True])
def test_decode_matches_torch_mlps(softplus):
    torch.manual_seed(0)
    m = ShapeModel(levels=(4, 6, 8), feat_dim=4, num_bases=2, hidden=64, kernels="torch")
    with torch.no_grad():                     # push some densities past the clamps (raw > 15, > 20)
        m.density_mlp[2].bias.fill_(14.0)
        m.density_mlp[2].weight.mul_(8.0)
    gen = torch.Generator().manual_seed(1)
    M, D = 1000, 12                           # not a multiple of the kernel's block of points
    fs = torch.randn(M, D, generator=gen) * 3
    fc = torch.randn(M, D, generator=gen)
    gs, gr = torch.randn(M, generator=gen), torch.randn(M, 3, generator=gen)
    x = [fs.clone().requires_grad_(True), fc.clone().requires_grad_(True)]
    params = list(m.density_mlp.parameters()) + list(m.color_mlp.parameters())
    sigma, rgb = K.decode(x[0], x[1], m.density_mlp, m.color_mlp, softplus)
    ga = torch.autograd.grad((sigma * gs).sum() + (rgb * gr).sum(), x + params)
    md = ShapeModel(levels=(4, 6, 8), feat_dim=4, num_bases=2, hidden=64, kernels="torch").double()
    md.load_state_dict(m.state_dict())
    xd = [fs.double().requires_grad_(True), fc.double().requires_grad_(True)]
    pd = list(md.density_mlp.parameters()) + list(md.color_mlp.parameters())
    s_ref, r_ref = _decoder_reference(md, xd[0], xd[1], softplus)
    raw = md.density_mlp(xd[0])[..., 0]
    assert bool((raw > 20).any() and (raw < 15).any()), "the test should cover both sides of the clamps"
    gb = torch.autograd.grad((s_ref * gs.double()).sum() + (r_ref * gr.double()).sum(), xd + pd, retain_graph=True)
    for name, a, b in (("sigma", sigma, s_ref), ("rgb", rgb, r_ref)):
        e, at = _rel(a, b)
        assert e < 1e-5, f"{name}: rel {e:.3g} at {at}"
    names = ["f_shape", "f_color"] + [f"density.{n}" for n, _ in m.density_mlp.named_parameters()] + [
        f"color.{n}" for n, _ in m.color_mlp.named_parameters()]
    for name, a, b in zip(names, ga, gb):
        e, at = _rel(a, b)
        assert e < 2e-5, f"gradient of {name}: rel {e:.3g} at {at}"
    # the density alone: the same values and the same gradients where colour does not enter
    x2 = fs.clone().requires_grad_(True)
    s2 = K.density(x2, m.density_mlp, m.color_mlp, softplus)
    assert torch.equal(s2, sigma)
    (g2,) = torch.autograd.grad((s2 * gs).sum(), x2)
    (g_ref,) = torch.autograd.grad((s_ref * gs.double()).sum(), xd[0])
    e, at = _rel(g2, g_ref)
    assert e < 2e-5, f"density-only input gradient: rel {e:.3g} at {at}"


def _step_grads(model, pts, lat):
    sigma, rgb = model.query(pts, lat)
    loss = (sigma * torch.linspace(0, 1, sigma.numel()).view_as(sigma)).sum() * 1e-3 + rgb.pow(2).sum()
    model.zero_grad(set_to_none=True)
    loss.backward()
    return sigma.detach(), rgb.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("deform,B", [("form", 3), ("mix", 3), ("form", 0)])
def test_model_fused_equals_torch_forms(deform, B):
    """ShapeModel(kernels="auto") against kernels="torch" with the same weights: query values and every
    parameter gradient (grids, bases, MLPs, encoder through z). The reference is the torch form in float64;
    the fused float32 model must be as close to it as the torch form in float32 is (within 3x, or 1e-5 of
    the gradient's scale)."""
    torch.manual_seed(3)
    kw = dict(levels=(4, 6, 8), feat_dim=4, num_bases=B, hidden=64, encoder_width=8, deform=deform, grid_init_std=0.5)
    fast = ShapeModel(kernels="auto", **kw)
    slow32 = ShapeModel(kernels="torch", interp="gather", **kw)
    slow = ShapeModel(kernels="torch", interp="gather", **kw).double()
    slow32.load_state_dict(fast.state_dict())
    slow.load_state_dict(fast.state_dict())
    gen = torch.Generator().manual_seed(4)
    I, P = 3, 500
    pts = torch.rand(I, P, 3, generator=gen) * 1.1 - 0.55
    crops = torch.rand(I, 4, 32, 32, generator=gen)

    def run(model, dt):
        lat = model.encode(crops.to(dt), sample=False)
        return _step_grads(model, pts.to(dt), lat)

    s_a, r_a, g_a = run(fast, torch.float32)
    s_c, r_c, g_c = run(slow32, torch.float32)
    s_b, r_b, g_b = run(slow, torch.float64)
    for name, a, b in (("sigma", s_a, s_b), ("rgb", r_a, r_b)):
        e, at = _rel(a, b)
        assert e < 1e-5, f"{name}: rel {e:.3g} at {at}"
    assert set(g_a) == set(g_b) == set(g_c)
    for name in g_a:
        d_fast = float((g_a[name].double() - g_b[name]).abs().max())
        d_torch = float((g_c[name].double() - g_b[name]).abs().max())
        scale = float(g_b[name].abs().max())
        assert d_fast <= max(3 * d_torch, 1e-5 * scale), (
            f"gradient of {name}: fused max |diff| {d_fast:.3g}, torch float32 {d_torch:.3g}, scale {scale:.3g}")


def test_kernels_are_deterministic_across_thread_counts():
    numba = pytest.importorskip("numba")
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("one numba thread only")
    torch.manual_seed(5)
    m = ShapeModel(levels=(4, 8), feat_dim=4, num_bases=2, hidden=64)
    gen = torch.Generator().manual_seed(6)
    grid = torch.randn(4, 8 ** 3, 4, generator=gen)
    pts = torch.rand(4, 3000, 3, generator=gen) - 0.5
    fs, fc = torch.randn(5000, 8, generator=gen), torch.randn(5000, 8, generator=gen)

    def once():
        g = grid.clone().requires_grad_(True)
        (gg,) = torch.autograd.grad(K.trilinear(g, pts).pow(2).sum(), g)
        x = [fs.clone().requires_grad_(True), fc.clone().requires_grad_(True)]
        s, r = K.decode(x[0], x[1], m.density_mlp, m.color_mlp, False)
        grads = torch.autograd.grad(s.sum() + r.pow(2).sum(), x + list(m.parameters()), allow_unused=True)
        return [gg] + [t for t in grads if t is not None]

    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = once()
        numba.set_num_threads(2)
        two = once()
    finally:
        numba.set_num_threads(before)
    for a, b in zip(one, two):
        assert torch.equal(a, b)


def test_auto_falls_back_where_kernels_cannot_run():
    torch.manual_seed(7)
    deep = ShapeModel(levels=(4,), feat_dim=2, num_bases=1, hidden=8, mlp_layers=2)
    assert not K.fusable(deep.density_mlp, deep.color_mlp)
    pts = torch.rand(1, 10, 3) - 0.5
    sigma, rgb = deep.query(pts, None)              # the torch decoder (two hidden layers)
    assert sigma.shape == (1, 10) and rgb.shape == (1, 10, 3)
    assert not K.available(pts.double()) and K.available(pts)
    with pytest.raises(ValueError, match="kernels"):
        ShapeModel(levels=(4,), kernels="cuda")


@pytest.mark.parametrize("shared", [False, True])
def test_features_equal_per_level_trilinear(shared):
    """features() (every level in one kernel) = torch.cat of trilinear() per level, values and gradients."""
    gen = torch.Generator().manual_seed(8)
    I, P, C = 3, 600, 4
    Ig = 1 if shared else I
    base = [torch.randn(Ig, N ** 3, C, generator=gen) for N in (2, 5, 8)]
    pts = torch.rand(I, P, 3, generator=gen) * 1.2 - 0.6
    gout = torch.randn(I, P, 3 * C, generator=gen)
    a = [g.clone().requires_grad_(True) for g in base]
    b = [g.clone().requires_grad_(True) for g in base]
    fa = K.features(a, pts)
    fb = torch.cat([K.trilinear(g, pts) for g in b], -1)
    assert torch.equal(fa, fb)
    for x, y in zip(torch.autograd.grad(fa, a, gout), torch.autograd.grad(fb, b, gout)):
        assert torch.equal(x, y)


def _render_case(seed=9, B=3, softplus=False):
    from stage1_shape.render import ray_cube_intersection
    torch.manual_seed(seed)
    m = ShapeModel(levels=(4, 6, 8), feat_dim=4, num_bases=B, hidden=64, encoder_width=8, grid_init_std=0.5,
                   density_activation="softplus" if softplus else "trunc_exp").eval()
    with torch.no_grad():                      # a dense, partly opaque field: rays that end early exist
        m.density_mlp[2].bias.fill_(2.0)
    gen = torch.Generator().manual_seed(seed + 1)
    I, R = 3, 257
    o = torch.tensor([0.1, -0.2, -2.5]).expand(I, R, 3).contiguous()
    tgt = torch.rand(I, R, 3, generator=gen) * 1.6 - 0.8                # some rays miss the cube
    d = tgt - o
    d = d / d.norm(dim=-1, keepdim=True) * 0.3
    lat = m.encode(torch.rand(I, 4, 32, 32, generator=gen), sample=False) if B else None
    assert bool((~ray_cube_intersection(o, d)[2]).any())
    return m, lat, o, d


@pytest.mark.parametrize("B,softplus", [(3, False), (0, False), (3, True)])
def test_fused_render_matches_render_instances(B, softplus):
    """render_rays (the fused per-ray kernel) = render_instances(stratified=False) of the torch forms, to
    float32 rounding; with the shortcuts, within the bounds render_rays documents."""
    from stage1_shape.render import render_instances, render_rays
    m, lat, o, d = _render_case(B=B, softplus=softplus)
    S = 48
    with torch.no_grad():
        assert m.fused_renderer(o)
        fast = render_rays(m, lat, o, d, S)
        m.kernels = "torch"
        ref = render_instances(m, lat, o, d, n_samples=S, stratified=False)
        m.kernels = "auto"
        quick = render_rays(m, lat, o, d, S, stop_transmittance=1e-4, color_min_weight=1e-5)
    assert bool((ref.occupancy > 0.99).any()) and bool((ref.occupancy < 0.01).any())
    for name in ("occupancy", "rgb", "nocs", "depth"):
        a, b = getattr(fast, name), getattr(ref, name)
        err = float((a - b).abs().max())
        assert err < 2e-5 * max(1.0, float(b.abs().max())), f"{name}: max |diff| {err:.3g}"
    assert torch.equal(fast.hit, ref.hit)
    # shortcuts: occupancy and colour lose at most 1e-4 + S * 1e-5; depth at most 1e-4 * t_far (~8 m here)
    from stage1_shape.render import ray_cube_intersection
    t_far = float(ray_cube_intersection(o, d)[1].max())
    assert float((quick.occupancy - ref.occupancy).abs().max()) < 1.1e-4
    assert float((quick.rgb - ref.rgb).abs().max()) < 1e-4 + S * 1e-5
    assert float((quick.depth - ref.depth).abs().max()) < 1.1e-4 * t_far
    on = ref.occupancy > 0.5                    # the NOCS of a visible surface moves by ~1e-4 / m
    assert float((quick.nocs - ref.nocs)[on].abs().max()) < 4e-4


def test_fused_render_matches_the_per_ray_reference():
    """Against the slow per-ray, per-sample Python loop of render.py (float64, midpoints)."""
    from stage1_shape.render import render_rays, render_rays_reference
    m, lat, o, d = _render_case(B=0)
    S = 24
    with torch.no_grad():
        fast = render_rays(m, None, o[:1, :40], d[:1, :40], S)
        md = ShapeModel(levels=(4, 6, 8), feat_dim=4, num_bases=0, hidden=64, encoder_width=8, kernels="torch").double()
        md.load_state_dict(m.state_dict())
        ref = render_rays_reference(lambda p: tuple(x[0] for x in md.query(p[None], None)), o[0, :40].double(),
                                    d[0, :40].double(), S)
    for name in ("occupancy", "rgb", "nocs", "depth"):
        a, b = getattr(fast, name)[0].double(), getattr(ref, name)
        err = float((a - b).abs().max())
        assert err < 2e-5 * max(1.0, float(b.abs().max())), f"{name}: max |diff| {err:.3g}"
