"""Stage-1 training-step benchmark: rays/s (forward + backward) and where the time goes.

    .venv/bin/python bench/bench_stage1.py            # ~1-2 min on 2 cores

Prints (1) trilinear interpolation back-ends on one formed 64^3 grid, (2) the full training step
(encoder + deformation + interpolation + MLPs + compositing + backward) for B = 16 / 64, levels up to
32^3 / 64^3, "form" vs "mix", with the split between grid features (deformation + interpolation),
MLPs and rendering, each part timed forward + backward on its own. Medians of a few repetitions.
"""
from __future__ import annotations

import os

# Transparent huge pages for torch's CPU allocator (PERF_NOTES: 1.3-1.5x); read on the first large
# allocation, so it must be set before torch allocates. Set THP_MEM_ALLOC_ENABLE=0 to compare.
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from stage1_shape.model import Latents, ShapeModel, trilinear_interp
from stage1_shape.render import composite, ray_cube_intersection, render_instances, sample_along_rays


def _timeit(fn, reps=3, warmup=1):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _rays(I, R, gen):
    """Camera-like rays: origin 3 cube-widths in front, directions fanning over the cube."""
    o = torch.tensor([0.0, 0.0, -3.0]).expand(I, R, 3).contiguous()
    tgt = torch.rand(I, R, 3, generator=gen) * 1.2 - 0.6
    d = tgt - o
    return o, d / d.norm(dim=-1, keepdim=True) * 0.3          # ~0.3 NOCS per metre (a 3.9 m car)


def bench_interp(gen):
    print("\n== trilinear interpolation, one formed 64^3 x 4 grid per instance, I=16, 196k points, fwd+bwd ==")
    I, N, C, P = 16, 64, 4, 256 * 48
    grid = (torch.randn(I, N ** 3 * C, generator=gen) * 0.1).requires_grad_(True)
    pts = torch.rand(I, P, 3, generator=gen) - 0.5
    gout = torch.randn(I, P, C, generator=gen)

    def ours(backend):
        f = trilinear_interp(grid.view(I, N ** 3, C), pts, backend=backend)
        torch.autograd.grad(f, grid, gout)

    def gs(channels_last):
        g5 = grid.view(I, N, N, N, C).permute(0, 4, 3, 2, 1)            # [I, C, z, y, x]
        if channels_last:
            g5 = g5.contiguous(memory_format=torch.channels_last_3d)
        else:
            g5 = g5.contiguous()
        f = F.grid_sample(g5, (2 * pts)[:, :, None, None], align_corners=True, padding_mode="border")
        torch.autograd.grad(f, grid, gout.permute(0, 2, 1)[..., None, None])

    for name, fn in (("gather + index_add_ backward", lambda: ours("gather")),
                     ("channels-last grid_sample, no copy", lambda: ours("grid_sample")),
                     ("F.grid_sample NCDHW (copied)", lambda: gs(False)),
                     ("F.grid_sample channels_last_3d (copied)", lambda: gs(True))):
        t = _timeit(fn)
        print(f"  {name:34s} {t * 1e3:8.1f} ms   {I * P / t / 1e6:6.2f} M points/s")


