"""Tests of the stage-1 driver: encoder input, model files, the instance bank, loss switches, a tiny run
and kill-and-resume (on a 4-frame synthetic world generated once per session)."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from neurocs import geometry as geo
from neurocs.run.config import load_config
from neurocs.data.dataset import KittiDataset, crop_resize
from neurocs.run.pipeline import DataSource, StageContext
from stage1_shape import train as T
from stage1_shape.checkpoint import load_shape_model, save_shape_model
from stage1_shape.driver import (CHECKPOINT, METRICS, build_model, extract_records, run,
                                 section_loss_weights, write_meshes)
from stage1_shape.encoder_input import encoder_input
from stage1_shape.model import Latents

# A tiny but complete stage-1 configuration (seconds per run on 2 CPU cores).
TINY = ["stage1.levels=[4, 8]", "stage1.num_bases=2", "stage1.hidden=16", "stage1.encoder_width=8",
        "stage1.crop_size=16", "stage1.ray_max_side=16", "stage1.n_samples=8", "stage1.rays_per_instance=16",
        "stage1.instances_per_batch=3", "stage1.prior_points=32", "stage1.steps=6", "stage1.log_every=2",
        "stage1.checkpoint_every=2", "stage1.preview_instances=2", "stage1.mesh_instances=1",
        "stage1.mesh_resolution=12", "stage1.mesh_threshold=0.5", "stage1.eval_instances=3",
        "stage1.eval_n_samples=8", "run.progress=false"]


@pytest.fixture(scope="session")
def world(tmp_path_factory) -> Path:
    from neurocs.synth import generate_world
    root = tmp_path_factory.mktemp("stage1_world")
    generate_world(dataclasses.replace(load_config(None).synth, frames=4), root, progress=False)
    return root


@pytest.fixture(scope="session")
def views(world):
    cfg = load_config(None)
    ds = KittiDataset(world, "train", cfg.dataset, synthetic=True)
    out = []
    for fid in ds.frame_ids:
        out += [v for v in ds.frame_instances(ds.frame(fid), 1.1) if v.visible.any()]
    assert out, "the tiny world has no visible car in its train split"
    return out


@pytest.fixture(scope="session")
def recs16(views):
    """Records of every train view on a 16 px ray grid with a 16 px encoder crop."""
    return [T.extract_instance(v, 16, 16, 40.0, 0) for v in views]


def _ctx(world, work, overrides=()):
    cfg = load_config(None, list(TINY) + list(overrides))
    return StageContext(cfg=cfg, section=cfg.stage1, data=DataSource(world, world / "detections", "tiny", True),
                        inputs={}, work_dir=work, key="test", device="cpu", progress=False)


# ----------------------------------------------------------------------------------------------------
# encoder input
# ----------------------------------------------------------------------------------------------------
def test_encoder_input_shape_and_content(views):
    v = views[0]
    S = 24
    x = encoder_input(v, S)
    assert x.shape == (4, S, S) and x.dtype == np.float32
    h, w = v.visible.shape
    mask = crop_resize(v.visible.astype(np.float32), (0, 0, w, h), (S, S))
    assert np.array_equal(x[3], mask)
    rgb = crop_resize(v.image.astype(np.float32) / 255.0, (0, 0, w, h), (S, S))
    assert np.allclose(x[:3], rgb.transpose(2, 0, 1), atol=1e-6)
    assert x.min() >= 0.0 and x.max() <= 1.0
    # Identity case: a square 6x6 crop resized to 6 returns the arrays themselves.
    img = (np.arange(6 * 6 * 3).reshape(6, 6, 3) * 2).astype(np.uint8)
    vis = np.zeros((6, 6), bool)
    vis[1:4, 2:5] = True
    sq = dataclasses.replace(v, image=img, visible=vis)
    y = encoder_input(sq, 6)
    assert np.array_equal(y[3], vis.astype(np.float32))
    assert np.allclose(y[:3], img.transpose(2, 0, 1) / 255.0, atol=1e-6)
    with pytest.raises(ValueError, match="does not match"):
        encoder_input(dataclasses.replace(v, image=img), 8)


# ----------------------------------------------------------------------------------------------------
# model file
# ----------------------------------------------------------------------------------------------------
def test_load_shape_model_round_trip(tmp_path):
    cfg = load_config(None, TINY + ["stage1.mlp_layers=2", "stage1.density_activation=softplus"])
    m = build_model(cfg.stage1, seed=3)
    path = tmp_path / "model.pt"
    save_shape_model(path, m, {"crop_size": 16, "box_enlarge": 1.1})
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]          # no temporary file left behind
    m2, meta = load_shape_model(path, "cpu")
    assert meta == {"crop_size": 16, "box_enlarge": 1.1}
    sd, sd2 = m.state_dict(), m2.state_dict()
    assert sd.keys() == sd2.keys() and all(torch.equal(sd[k], sd2[k]) for k in sd)
    g = torch.Generator().manual_seed(0)
    crops = torch.rand(2, 4, 16, 16, generator=g)
    pts = torch.rand(2, 50, 3, generator=g) - 0.5
    m.eval()
    lat, lat2 = m.encode(crops, sample=False), m2.encode(crops, sample=False)
    assert torch.equal(lat.z_shape, lat2.z_shape)
    s1, c1 = m.query(pts, lat)
    s2, c2 = m2.query(pts, lat2)
    assert torch.equal(s1, s2) and torch.equal(c1, c2)
    # the same seed builds the same model, another seed another one
    assert torch.equal(build_model(cfg.stage1, 3).shape_mu[0], m.shape_mu[0])
    assert not torch.equal(build_model(cfg.stage1, 4).shape_mu[0], m.shape_mu[0])
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    with pytest.raises(RuntimeError, match="bad.pt"):
        load_shape_model(tmp_path / "bad.pt")
    with pytest.raises(FileNotFoundError, match="nothing.pt"):
        load_shape_model(tmp_path / "nothing.pt")


# ----------------------------------------------------------------------------------------------------
# bank: rays, targets, sampling
# ----------------------------------------------------------------------------------------------------
def _line_dist(o, d, x):
    """Distance of points x [P, 3] from the lines o + t d (o [3], d [P, 3]) in metres (object frame)."""
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    r = x - o
    return np.linalg.norm(r - (r * d).sum(-1, keepdims=True) * d, axis=-1)


def test_rays_pass_through_exact_nocs_and_lidar(views):
    """Each ray of the grid passes within half a pixel diagonal of the exact surface point stored at its
    pixel (nearest resample: <= 0.71 native px), and of its Lidar target (<= 0.71 grid px): this pins the
    pixel-centre convention of the rays to the dataset's."""
    checked_exact = checked_lidar = 0
    for v in views[:6]:
        rec = T.extract_instance(v, 16, 24, 40.0, 0)
        s = v.size_lhw.astype(np.float64)
        o_m = rec.origin.astype(np.float64) * s                       # object frame, metres
        d_m = rec.dirs.astype(np.float64) * s
        K, _ = geo.split_p2(v.P2)
        scale = (v.window[2] - v.window[0]) / rec.hw[1]                # native px per grid px
        for nocs, valid, tol_px in ((rec.exact_nocs, rec.exact_valid, 0.71), (rec.lidar_nocs, rec.lidar_valid, 0.71 * scale)):
            if not valid.any():
                continue
            x = nocs[valid].astype(np.float64) * s
            dist = _line_dist(o_m, d_m[valid], x)
            depth = np.linalg.norm(x - o_m, axis=-1)
            px = dist / (depth / K[0, 0])                              # in native pixels
            assert px.max() < tol_px + 0.05, f"{v.frame_id}/{v.row}: ray misses its target by {px.max():.2f} px"
            if nocs is rec.exact_nocs:
                checked_exact += int(valid.sum())
            else:
                checked_lidar += int(valid.sum())
        assert rec.occ.dtype == np.int8 and set(np.unique(rec.occ)) <= {-1, 0, 1}
        assert max(rec.hw) <= 24 and np.array_equal(rec.visible, rec.occ == 1)
    assert checked_exact > 50 and checked_lidar > 5


