"""The simulated detector's error budget: the oracle swaps on hand cases, its noise model against the
published figures it is calibrated to (a drifted parameter fails here), the train-split optimism, and its
detections keyed apart from the world (a new detector leaves the world and stages 1-3 as they are)."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from neurocs import geometry as G
from neurocs.data import kitti as K
from neurocs.configs.synth import DetectorNoiseConfig, SynthConfig
from neurocs.synth import budget as B
from neurocs.synth.calib import IMAGE_H, IMAGE_W, kitti_calib
from neurocs.synth.detector import detect_frame, detector_identity, ensure_detections

P2 = kitti_calib().P2


def _labels(loc, dims, ry, score=None, occ=None, trunc=None):
    loc, dims, ry = np.atleast_2d(loc).astype(float), np.atleast_2d(dims).astype(float), np.atleast_1d(ry).astype(float)
    n = len(ry)
    box = np.array([G.box2d_from_corners(G.boxes_to_corners_cam(loc[i], dims[i], ry[i]), P2, (IMAGE_W, IMAGE_H))
                    for i in range(n)])
    return K.Labels.from_arrays(["Car"] * n, np.zeros(n) if trunc is None else trunc,
                                np.zeros(n) if occ is None else occ, G.alpha_from_ry(ry, loc[:, 0], loc[:, 2]),
                                box, dims, loc, ry, score)


# ------------------------------------------------------------------------------------------ swaps

def test_swaps_put_exactly_one_quantity_right():
    """A detection whose depth, projected centre, size and yaw are all off: each swap fixes its own quantity
    and nothing else; "location" fixes depth and centre together; all_but(x) leaves only x wrong."""
    gt = _labels([[1.0, 1.65, 20.0]], [[1.5, 1.6, 3.9]], [0.3])
    c_gt = G.bottom_center_to_center(gt.loc[0], gt.dims[0])
    uv_gt, _ = G.project_rect_to_image(c_gt, P2)
    # the detection: centre projected 6 px off to the right, 1.5 m too far, bigger, yaw 0.4 rad off
    dims_d = np.array([1.6, 1.7, 4.3])
    c_d = B._backproject(uv_gt + [6.0, 0.0], c_gt[2] + 1.5, P2)
    det = _labels([G.center_to_bottom_center(c_d, dims_d)], [dims_d], [0.7], score=[0.9])
    uv_d, _ = G.project_rect_to_image(c_d, P2)

    def centre(t):
        loc, dims, _ = t
        return G.bottom_center_to_center(loc, dims)
    d = B.swap_row(det, 0, gt, 0, "depth", P2)
    assert centre(d)[2] == pytest.approx(c_gt[2]) and d[2] == pytest.approx(0.7)
    np.testing.assert_allclose(G.project_rect_to_image(centre(d), P2)[0], uv_d, atol=1e-9)   # the detection's u, v
    c = B.swap_row(det, 0, gt, 0, "center", P2)
    assert centre(c)[2] == pytest.approx(c_d[2])
    np.testing.assert_allclose(G.project_rect_to_image(centre(c), P2)[0], uv_gt, atol=1e-9)
    np.testing.assert_allclose(centre(B.swap_row(det, 0, gt, 0, "location", P2)), c_gt, atol=1e-9)
    s = B.swap_row(det, 0, gt, 0, "size", P2)
    np.testing.assert_allclose(s[1], gt.dims[0])
    np.testing.assert_allclose(centre(s), c_d, atol=1e-9)          # size about the detection's own centre
    assert B.swap_row(det, 0, gt, 0, "yaw", P2)[2] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="unknown swap"):
        B.swap_row(det, 0, gt, 0, "score", P2)
    # all but yaw: the GT box with the detector's yaw
    m = B.match_all({"0": gt}, {"0": det})
    assert (m.det_row.tolist(), m.gt_row.tolist()) == ([0], [0])
    ab = B.swapped({"0": gt}, {"0": det}, m, "yaw", P2, all_but=True)["0"]
    np.testing.assert_allclose(ab.loc[0], gt.loc[0], atol=1e-9)
    np.testing.assert_allclose(ab.dims[0], gt.dims[0])
    assert ab.ry[0] == pytest.approx(0.7) and ab.score[0] == pytest.approx(0.9)


def test_budget_of_a_perfect_detector_and_of_one_depth_error():
    """Detections equal to GT score 100 with every lift 1; a 1 m depth error on every car (centre exact)
    gives depth MAE 1 in each bin and the GT-depth swap restores the perfect AP."""
    rng = np.random.default_rng(0)
    gt, exact, off = {}, {}, {}
    for f in range(30):
        z = np.array([12.0, 28.0, 45.0]) + rng.uniform(-2, 2, 3)
        loc = np.stack([np.array([-4.0, 0.0, 4.0]), np.full(3, 1.65), z], -1)
        lab = _labels(loc, np.tile([1.5, 1.6, 3.9], (3, 1)), rng.uniform(-3, 3, 3))
        gt[str(f)] = lab
        exact[str(f)] = dataclasses.replace(lab, score=np.array([0.9, 0.8, 0.7]))
        c = G.bottom_center_to_center(lab.loc, lab.dims)
        uv = G.project_rect_to_image(c, P2)[0]
        c_far = np.array([B._backproject(uv[i], c[i, 2] + 1.0, P2) for i in range(3)])
        off[str(f)] = dataclasses.replace(exact[str(f)], loc=G.center_to_bottom_center(c_far, lab.dims))
    b = B.error_budget(gt, exact, P2)
    assert b["ap3d_moderate"] == pytest.approx(100.0, abs=1e-6) and b["matched"] == 90
    assert all(v == pytest.approx(1.0) for v in b["swap_lift"].values())
    assert b["depth_mae"]["all"] == pytest.approx(0.0, abs=1e-9)
    b = B.error_budget(gt, off, P2)
    assert [b["depth_mae"][k] for k in ("0-20", "20-40", "40-inf", "all")] == pytest.approx([1.0] * 4)
    assert b["swap"]["depth"] == pytest.approx(100.0, abs=1e-6) and b["ap3d_moderate"] < 60
    assert b["swap"]["location"] == pytest.approx(100.0, abs=1e-6)
    assert b["swap"]["center"] == pytest.approx(b["ap3d_moderate"])     # the centre was already right
    assert b["all_but"]["depth"] == pytest.approx(b["ap3d_moderate"])


# ------------------------------------------------------------------------ the noise model's calibration

# the default world's val split, Car rows per 10 m bin of depth: (occlusion level 0, 1, 2, truncated)
WORLD_MIX = {(0, 10): (47, 2, 0, 32), (10, 20): (112, 10, 13, 16), (20, 30): (101, 20, 19, 1),
             (30, 40): (50, 25, 26, 0), (40, 50): (46, 9, 21, 0), (50, 60): (17, 9, 19, 0)}


def _bank(scale=8, seed=0):
    """GT cars with the default world's mix of depth, occlusion and truncation (WORLD_MIX, ``scale`` times
    over), four to a frame."""
    rng = np.random.default_rng(seed)
    z, occ, trunc = [], [], []
    for (lo, hi), (o0, o1, o2, nt) in WORLD_MIX.items():
        n = scale * (o0 + o1 + o2)
        z.append(rng.uniform(max(lo, 4), hi, n))          # the world places no car nearer than 4 m
        occ.append(rng.permutation(np.repeat([0, 1, 2], [scale * o0, scale * o1, scale * o2])))
        trunc.append(rng.permutation(np.r_[rng.uniform(0.05, 0.5, scale * nt), np.zeros(n - scale * nt)]))
    z, occ, trunc = np.concatenate(z), np.concatenate(occ), np.concatenate(trunc)
    n = len(z)
    loc = np.stack([rng.uniform(-0.3, 0.3, n) * z, np.full(n, 1.65), z], -1)
    ry = rng.uniform(-3, 3, n)
    return [_labels(loc[i:i + 4], np.tile([1.5, 1.6, 3.9], (len(ry[i:i + 4]), 1)), ry[i:i + 4], occ=occ[i:i + 4],
                    trunc=trunc[i:i + 4]) for i in range(0, n, 4)]


def _draw(frames, cfg, factor=1.0, seed=1):
    keep = dataclasses.replace(cfg, detect_prob=1.0, miss_depth_scale=1e12, fp_per_frame=0.0, min_height_px=0.0,
                               miss_occ_slope=0.0, miss_trunc_slope=0.0)
    dets = [detect_frame(g, P2, keep, np.random.default_rng([seed, i]), noise_factor=factor) for i, g in enumerate(frames)]
    z = np.concatenate([g.loc[:, 2] for g in frames])
    dz = np.concatenate([d.loc[:, 2] - g.loc[:, 2] for d, g in zip(dets, frames)])   # bottom centre z = centre z
    rel = np.concatenate([d.dims / g.dims - 1 for d, g in zip(dets, frames)])
    score = np.concatenate([d.score for d in dets])
    return z, dz, rel, score


def _centre_px_error(frames, cfg):
    """[N] pixel distance of each detection's projected 3D centre from the GT's, and [N] occlusion level."""
    keep = dataclasses.replace(cfg, detect_prob=1.0, miss_depth_scale=1e12, fp_per_frame=0.0, min_height_px=0.0,
                               miss_occ_slope=0.0, miss_trunc_slope=0.0)
    err, occ = [], []
    for i, g in enumerate(frames):
        d = detect_frame(g, P2, keep, np.random.default_rng([1, i]))
        uv_d = G.project_rect_to_image(G.bottom_center_to_center(d.loc, d.dims), P2)[0]
        uv_g = G.project_rect_to_image(G.bottom_center_to_center(g.loc, g.dims), P2)[0]
        err.append(np.linalg.norm(uv_d - uv_g, axis=-1))
        occ.append(np.where(g.truncated > 0, -1, g.occluded))
    return np.concatenate(err), np.concatenate(occ)


def test_default_noise_model_matches_the_published_figures():
    """On a bank of cars with the world's mix, the defaults' depth MAE per bin lies within +-25 % of MonoUNI
    Table 7 (GUPNet / DEVIANT) and the size errors follow KITTI's spread order l > h > w. A drifted depth,
    tail or size parameter fails here (the swap lifts are measured on whole worlds by the bench)."""
    z, dz, rel, score = _draw(_bank(), DetectorNoiseConfig())
    for (lo, hi), target in zip(B.DEPTH_BINS, B.TARGET_DEPTH_MAE):
        s = (z >= lo) & (z < hi)
        assert abs(np.abs(dz[s]).mean() / target - 1) < 0.25, (lo, hi, np.abs(dz[s]).mean(), target)
    # projected centre (MonoDLE's GT-centre lift): N(0, 3.5 px) per axis on a visible car, so the median 2D
    # error is 3.5 sqrt(2 ln 2) = 4.12 px; 1 + 1.0 * occ times that on an occluded one
    e, occ = _centre_px_error(_bank(2), DetectorNoiseConfig())
    assert 3.8 < np.median(e[occ == 0]) < 4.45 and 7.6 < np.median(e[occ == 1]) < 8.9
    med = np.median(np.abs(rel), axis=0)            # h, w, l
    assert med[2] > med[0] > med[1] > 0.01, med
    # heavier than Gaussian: the median of |error| is well below 0.674 / 0.798 of its mean
    near = (z > 10) & (z < 30)
    assert np.median(np.abs(dz[near])) / np.abs(dz[near]).mean() < 0.75
    # the score falls with the error, weakly (it knows the expected error and half the realized one): the rank
    # correlation of score with |relative depth error| on this bank is -0.381 / -0.478 / -0.526 for
    # score_error_weight 0 / 0.5 (default) / 1 (MC sd ~0.015 at 4,368 cars)
    r = np.corrcoef(np.argsort(np.argsort(score)), np.argsort(np.argsort(np.abs(dz) / z)))[0, 1]
    assert -0.505 < r < -0.45, r


def test_train_split_optimism_scales_every_error():
    """noise_factor 0.6 (the train split's) scales the depth, centre and size errors by 0.6 exactly (the same
    random draws), and the world writes the train split with it."""
    frames = _bank(1)
    cfg = dataclasses.replace(DetectorNoiseConfig(), depth_tail_prob=0.0, yaw_flip_prob=0.0, yaw_outlier_prob=0.0)
    _, dz1, rel1, _ = _draw(frames, cfg, 1.0)
    _, dz6, rel6, _ = _draw(frames, cfg, 0.6)
    np.testing.assert_allclose(np.log1p(rel6), 0.6 * np.log1p(rel1), atol=1e-9)
    np.testing.assert_allclose(dz6, 0.6 * dz1, atol=1e-9)          # z' - z: the same draw, 0.6x
    assert DetectorNoiseConfig().train_noise_factor < 1


# ------------------------------------------------------------------- the detections keyed apart

@pytest.fixture(scope="module")
def small_world(tmp_path_factory):
    from neurocs.synth import generate_world
    cfg = SynthConfig(frames=4, workers=1, cars_min=3, cars_max=5)
    root = tmp_path_factory.mktemp("detworld") / "w"
    generate_world(cfg, root, progress=False)
    return cfg, root


def test_another_detector_writes_beside_the_world_and_leaves_it_byte_identical(small_world):
    cfg, root = small_world
    files = {p: p.read_bytes() for p in root.rglob("*") if p.is_file() and "detections" not in p.parts[len(root.parts)]}
    own = json.loads((root / "detections" / "detector.json").read_text())
    assert own["identity"] == detector_identity(cfg)
    assert ensure_detections(cfg, root) == root / "detections"          # the world's own
    other = dataclasses.replace(cfg, detector=dataclasses.replace(cfg.detector, center_px_std=9.0))
    d = ensure_detections(other, root)
    assert d == root / f"detections-{detector_identity(other)}" and (d / "detector.json").is_file()
    ids = K.read_split(root / "ImageSets" / "val.txt")
    a = [K.read_label(root / "detections" / "val" / f"{f}.txt", result=True) for f in ids]
    b = [K.read_label(d / "val" / f"{f}.txt", result=True) for f in ids]
    assert any(len(x) and len(y) and not np.allclose(x.loc, y.loc) for x, y in zip(a, b) if len(x) == len(y))
    assert {p: p.read_bytes() for p in files} == files                   # images, labels, exact NOCS untouched
    mtime = (d / "detector.json").stat().st_mtime_ns
    assert ensure_detections(other, root) == d and (d / "detector.json").stat().st_mtime_ns == mtime   # reused
    # a folder without its detector.json (a killed simulation) is never trusted: it is simulated again
    (d / "detector.json").unlink()
    assert ensure_detections(other, root) == d and (d / "detector.json").is_file()
    assert not list(root.glob(".detections-*"))


def test_a_new_detector_changes_only_the_keys_of_stages_that_read_detections():
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import detections_identity, discover_stages, stage_keys
    cfg = load_config(None, [])
    other = load_config(None, ["synth.detector.center_px_std=9.0"])
    stages = discover_stages()
    assert detections_identity(cfg) != detections_identity(other)
    from neurocs.synth import world_identity
    assert world_identity(cfg.synth) == world_identity(other.synth)
    k1 = stage_keys(cfg, stages, world_identity(cfg.synth), detections_identity(cfg))
    k2 = stage_keys(other, stages, world_identity(other.synth), detections_identity(other))
    changed = {n for n in stages if k1[n] != k2[n]}
    assert changed == {n for n, s in stages.items() if s.reads_detections} == {"stage4_localize"}
    # a folder given by the user: its fingerprint is the detections' identity, again only in stage 4's key
    user = load_config(None, [f"dataset.detections={Path(__file__).parent}"])
    assert detections_identity(user) not in ("", detections_identity(cfg))
    k3 = stage_keys(user, stages, world_identity(user.synth), detections_identity(user))
    assert {n for n in stages if k3[n] != k1[n]} == {"stage4_localize"}