def bench_step(B, levels, deform, I, R, S, gen, reps=2, interp="grid_sample", parts=True):
    torch.manual_seed(0)
    model = ShapeModel(levels=levels, feat_dim=4, num_bases=B, hidden=64, deform=deform, interp=interp)
    crops = torch.rand(I, 4, 64, 64, generator=gen)
    o, d = _rays(I, R, gen)
    upd = torch.rand(I, generator=gen) < 0.5                       # mixed-quality batch
    tgt = torch.rand(I, R, generator=gen)

    def step():
        lat = model.encode(crops, sample=True, generator=gen)
        out = render_instances(model, lat, o, d, S, stratified=True, generator=gen, update_bases=upd)
        loss = (out.occupancy - tgt).pow(2).mean() + out.rgb.mean() + out.nocs.pow(2).mean()
        model.zero_grad(set_to_none=True)
        loss.backward()

    t_step = _timeit(step, reps)
    rays = I * R
    head = (f"  B={B:3d} levels={str(levels):14s} {deform:4s} {interp:11s} I={I:3d} R={rays:5d} S={S}: "
            f"step {t_step * 1e3:7.0f} ms  {rays / t_step / 1e3:6.2f} k rays/s")
    if not parts:
        print(head)
        return rays / t_step

    # --- parts, each forward + backward on detached inputs ------------------------------------
    with torch.no_grad():
        lat = model.encode(crops, sample=False).detach()
        near, far, hit = ray_cube_intersection(o, d)
        t, delta = sample_along_rays(near, far, S, True, gen)
        pts = (o[:, :, None] + t[..., None] * d[:, :, None]).reshape(I, R * S, 3)

    def feats():
        c = model._corners(pts)
        fs = model._features(pts, lat.z_shape, model.shape_mu, model.shape_bases, upd, c)
        fc = model._features(pts, lat.z_color, model.color_mu, model.color_bases, upd, c)
        (fs.sum() + fc.sum()).backward()

    D = len(levels) * 4
    fs0 = torch.randn(I, R * S, D, generator=gen).requires_grad_(True)
    fc0 = torch.randn(I, R * S, D, generator=gen).requires_grad_(True)

    def deform_only():  # forming the instance grids (GEMMs), no interpolation
        from stage1_shape.model import deform_grid
        tot = 0.0
        for mus, bases, z in ((model.shape_mu, model.shape_bases, lat.z_shape),
                              (model.color_mu, model.color_bases, lat.z_color)):
            for mu, phi in zip(mus, bases):
                tot = tot + deform_grid(mu, z / B, phi, upd).sum()
        tot.backward()

    def mlp():
        s = model._sigma(fs0)
        rgb = torch.sigmoid(model.color_mlp(torch.cat([fc0, fs0], -1)))
        (s.sum() + rgb.sum()).backward()

    sig0 = torch.rand(I, R, S, generator=gen).requires_grad_(True)
    rgb0 = torch.rand(I, R, S, 3, generator=gen).requires_grad_(True)
    pts4 = pts.view(I, R, S, 3)

    def render():
        out = composite(sig0, rgb0, pts4, t, delta, hit)
        (out.occupancy.sum() + out.rgb.sum() + out.nocs.sum()).backward()

    def enc():
        la = model.encode(crops, sample=True, generator=gen)
        (la.z_shape.sum() + la.z_color.sum()).backward()

    todo = [("grid", feats)] + ([("(deform)", deform_only)] if deform == "form" and B > 0 else [])
    todo += [("mlp", mlp), ("render", render), ("enc", enc)]
    parts_t = {k: _timeit(f, reps) for k, f in todo}
    model.zero_grad(set_to_none=True)
    split = "  ".join(f"{k} {v * 1e3:5.0f}" for k, v in parts_t.items())
    print(f"{head}  | ms: {split}")
    return rays / t_step


def main():
    torch.set_num_threads(2)
    gen = torch.Generator().manual_seed(0)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"THP_MEM_ALLOC_ENABLE={os.environ.get('THP_MEM_ALLOC_ENABLE')}")
    bench_interp(gen)
    print("\n== training step (encoder + render + backward), 48 samples/ray; parts timed separately ==")
    res = {}
    for B, levels in ((16, (16, 32)), (16, (16, 32, 64)), (64, (16, 32)), (64, (16, 32, 64))):
        res[(B, levels, "form")] = bench_step(B, levels, "form", 16, 256, 48, gen)
    print("  -- variants (step only) --")
    bench_step(16, (16, 32), "form", 16, 256, 48, gen, interp="gather", parts=False)
    bench_step(16, (16, 32), "form", 16, 64, 48, gen, parts=False)           # 1,024 rays per step
    bench_step(16, (16, 32), "form", 64, 64, 48, gen, parts=False)           # more instances per step
    bench_step(0, (16, 32, 64), "form", 16, 256, 48, gen, parts=False)       # canonical only
    # "mix" interpolates (B + 1) * C channels per point: far more memory traffic; 1,024 rays here.
    for B, levels in ((16, (16, 32)), (64, (16, 32))):
        r = bench_step(B, levels, "mix", 16, 64, 48, gen, reps=1, interp="gather", parts=False)
        print(f"    -> form (4,096 rays) / mix (1,024 rays) rays/s ratio: {res[(B, levels, 'form')] / r:.2f}x")


if __name__ == "__main__":
    main()