def test_sampling_follows_weights_and_skips_zero_weight_pixels():
    """Hand case: one instance of 2 x 3 pixels with occupancy [[1, 0, -1], [1, 0, 0]]."""
    occ = np.array([1, 0, -1, 1, 0, 0], np.int8)
    hit = np.array([True, True, True, True, True, False])
    # boundary: (0,0) fg next to (0,1) bg, (0,1), (1,0), (1,1) likewise; (1,2) bg next to bg only
    w = T.sampling_weights(occ, hit, np.zeros(6, bool), (2, 3), fg_weight=1.0, boundary_weight=1.0, point_weight=0.0)
    assert np.allclose(w, [3, 2, 0, 3, 2, 0])       # fg 1+1+1, bg 1+1, unknown 0, missed ray 0
    P = 6
    rec = T.InstanceRecord(("000000", 0), np.zeros((4, 8, 8), np.float32), np.array([0, 0, -5], np.float32),
                           np.ones(3, np.float32), True, (2, 3), (0, 0, 3, 2),
                           np.tile(np.array([[0, 0, 1]], np.float32), (P, 1)), occ, occ == 1,
                           np.zeros((P, 3), np.float32), np.zeros((P, 3), np.float32), np.zeros(P, bool),
                           np.zeros((P, 3), np.float32), np.zeros(P, bool), np.zeros((P, 3), np.float32),
                           np.zeros(P, bool))
    rec2 = rec._replace(ref=("000000", 1))
    bank = T.pack_bank([rec, rec2], "cpu", use_lidar=False, use_depth=False)
    # all rays go straight through the cube here, so only the unknown pixel has weight 0
    assert bank.hit.all()
    g = torch.Generator().manual_seed(0)
    idx = T.sample_rays(bank, torch.tensor([1, 0]), 20000, g)
    assert (idx[0] >= 6).all() and (idx[0] < 12).all() and (idx[1] < 6).all()
    freq = torch.bincount(idx[1], minlength=6).double() / 20000
    # all hit: (1, 2) is background away from the mask edge (its neighbours: unknown, background) -> 1
    expect = torch.tensor([3, 2, 0, 3, 2, 1], dtype=torch.float64) / 11
    assert freq[2] == 0 and torch.allclose(freq, expect, atol=0.015), (freq, expect)


