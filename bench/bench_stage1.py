"""Stage-1 training-step benchmark: rays/s (forward + backward) and where the time goes.

    .venv/bin/python bench/bench_stage1.py            # ~1-2 min on 2 cores

Prints (0) the default config's training step with the torch forms (``kernels="torch"``, the previous
release) and with the fused kernels (``kernels="auto"``) side by side, interleaved (A B A B ..., medians),
their ratio, the machine's float32 matmul rate measured in the same run and each step's figure of merit
(samples/s against what the step's matmul FLOPs allow at that rate), and the same for the parts (features,
decoders, encoder), then (1) trilinear interpolation back-ends on one formed 64^3 grid, (2) the full training step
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

from stage1_shape import kernels as K  # noqa: E402
from stage1_shape.model import Latents, ShapeModel, trilinear_interp  # noqa: E402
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


def matmul_rate(n: int = 1024, reps: int = 10) -> float:
    """float32 GFLOP/s of an n x n matmul on the current threads (best of reps: the machine's limit)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    best = min(_timeit(lambda: torch.mm(a, b), 1, 0) for _ in range(reps))
    return 2 * n ** 3 / best / 1e9


def _interleaved(fns: dict, reps: int) -> dict:
    """Median seconds of each callable, timed A B A B ... so that load drifts hit all alike."""
    for f in fns.values():
        f()
    ts: dict = {k: [] for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            ts[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in ts.items()}


def bench_old_new(gen, reps=5):
    """The default training step (levels 8/16/32, B = 16, 16 instances x 128 rays x 32 samples + 512 prior
    points) with kernels="torch" (previous release) vs "auto" (fused numba kernels)."""
    from torch.utils.flop_counter import FlopCounterMode
    from neurocs.configs.stage1 import Stage1Config
    c = Stage1Config()
    I, R, S, Q = c.instances_per_batch, c.rays_per_instance, c.n_samples, c.prior_points
    rate = matmul_rate()
    print(f"\n== default training step: torch forms (previous release) vs fused kernels, interleaved x{reps} ==")
    print(f"  float32 matmul 1024^2 on {torch.get_num_threads()} threads: {rate:.0f} GFLOP/s (this run)")
    crops = torch.rand(I, 4, 64, 64, generator=gen)
    o, d = _rays(I, R, gen)
    upd = torch.rand(I, generator=gen) < 0.5
    tgt = torch.rand(I, R, generator=gen)
    prior = torch.rand(I, Q, 3, generator=gen) - 0.5
    models = {}
    for k in ("torch", "auto"):
        torch.manual_seed(0)
        models[k] = ShapeModel(levels=c.levels, feat_dim=c.feat_dim, num_bases=c.num_bases, hidden=c.hidden,
                               kernels=k)
    from stage1_shape.train import render_with_points

    def step(model):
        lat = model.encode(crops, sample=True, generator=gen)
        out, ps = render_with_points(model, lat, o, d, S, gen, upd, prior)
        loss = (out.occupancy - tgt).pow(2).mean() + out.rgb.mean() + out.nocs.pow(2).mean() + ps.mean() * 1e-3
        model.zero_grad(set_to_none=True)
        loss.backward()

    with FlopCounterMode(display=False) as fc:
        step(models["torch"])
    flops = fc.get_total_flops()
    samples = I * (R * S + Q)
    t = _interleaved({k: (lambda m=m: step(m)) for k, m in models.items()}, reps)
    for k in ("torch", "auto"):
        sps = samples / t[k]
        print(f"  {k:5s} step {t[k] * 1e3:7.1f} ms  {I * R / t[k] / 1e3:6.2f} k rays/s  {sps / 1e6:5.2f} M samples/s  "
              f"= {flops / t[k] / 1e9:5.1f} GFLOP/s of matmul work ({100 * flops / t[k] / 1e9 / rate:4.1f} % of the rate)")
    print(f"  -> old / new step time: {t['torch'] / t['auto']:.2f}x   ({flops / 1e9:.2f} GFLOP of matmul/conv per step, "
          f"{flops / samples / 1e3:.1f} kFLOP per sample: the rate allows {rate * 1e9 / (flops / samples) / 1e6:.1f} M samples/s)")

    # the parts, forward + backward, torch vs fused
    P = R * S + Q
    pts = torch.rand(I, P, 3, generator=gen) - 0.5
    with torch.no_grad():
        lat = models["auto"].encode(crops, sample=False)

    def feats(model):
        z = lat.z_shape.clone().requires_grad_(True)
        model._features(pts, z, model.shape_mu, model.shape_bases, upd, model._corners(pts)).sum().backward()

    D = len(c.levels) * c.feat_dim
    fs = torch.randn(I, P, D, generator=gen).requires_grad_(True)
    fcol = torch.randn(I, P, D, generator=gen).requires_grad_(True)

    def dec(model):
        sg, rgb = model._decode(fs, fcol)
        (sg.sum() + rgb.sum()).backward()

    for name, fn in (("features (one family: deform + interpolation)", feats), ("decoders (density + colour MLPs)", dec)):
        t = _interleaved({k: (lambda m=m: fn(m)) for k, m in models.items()}, reps)
        print(f"  {name:46s} torch {t['torch'] * 1e3:7.1f} ms  fused {t['auto'] * 1e3:7.1f} ms  -> {t['torch'] / t['auto']:.2f}x")
    enc = models["auto"].encoder

    def enc_nchw():          # the previous release: NCHW input
        enc.head(enc.features(crops)).sum().backward()

    def enc_nhwc():          # this one: CropEncoder.forward makes the input channels-last
        sum(x.sum() for x in enc(crops)).backward()
    t = _interleaved({"nchw": enc_nchw, "nhwc": enc_nhwc}, reps)
    print(f"  {'encoder (16 crops 64^2, fwd + bwd)':46s} NCHW  {t['nchw'] * 1e3:7.1f} ms  NHWC  {t['nhwc'] * 1e3:7.1f} ms  "
          f"-> {t['nchw'] / t['nhwc']:.2f}x")
    for m in models.values():
        m.zero_grad(set_to_none=True)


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

    def fused():
        g = grid.view(I, N ** 3, C)
        f = K.trilinear(g, pts)
        torch.autograd.grad(f, grid, gout)

    for name, fn in (("fused numba kernel", fused),
                     ("gather + index_add_ backward", lambda: ours("gather")),
                     ("channels-last grid_sample, no copy", lambda: ours("grid_sample")),
                     ("F.grid_sample NCDHW (copied)", lambda: gs(False)),
                     ("F.grid_sample channels_last_3d (copied)", lambda: gs(True))):
        t = _timeit(fn)
        print(f"  {name:34s} {t * 1e3:8.1f} ms   {I * P / t / 1e6:6.2f} M points/s")


def bench_step(B, levels, deform, I, R, S, gen, reps=2, interp="grid_sample", parts=True, kernels="auto"):
    torch.manual_seed(0)
    model = ShapeModel(levels=levels, feat_dim=4, num_bases=B, hidden=64, deform=deform, interp=interp,
                       kernels=kernels)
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
    back = "fused" if kernels == "auto" else interp
    head = (f"  B={B:3d} levels={str(levels):14s} {deform:4s} {back:11s} I={I:3d} R={rays:5d} S={S}: "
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
    bench_old_new(gen)
    bench_interp(gen)
    print("\n== training step (encoder + render + backward), 48 samples/ray; parts timed separately ==")
    res = {}
    for B, levels in ((16, (16, 32)), (16, (16, 32, 64)), (64, (16, 32)), (64, (16, 32, 64))):
        res[(B, levels, "form")] = bench_step(B, levels, "form", 16, 256, 48, gen)
    print("  -- variants (step only) --")
    bench_step(16, (16, 32), "form", 16, 256, 48, gen, interp="grid_sample", parts=False, kernels="torch")
    bench_step(16, (16, 32), "form", 16, 256, 48, gen, interp="gather", parts=False, kernels="torch")
    bench_step(16, (16, 32), "form", 16, 64, 48, gen, parts=False)           # 1,024 rays per step
    bench_step(16, (16, 32), "form", 64, 64, 48, gen, parts=False)           # more instances per step
    bench_step(0, (16, 32, 64), "form", 16, 256, 48, gen, parts=False)       # canonical only
    # "mix" interpolates (B + 1) * C channels per point: far more memory traffic; 1,024 rays here.
    for B, levels in ((16, (16, 32)), (64, (16, 32))):
        r = bench_step(B, levels, "mix", 16, 64, 48, gen, reps=1, interp="gather", parts=False, kernels="torch")
        print(f"    -> form (4,096 rays) / mix (1,024 rays) rays/s ratio: {res[(B, levels, 'form')] / r:.2f}x")


if __name__ == "__main__":
    main()