def test_variant_switches_select_losses(recs16):
    cfg = load_config(None, TINY)
    W = lambda **kw: section_loss_weights(dataclasses.replace(cfg.stage1, **kw)).active()  # noqa: E731
    assert set(W(variant="M")) == {"occ", "rgb", "kl", "prior"}
    assert set(W(variant="ML")) == {"occ", "rgb", "kl", "lidar"}
    assert set(W(variant="MC")) == {"occ", "rgb", "kl", "depth", "prior"}
    assert set(W(variant="MLC")) == {"occ", "rgb", "kl", "lidar", "depth"}
    assert set(W(variant="M", kl=False, dense_prior=False)) == {"occ", "rgb"}
    with pytest.raises(ValueError, match="variant"):
        T.loss_weights("X", 1, 1, 1, 1, True, 1, True, 1)
    # The training step computes exactly the active terms, with Lidar / completion pixels present.
    recs = recs16
    bank = T.pack_bank(recs, "cpu", use_lidar=True, use_depth=True)
    model = build_model(cfg.stage1, 0)
    for variant in ("M", "ML", "MC", "MLC"):
        w = section_loss_weights(dataclasses.replace(cfg.stage1, variant=variant))
        r = T.training_step(model, bank, w, instances_per_batch=len(recs), rays_per_instance=64, n_samples=8,
                            prior_points=16, prior_d=0.05, generator=torch.Generator().manual_seed(1))
        assert set(r.terms) == set(w.active()), variant
        for k in ("lidar", "depth"):
            if k in r.terms:
                assert r.terms[k] > 0.0, f"{variant}: no {k} pixel sampled"
        r.loss.backward()


def test_render_with_points_equals_separate_calls(recs16):
    from stage1_shape.render import render_instances
    cfg = load_config(None, TINY)
    model = build_model(cfg.stage1, 0)
    bank = T.pack_bank(recs16[:3], "cpu", use_lidar=False, use_depth=False)
    g = torch.Generator().manual_seed(0)
    pix = T.sample_rays(bank, torch.arange(3), 20, g)
    lat = model.encode(bank.crops[:3], sample=False)
    o = bank.origin[:3, None].expand(3, 20, 3)
    extra = torch.rand(3, 7, 3, generator=g) - 0.5
    upd = torch.tensor([True, False, True])
    a, sa = T.render_with_points(model, lat, o, bank.dirs[pix], 8, torch.Generator().manual_seed(5), upd, extra)
    b = render_instances(model, lat, o, bank.dirs[pix], 8, True, torch.Generator().manual_seed(5), upd)
    sb = model.density(extra, lat, upd)
    for f in ("occupancy", "rgb", "nocs", "t"):
        assert torch.allclose(getattr(a, f), getattr(b, f), atol=1e-6), f
    assert torch.allclose(sa, sb, atol=1e-6)
    ga = torch.autograd.grad(a.occupancy.sum() + sa.sum(), model.shape_mu[0], retain_graph=True)[0]
    gb = torch.autograd.grad(b.occupancy.sum() + sb.sum(), model.shape_mu[0])[0]
    assert torch.allclose(ga, gb, atol=1e-5)


def test_bases_learn_only_from_high_quality(recs16):
    cfg = load_config(None, TINY)
    recs = recs16
    w = section_loss_weights(cfg.stage1)
    for hq in (False, True):
        bank = T.pack_bank([r._replace(hq=hq) for r in recs], "cpu", use_lidar=False, use_depth=False)
        model = build_model(cfg.stage1, 0)
        r = T.training_step(model, bank, w, instances_per_batch=3, rays_per_instance=32, n_samples=8,
                            prior_points=16, prior_d=0.05, generator=torch.Generator().manual_seed(1))
        r.loss.backward()
        gb = sum(float(p.grad.abs().sum()) for p in model.basis_parameters() if p.grad is not None)
        ge = sum(float(p.grad.abs().sum()) for p in model.encoder.parameters() if p.grad is not None)
        assert ge > 0
        assert (gb > 0) == hq


# ----------------------------------------------------------------------------------------------------
# tiny runs: outputs, measurements, kill and resume
# ----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def tiny_run(world, tmp_path_factory):
    work = tmp_path_factory.mktemp("stage1_run")
    return work, run(_ctx(world, work))


def test_tiny_run_outputs(tiny_run, views):
    work, m = tiny_run
    assert (work / "model.pt").is_file() and not (work / CHECKPOINT).exists()
    model, meta = load_shape_model(work / "model.pt", "cpu")
    assert meta["crop_size"] == 16 and meta["box_enlarge"] == 1.1 and meta["variant"] == "M"
    x = torch.from_numpy(encoder_input(views[0], meta["crop_size"]))[None]
    assert model.encode(x, sample=False).z_shape.shape == (1, 2)
    pngs = sorted((work / "previews").glob("*.png"))
    assert len(pngs) == 2
    import cv2
    img = cv2.imread(str(pngs[0]))
    assert 128 <= img.shape[0] <= 128 + 40 and img.shape[1] > 5 * 128 * 0.5   # 6 tiles of 128 px (+ titles)
    assert len(m["mesh_triangles"]) == 2 and "canonical" in m["mesh_triangles"]
    for name, tris in m["mesh_triangles"].items():   # a file exactly for the non-empty meshes
        assert (work / "meshes" / f"{name}.ply").is_file() == (tris > 0)
    lines = [json.loads(ln) for ln in (work / METRICS).read_text().splitlines()]
    assert [ln["step"] for ln in lines[:-1]] == [2, 4, 6] and "occ" in lines[0] and "prior" in lines[0]
    assert "eval_train" in lines[-1]
    assert m["instances"] >= len(views) - 1 and set(m["active_losses"]) == {"occ", "rgb", "kl", "prior"}
    for key in ("eval_train", "eval_val"):
        e = m[key]
        assert e["instances"] > 0 and 0.0 <= e["mean_iou"] <= 1.0
        assert 0.0 < e["nocs_median_cm"] <= e["nocs_p90_cm"] < 500.0 and e["nocs_pixels"] > 0


def test_write_meshes(tiny_run, recs16, tmp_path):
    """Meshes at a threshold that the tiny model's canonical density surely crosses (its median)."""
    import open3d as o3d
    work, _ = tiny_run
    model, meta = load_shape_model(work / "model.pt")
    g = torch.linspace(-0.5, 0.5, 12)
    pts = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(1, -1, 3)
    with torch.no_grad():
        thr = float(model.density(pts, None).median())
    bank = T.pack_bank(recs16[:2], "cpu", use_lidar=False, use_depth=False)
    tris = write_meshes(model, bank, tmp_path, 1, 12, thr)
    assert tris["canonical"] > 0
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "canonical.ply"))
    assert len(mesh.triangles) == tris["canonical"] and mesh.has_vertex_colors()
    v = np.asarray(mesh.vertices)
    assert np.abs(v).max() <= 0.5 + 1e-6                               # NOCS coordinates


def test_resume_after_kill_equals_uninterrupted(world, tiny_run, tmp_path):
    work_a, _ = tiny_run

    class Killed(Exception):
        pass

    def kill_at_5(step):
        if step == 5:
            raise Killed

    work_b = tmp_path / "b"
    with pytest.raises(Killed):
        run(_ctx(world, work_b), on_progress=kill_at_5)
    ck = torch.load(work_b / CHECKPOINT, weights_only=True)
    assert ck["step"] == 4 and not (work_b / "model.pt").exists()
    m = run(_ctx(world, work_b))
    assert m["resumed_from_step"] == 4
    a, _ = load_shape_model(work_a / "model.pt")
    b, _ = load_shape_model(work_b / "model.pt")
    sa, sb = a.state_dict(), b.state_dict()
    diff = max(float((sa[k] - sb[k]).abs().max()) for k in sa)
    assert diff == 0.0, f"resumed model differs by {diff}"
    steps = [json.loads(ln)["step"] for ln in (work_b / METRICS).read_text().splitlines()]
    assert steps[:-1] == [2, 4, 6]
    # a different seed gives a different model (the comparison above is not vacuous)
    c = run(_ctx(world, tmp_path / "c", ["run.seed=1"]))
    assert c["instances"] == m["instances"]
    sc = load_shape_model(tmp_path / "c" / "model.pt")[0].state_dict()
    assert any(not torch.equal(sa[k], sc[k]) for k in sa)


def test_extract_skips_empty_masks_with_a_warning(world):
    cfg = load_config(None, TINY)
    ds = KittiDataset(world, "train", cfg.dataset, load_lidar=False, load_depth=False, synthetic=True)
    recs, counts = extract_records(ds, cfg.stage1, False, "test")
    assert counts["seen"] == len(recs) + counts["empty_mask"] + counts["no_ray"]
    # an instance whose mask is wiped is skipped and counted
    fid = ds.frame_ids[0]
    frame = ds.frame(fid)
    frame.instance_ids[:] = 0
    ds.frame = lambda f, _fr=frame: _fr          # patch this dataset object only
    ds.frame_ids = [fid]
    with pytest.warns(UserWarning, match="empty visible mask"):
        recs1, c1 = extract_records(ds, cfg.stage1, False, "test")
    assert recs1 == [] and c1["empty_mask"] == c1["seen"] > 0


def test_model_kwargs_are_the_sections_fields_of_the_constructors_arguments():
    import dataclasses
    import inspect
    from neurocs.configs.stage1 import Stage1Config
    from stage1_shape.checkpoint import build_shape_model, model_kwargs
    from stage1_shape.driver import model_kwargs_from_section
    from stage1_shape.model import ShapeModel
    sec = dataclasses.replace(Stage1Config(), levels=(4, 8), num_bases=2, hidden=16, encoder_width=8)
    kw = model_kwargs_from_section(sec)
    assert set(kw) == set(inspect.signature(ShapeModel.__init__).parameters) - {"self"}
    assert kw["levels"] == [4, 8] and kw["num_bases"] == 2 and kw["kernels"] == sec.kernels
    # the model built from them is the architecture they name (the checkpoint's kwargs read back)
    rebuilt = model_kwargs(build_shape_model(kw))
    assert rebuilt and all(list(v) == kw[k] if k == "levels" else v == kw[k] for k, v in rebuilt.items()), rebuilt
