"""Stage 3 (the crop NOCS student): crops, flips, backbone, TTA, score head, training, artifact round trip.

Label files here are built from the exact analytic box world of tests/box_world.py (no stage 2).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from box_world import BoxCar, p2_for, render_uv, write_label_h5, write_world
from neurocs import geometry as geo
from neurocs.run.config import ConfigError, load_config
from neurocs.data.dataset import crop_pixel_centres, crop_window
from neurocs.run.pipeline import DataSource, StageContext
from neurocs.geometry.pnp import jacobian_wrt_t, solve_pnp_4dof
from stage3_student.data import (CropParams, ImageCache, LabelSet, collate, flip_box, flip_p2, flip_window,
                                 make_sample)
from stage3_student.losses import crop_correspondences, pnp_on_batch
from stage3_student.model import (Student, StudentPrediction, jacobian_map, load_pretrained_backbone, load_student,
                                  resnet)

torch.set_num_threads(2)


# ------------------------------------------------------------------------------------------- helpers

def _plain_render(P2, cars, W, H):
    """Image of the cars on a flat grey background without noise (exactly mirror-symmetric scenes)."""
    uv = np.stack(np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64)), -1)
    nocs, ids, shade = render_uv(uv, P2, cars)
    img = np.full((H, W, 3), 0.4)
    for k, c in enumerate(cars):
        m = ids == k + 1
        img[m] = c.colour[None] * shade[m][:, None]
    return (img * 255).round().astype(np.uint8), ids


def _label_set(P2, cars, bbox_edges, row=0, map_size=48, enlarge=1.1) -> LabelSet:
    """In-memory exact LabelSet of one car: maps rendered at the pixel centres of crop_window(bbox)."""
    win = np.array(crop_window(bbox_edges, enlarge))
    nocs, ids, _ = render_uv(crop_pixel_centres(win, (map_size, map_size)), P2, cars)
    m = ids == row + 1
    c = cars[row]
    return LabelSet(path=Path("mem"), frame_id=np.array(["000000"]), row=np.array([row]), window=win[None],
                    box=np.concatenate([c.dims, c.loc, [c.ry]])[None], bbox=np.asarray(bbox_edges, float)[None],
                    P2=P2[None], nocs=np.where(m[..., None], nocs, 0).astype(np.float16)[None],
                    mask=m.astype(np.uint8)[None])


@pytest.fixture(scope="module")
def box_world(tmp_path_factory):
    """KITTI-layout analytic world (8 train + 3 val frames) with exact label files for both splits."""
    root = tmp_path_factory.mktemp("boxworld")
    world = write_world(root, 11, cars_per_frame=3, width=320, height=128, seed=3, val_frames=3)
    fids = sorted(world)
    lab = root / "labels"
    lab.mkdir()
    n_tr = write_label_h5(lab / "labels_train.h5", root, world, fids[:8], "train", map_size=48)
    n_va = write_label_h5(lab / "labels_val.h5", root, world, fids[8:], "val", map_size=48)
    assert n_tr >= 16 and n_va >= 4
    return root, world, lab


# ------------------------------------------------------------------------------------------- flips

def test_flip_matches_mirrored_symmetric_car():
    """A flipped crop of a (z-symmetric) box car at ry must equal the unflipped crop of the mirrored car at
    (-x, y, z), pi - ry seen by the mirrored camera: image, mask, NOCS (o_z negated), window, P2 and box —
    and the PnP on the flipped sample's exact NOCS must recover the flipped box."""
    W, H = 320, 128
    P2 = p2_for(W, H, 220.0)
    car = BoxCar(np.array([1.5, 1.7, 4.2]), np.array([2.1, 1.65, 11.0]), 0.7, np.array([0.8, 0.3, 0.5]))
    img_a, ids_a = _plain_render(P2, [car], W, H)
    P2b = flip_p2(P2, W)
    car_b = BoxCar(car.dims, car.loc * np.array([-1, 1, 1]), float(geo.flip_ry_horizontal(car.ry)), car.colour)
    img_b, _ = _plain_render(P2b, [car_b], W, H)
    # the mirrored world renders to the mirrored image (flip_p2 and the mirrored car are right)
    assert np.abs(img_b.astype(int) - img_a[:, ::-1].astype(int)).max() <= 1
    vv, uu = np.nonzero(ids_a == 1)
    bb_a = np.array([uu.min(), vv.min(), uu.max() + 1.0, vv.max() + 1.0])          # pixel-edge box
    bb_b = np.array([W - bb_a[2], bb_a[1], W - bb_a[0], bb_a[3]])
    la, lb = _label_set(P2, [car], bb_a), _label_set(P2b, [car_b], bb_b)
    params = CropParams(crop_size=32, enlarge=1.1)
    sa = make_sample(img_a, la, 0, params, None, flip=True)
    sb = make_sample(img_b, lb, 0, params, None, flip=False)
    assert sa["flipped"] and not sb["flipped"]
    np.testing.assert_array_equal(sa["window"], sb["window"])
    np.testing.assert_allclose(sa["P2"], sb["P2"], atol=1e-9)
    np.testing.assert_allclose(sa["box"], sb["box"], atol=1e-9)
    assert np.abs(sa["crop"] - sb["crop"]).max() <= 2 / 255
    np.testing.assert_allclose(sa["mask"], sb["mask"], atol=1e-6)
    v = sa["nocs_valid"] & sb["nocs_valid"]
    assert v.sum() > 200
    err = np.abs(sa["nocs"] - sb["nocs"])[v].max()
    assert err < 2e-3, f"flipped NOCS differs from the mirrored car's by {err}"
    # without negating o_z the lateral axis would be wrong (the test can fail)
    assert np.abs(sa["nocs"][..., 2] + sb["nocs"][..., 2])[v].mean() > 0.05
    # geometry: PnP on the flipped sample's exact NOCS recovers (-x, y, z), pi - ry in the mirrored camera
    p, b = crop_correspondences(sa["window"][None], sa["P2"][None], 32)
    lhw = geo.dims_hwl_to_lhw(car.dims)
    x = torch.from_numpy(sa["nocs"].reshape(1, -1, 3).astype(np.float64) * lhw)
    m = torch.from_numpy(sa["nocs_valid"].reshape(1, -1).copy())
    # only pixels whose mask is exactly 1 carry un-blended NOCS
    m &= torch.from_numpy((sa["mask"].reshape(1, -1) > 0.999))
    res = solve_pnp_4dof(x, torch.from_numpy(p.reshape(1, -1, 2)), torch.ones(1, 32 * 32), torch.from_numpy(b), m,
                         generator=torch.Generator().manual_seed(0))
    centre_b = geo.bottom_center_to_center(car_b.loc, car.dims)
    assert np.abs(res.t[0].numpy() - centre_b).max() < 0.05
    assert abs(float(geo.wrap_angle(res.yaw[0].item() - car_b.ry))) < 0.02


def test_flip_helpers_are_involutions():
    P2 = p2_for(320, 128, 220.0)
    np.testing.assert_allclose(flip_p2(flip_p2(P2, 320), 320), P2, atol=1e-12)
    _, b = geo.split_p2(P2)
    _, b2 = geo.split_p2(flip_p2(P2, 320))
    np.testing.assert_allclose(b2, b * [-1, 1, 1], atol=1e-12)
    w = np.array([10, 5, 60, 40])
    np.testing.assert_array_equal(flip_window(flip_window(w, 320), 320), w)
    box = np.array([1.5, 1.7, 4.0, 2.0, 1.65, 12.0, 0.3])
    np.testing.assert_allclose(flip_box(flip_box(box)), box, atol=1e-12)


# ------------------------------------------------------------------------------------------- crops

def test_label_map_resampled_into_jittered_window_equals_exact_crop():
    """The HDF5 map (over the 1.1-enlarged GT window) resampled into a jittered crop window agrees with the
    exact NOCS rendered directly at that crop's pixel centres (box faces are linear in NOCS, so bilinear
    resampling is exact inside a face; only silhouette / face-edge pixels differ)."""
    W, H = 320, 128
    P2 = p2_for(W, H, 220.0)
    car = BoxCar(np.array([1.5, 1.7, 4.2]), np.array([-1.3, 1.65, 9.0]), -0.4, np.array([0.5, 0.5, 0.9]))
    img, ids = _plain_render(P2, [car], W, H)
    vv, uu = np.nonzero(ids == 1)
    la = _label_set(P2, [car], [uu.min(), vv.min(), uu.max() + 1.0, vv.max() + 1.0], map_size=64)
    params = CropParams(crop_size=48, enlarge=1.0, jitter_pos=0.1, jitter_scale=0.15)
    meds = []
    for seed in range(4):
        s = make_sample(img, la, 0, params, np.random.default_rng(seed), flip=False)
        exact, eids, _ = render_uv(crop_pixel_centres(s["window"], (48, 48)), P2, [car])
        em = eids == 1
        both = em & s["nocs_valid"]
        assert (em ^ s["nocs_valid"]).sum() <= 0.08 * em.sum(), "resampled mask disagrees with the exact one"
        e = np.abs(s["nocs"] - exact).max(-1)[both]
        meds.append(np.median(e))
        assert np.median(e) < 1e-3 and np.percentile(e, 75) < 4e-3, (np.median(e), np.percentile(e, 75))
        # a half-pixel error of the crop transform would be detected: shift the exact sampling by 0.5 px
        ex2, _, _ = render_uv(crop_pixel_centres(s["window"], (48, 48)) + 0.5, P2, [car])
        assert np.median(np.abs(s["nocs"] - ex2).max(-1)[both]) > 2e-3
    assert len(meds) == 4


def test_amodal_target_is_the_visible_mask_plus_the_label_and_nocs_there_is_the_targets_own():
    """stage3.mask_target = amodal: a car over a fifth hidden by a nearer one. Its label (rendered alone, as the NeRF
    renders through its box) covers the hidden half; the visible target keeps the GT visible mask and the
    label inside it, the amodal target takes the label's silhouette and the car's own NOCS behind the occluder."""
    W, H = 320, 128
    P2 = p2_for(W, H, 220.0)
    far = BoxCar(np.array([1.5, 1.7, 4.2]), np.array([0.0, 1.65, 16.0]), 0.3, np.array([0.5, 0.5, 0.9]))
    near = BoxCar(np.array([1.5, 1.7, 4.2]), np.array([-1.4, 1.65, 9.0]), 1.5, np.array([0.9, 0.4, 0.3]))
    img, ids = _plain_render(P2, [far, near], W, H)
    _, alone = _plain_render(P2, [far], W, H)
    vv, uu = np.nonzero(alone == 1)
    bbox = [uu.min(), vv.min(), uu.max() + 1.0, vv.max() + 1.0]
    S, enl = 48, 1.1
    win = np.array(crop_window(bbox, enl))
    uv = crop_pixel_centres(win, (S, S))
    own, own_ids, _ = render_uv(uv, P2, [far])                 # the label: the car alone, through its box
    _, vis_ids, _ = render_uv(uv, P2, [far, near])
    silhouette, visible = own_ids == 1, vis_ids == 1
    hidden = silhouette & ~visible
    assert hidden.sum() > 0.2 * silhouette.sum() and visible.sum() > 0.2 * silhouette.sum()
    la = LabelSet(path=Path("mem"), frame_id=np.array(["000000"]), row=np.array([0]), window=win[None],
                  box=np.concatenate([far.dims, far.loc, [far.ry]])[None], bbox=np.asarray(bbox, float)[None],
                  P2=P2[None], nocs=np.where(silhouette[..., None], own, 0).astype(np.float16)[None],
                  mask=visible.astype(np.uint8)[None], labelled=silhouette[None])
    vis_s = make_sample(img, la, 0, CropParams(crop_size=S, enlarge=enl), None)
    amo_s = make_sample(img, la, 0, CropParams(crop_size=S, enlarge=enl, mask_target="amodal"), None)
    np.testing.assert_array_equal(vis_s["mask"] > 0.5, visible)
    np.testing.assert_array_equal(vis_s["nocs_valid"], visible)
    np.testing.assert_array_equal(amo_s["mask"] > 0.5, silhouette)
    np.testing.assert_array_equal(amo_s["nocs_valid"], silhouette)
    assert np.abs(amo_s["nocs"][hidden] - own[hidden]).max() < 2e-3          # float16 storage
    assert np.abs(amo_s["nocs"][visible] - vis_s["nocs"][visible]).max() == 0
    # without a labelled map (the exact sets of a visible student) the amodal target is the mask itself
    plain = dataclasses.replace(la, labelled=None)
    np.testing.assert_array_equal(make_sample(img, plain, 0, CropParams(crop_size=S, enlarge=enl, mask_target="amodal"), None)["mask"],
                                  vis_s["mask"])
    assert CropParams.from_config(load_config(None, ["stage3.mask_target=amodal"]).stage3, False).mask_target == "amodal"
    # amodal_occluded: the amodal target only where the label calls the car occluded or truncated; a car it
    # calls fully visible keeps the visible target (its amodal mask is its visible mask)
    gated = CropParams.from_config(load_config(None, ["stage3.mask_target=amodal_occluded",
                                                      f"stage3.crop_size={S}", f"stage3.enlarge={enl}"]).stage3, False)
    assert gated.mask_target == "amodal_occluded"
    # both amodal targets are validated on the exact amodal mask (driver / bench build the exact set by this)
    from stage3_student.data import amodal_target
    assert [amodal_target(t) for t in ("visible", "amodal", "amodal_occluded")] == [False, True, True]
    for occ, trunc, want in ((1, 0.0, amo_s), (0, 0.3, amo_s), (0, 0.0, vis_s)):
        got = make_sample(img, dataclasses.replace(la, occluded=np.array([occ]), truncated=np.array([trunc])), 0, gated, None)
        np.testing.assert_array_equal(got["mask"], want["mask"])
        np.testing.assert_array_equal(got["nocs_valid"], want["nocs_valid"])
        np.testing.assert_array_equal(got["nocs"], want["nocs"])
    with pytest.raises(ValueError, match="mem: this label set carries no occlusion"):
        make_sample(img, la, 0, gated, None)
    with pytest.raises(ConfigError, match="stage3.mask_target: 'full' is not one of"):
        load_config(None, ["stage3.mask_target=full"])


def test_mask_context_zeroes_outside_box():
    img = np.full((100, 200, 3), 200, np.uint8)
    m = Student(crop_size=32, enlarge=2.0, mask_context=True)
    crops, wins = m.make_crops(img, np.array([[50.0, 30.0, 90.0, 60.0]]))
    uv = crop_pixel_centres(wins[0], (32, 32))
    inside = (uv[..., 0] >= 50) & (uv[..., 0] <= 90) & (uv[..., 1] >= 30) & (uv[..., 1] <= 60)
    c = crops[0].permute(1, 2, 0).numpy()
    assert inside.sum() > 50 and (~inside).sum() > 50
    assert np.all(c[~inside] == 0) and np.allclose(c[inside], 200 / 255)


def test_box_context_hand_computed_channels():
    from stage3_student.model import box_context
    # window = the box itself (20 x 10 px over a 20 x 10 crop: one pixel per crop pixel, centres at +0.5)
    box = np.array([0.0, 0.0, 20.0, 10.0])
    win = (0, 0, 20, 10)
    others = np.array([[10.0, 5.0, 30.0, 15.0],     # bottom 15 > 10: in front; covers u >= 10, v >= 5
                       [-5.0, -5.0, 4.0, 8.0],       # bottom 8 <= 10: behind; covers u <= 4, v <= 8
                       [0.5, 0.0, 20.0, 10.5]])      # IoU 0.93 with the box: the same object, left out
    c = box_context(win, box, others, 20)            # S x S = 20 x 20 (stretched: v centres at 0.25 + 0.5 k)
    uv = crop_pixel_centres(win, (20, 20))
    u, v = uv[..., 0], uv[..., 1]
    assert c.shape == (20, 20, 2) and c.dtype == np.float32
    np.testing.assert_array_equal(c[..., 0], ((u >= 10) & (v >= 5)).astype(np.float32))
    np.testing.assert_array_equal(c[..., 1], ((u <= 4) & (v <= 8)).astype(np.float32))
    assert c[..., 0].sum() > 0 and c[..., 1].sum() > 0
    assert not box_context(win, box, np.zeros((0, 4)), 20).any()


def test_box_context_same_at_train_and_test_and_mirrored_with_the_flip():
    # the training sample (GT boxes of the frame's other instances) and the test-time crop (the frame's
    # boxes passed together to make_crops) carry the same context channels; a flipped sample mirrors them
    from stage3_student.model import BOX_CONTEXT_CHANNELS
    H, W, n = 80, 160, 3
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    bbox = np.array([[10.0, 20.0, 70.0, 60.0], [50.0, 30.0, 120.0, 75.0], [100.0, 10.0, 150.0, 40.0]])
    ls = LabelSet(path=Path("mem"), frame_id=np.array(["000000"] * n), row=np.arange(n),
                  window=np.array([crop_window(b, 1.0) for b in bbox]), box=np.tile([1.5, 1.6, 4.0, 0, 1, 10, 0.0], (n, 1)),
                  bbox=bbox, P2=np.tile(p2_for(W, H, 100.0)[None], (n, 1, 1)), nocs=np.zeros((n, 8, 8, 3), np.float16),
                  mask=np.ones((n, 8, 8), np.uint8))
    params = CropParams(crop_size=32, box_context=True)
    m = Student(crop_size=32, box_context=True, bf16=False)
    crops, _ = m.make_crops(img, bbox)
    assert m.in_channels == 3 + BOX_CONTEXT_CHANNELS and crops.shape == (n, 5, 32, 32)
    for i in range(n):
        s = make_sample(img, ls, i, params, None)
        np.testing.assert_allclose(s["crop"][..., :3].transpose(2, 0, 1), crops[i, :3].numpy(), atol=1e-6)
        np.testing.assert_array_equal(s["crop"][..., 3:].transpose(2, 0, 1), crops[i, 3:].numpy())
        f = make_sample(img, ls, i, params, None, flip=True)
        np.testing.assert_array_equal(f["crop"][..., 3:], s["crop"][:, ::-1, 3:])
    # box 1 (bottom 75) is in front of box 0 (bottom 60), box 0 behind box 1
    assert crops[0, 3].sum() > 0 and crops[0, 4].sum() == 0 and crops[1, 4].sum() > 0 and crops[1, 3].sum() == 0
    # the network takes 5 channels (normalization only on RGB), rejects 3, and round-trips its kwargs
    assert m(crops).nocs.shape == (n, 32, 32, 3)
    with pytest.raises(ValueError, match=r"\[B, 5, S, S\]"):
        m(crops[:, :3])
    assert Student(**m.kwargs).backbone.conv1.weight.shape[1] == 5 and "box_context" not in Student(crop_size=32).kwargs


def test_other_boxes_are_the_frames_other_instances():
    # interleaved frames: the indexed lookup equals the obvious scan
    n = 9
    frame = np.array(["000003", "000001", "000003", "000002", "000001", "000003", "000002", "000007", "000001"])
    bbox = np.arange(n * 4, dtype=np.float64).reshape(n, 4)
    ls = LabelSet(path=None, frame_id=frame, row=np.arange(n), window=np.zeros((n, 4)), box=np.zeros((n, 7)),
                  bbox=bbox, P2=np.zeros((n, 3, 4)), nocs=np.zeros((n, 2, 2, 3), np.float16),
                  mask=np.zeros((n, 2, 2), np.uint8))
    for i in range(n):
        want = bbox[[j for j in range(n) if frame[j] == frame[i] and j != i]]
        np.testing.assert_array_equal(ls.other_boxes(i), want.reshape(-1, 4))
    assert ls.other_boxes(7).shape == (0, 4)


def test_pretrained_rgb_stem_loads_into_a_box_context_stem(tmp_path):
    src = resnet("resnet18")
    torch.save(src.state_dict(), tmp_path / "r18.pth")
    m = Student(crop_size=32, box_context=True, bf16=False)
    load_pretrained_backbone(m.backbone, tmp_path / "r18.pth")
    w = m.backbone.conv1.weight.detach()
    assert torch.equal(w[:, :3], src.conv1.weight) and not w[:, 3:].any()


# ------------------------------------------------------------------------------------------- backbone

@pytest.mark.parametrize("name,params,chans", [
    # torchvision parameter counts minus the fc layer (512*1000+1000 resp. 2048*1000+1000)
    ("resnet18", 11_689_512 - 513_000, (64, 64, 128, 256, 512)),
    ("resnet34", 21_797_672 - 513_000, (64, 64, 128, 256, 512)),
    ("resnet50", 25_557_032 - 2_049_000, (64, 256, 512, 1024, 2048)),
])
def test_resnet_shapes_and_torchvision_names(name, params, chans):
    net = resnet(name)
    assert sum(p.numel() for p in net.parameters()) == params
    feats = net(torch.zeros(2, 3, 64, 64))
    assert [tuple(f.shape) for f in feats] == [(2, c, 64 // s, 64 // s) for c, s in zip(chans, (2, 4, 8, 16, 32))]
    keys = set(net.state_dict())
    for k in ("conv1.weight", "bn1.running_mean", "layer1.0.conv1.weight", "layer2.0.downsample.0.weight",
              "layer2.0.downsample.1.running_var", "layer4.1.bn2.bias"):
        assert k in keys, k
    if name == "resnet50":
        assert "layer3.5.conv3.weight" in keys and "layer1.0.downsample.0.weight" in keys
    assert not any(k.startswith("fc.") for k in keys)


def test_resnet10_and_narrow_widths_scale_channels_and_parameters():
    # resnet10: one BasicBlock per stage; width w: stage channels (w, w, 2w, 4w, 8w); a conv's weights scale
    # with width^2, so half the width holds about a quarter of the parameters
    r10 = resnet("resnet10")
    assert [len(getattr(r10, f"layer{i}")) for i in range(1, 5)] == [1, 1, 1, 1]
    n18, n18_32 = (sum(p.numel() for p in resnet("resnet18", w).parameters()) for w in (64, 32))
    assert 0.24 < n18_32 / n18 < 0.26
    net = resnet("resnet18", 16)
    feats = net(torch.zeros(1, 3, 64, 64))
    assert [f.shape[1] for f in feats] == [16, 16, 32, 64, 128] and net.channels == (16, 16, 32, 64, 128)
    with pytest.raises(ValueError, match="width"):
        resnet("resnet18", 4)
    m = Student(backbone="resnet10", crop_size=32, backbone_width=16, bf16=False)
    assert m.kwargs["backbone_width"] == 16 and "backbone_width" not in Student(crop_size=32, bf16=False).kwargs
    assert Student(**m.kwargs).state_dict().keys() == m.state_dict().keys()
    # three stages: no layer4, the deepest features at stride 16, crops a multiple of 16
    r3 = resnet("resnet18", 32, stages=3)
    assert not hasattr(r3, "layer4") and r3.channels == (32, 32, 64, 128)
    assert [tuple(f.shape[1:]) for f in r3(torch.zeros(1, 3, 48, 48))] == [(32, 24, 24), (32, 12, 12), (64, 6, 6), (128, 3, 3)]
    s3 = Student(crop_size=48, backbone_width=32, backbone_stages=3, bf16=False)
    assert s3(torch.rand(2, 3, 48, 48)).nocs.shape == (2, 48, 48, 3)
    with pytest.raises(ValueError, match="multiple of 32"):
        Student(crop_size=48, bf16=False)


def test_pretrained_needs_torchvision_width(tmp_path):
    from stage3_student.driver import build_student
    sec = dataclasses.replace(load_config(None, []).stage3, pretrained=str(tmp_path / "w.pth"), backbone_width=32)
    with pytest.raises(ValueError, match="backbone_width"):
        build_student(sec)


def test_fused_optimizer_takes_the_same_steps_as_the_loop():
    from stage3_student.driver import make_optimizer
    sec = load_config(None, ["stage3.lr=0.01", "stage3.weight_decay=0.1"]).stage3
    torch.manual_seed(0)
    a, b = torch.nn.Linear(6, 3), torch.nn.Linear(6, 3)
    b.load_state_dict(a.state_dict())
    oa, ob = make_optimizer(a, sec), torch.optim.AdamW(b.parameters(), lr=0.01, weight_decay=0.1, foreach=False)
    for k in range(5):
        x = torch.randn(4, 6, generator=torch.Generator().manual_seed(k))
        for m, o in ((a, oa), (b, ob)):
            o.zero_grad()
            m(x).square().sum().backward()
            o.step()
    for pa, pb in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6)


def test_weight_average_is_the_hand_computed_ema():
    from stage3_student.driver import weight_average
    sec = load_config(None, ["stage3.ema_decay=0.5"]).stage3
    m = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        m.weight.fill_(1.0)
    ema = weight_average(m, sec)
    seen = []
    for v in (1.0, 3.0, 5.0):                 # the first update copies, then e <- 0.5 e + 0.5 w
        with torch.no_grad():
            m.weight.fill_(v)
        ema.update_parameters(m)
        seen.append(float(ema.module.weight.detach()))
    assert seen == [1.0, 2.0, 3.5]
    assert weight_average(m, load_config(None, []).stage3) is None
    with pytest.raises(ValueError, match="ema_decay"):
        weight_average(m, load_config(None, ["stage3.ema_decay=1.5"]).stage3)


def test_pretrained_loading_reports_missing(tmp_path):
    src = resnet("resnet18")
    sd = {k: v.clone() for k, v in src.state_dict().items()}
    sd["fc.weight"] = torch.zeros(1000, 512)
    sd["fc.bias"] = torch.zeros(1000)
    torch.save(sd, tmp_path / "r18.pth")
    dst = resnet("resnet18")
    missing, unexpected = load_pretrained_backbone(dst, tmp_path / "r18.pth")
    assert missing == [] and unexpected == []
    assert torch.equal(dst.layer3[1].conv2.weight, src.layer3[1].conv2.weight)
    del sd["layer4.1.conv2.weight"]
    torch.save(sd, tmp_path / "r18b.pth")
    with pytest.warns(UserWarning, match="missing"):
        missing, _ = load_pretrained_backbone(resnet("resnet18"), tmp_path / "r18b.pth")
    assert missing == ["layer4.1.conv2.weight"]
    torch.save({"foo": torch.zeros(2)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="none of its"):
        load_pretrained_backbone(resnet("resnet18"), tmp_path / "bad.pth")


# ------------------------------------------------------------------------------------------- TTA

class _EquivariantStudent(Student):
    """Exactly flip-equivariant by construction: fg, o_x, o_y, log_sigma from a conv with horizontally
    symmetric kernels (out(flip x) = flip out(x)); o_z = h(x) - flip(h(flip x)), which is antisymmetric."""

    def __init__(self):
        super().__init__(crop_size=32, bf16=False)
        g = torch.Generator().manual_seed(0)
        self.k_sym = torch.randn(4, 3, 5, 5, generator=g)
        self.k_sym = 0.5 * (self.k_sym + self.k_sym.flip(-1))
        self.k_any = torch.randn(1, 3, 5, 5, generator=g)

    def raw_maps(self, crops):
        a = F.conv2d(crops, self.k_sym, padding=2)
        h = F.conv2d(crops, self.k_any, padding=2)
        oz = h - F.conv2d(crops.flip(3), self.k_any, padding=2).flip(3)
        nocs = 0.5 * torch.tanh(torch.stack([a[:, 1], a[:, 2], oz[:, 0]], -1))
        feat = F.avg_pool2d(crops.mean(1, keepdim=True).expand(-1, 64, -1, -1), 2)
        return a[:, 0], nocs, a[:, 3].clamp(-7, 3), feat, None


def test_tta_is_identity_for_an_equivariant_model():
    m = _EquivariantStudent().eval()
    x = torch.rand(3, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    p0, p1 = m.predict(x, tta_flip=False), m.predict(x, tta_flip=True)
    for k in ("fg_prob", "nocs", "log_sigma", "weight"):
        torch.testing.assert_close(getattr(p1, k), getattr(p0, k), atol=1e-5, rtol=1e-5)
    assert p0.nocs[..., 2].abs().max() > 0.05      # o_z is not trivially zero


def test_tta_averages_the_mapped_back_flip():
    torch.manual_seed(0)
    m = Student(crop_size=32, bf16=False).eval()
    x = torch.rand(2, 3, 32, 32)
    p, q, t = m.predict(x, False), m.predict(x.flip(3), False), m.predict(x, True)
    qz = q.nocs.flip(2) * torch.tensor([1.0, 1.0, -1.0])
    torch.testing.assert_close(t.nocs, 0.5 * (p.nocs + qz))
    torch.testing.assert_close(t.fg_prob, 0.5 * (p.fg_prob + q.fg_prob.flip(2)))
    assert (t.nocs - p.nocs).abs().max() > 1e-4     # a random model is not equivariant: TTA changes things
    fg = t.fg_prob > 0.5
    if fg.any(-1).any(-1).all():
        torch.testing.assert_close((t.weight * fg).flatten(1).sum(1) / fg.flatten(1).sum(1), torch.ones(2))


# ------------------------------------------------------------------------------------------- score head

def test_score_head_gets_no_gradient_into_nocs_and_jacobian():
    torch.manual_seed(0)
    m = Student(crop_size=32, bf16=False)
    x = torch.rand(2, 3, 32, 32)
    pred = m(x)
    nocs = pred.nocs.detach().clone().requires_grad_(True)
    jac = torch.rand(2, 4, 32, 32, requires_grad=True)
    p2 = dataclasses.replace(pred, nocs=nocs)
    m.zero_grad()
    s = m.predict_iou(p2, jac)
    assert s.shape == (2,) and bool(((s >= 0) & (s <= 1)).all())
    s.sum().backward()
    assert nocs.grad is None and jac.grad is None
    # through the model's own prediction: the score loss reaches the features / backbone, but not the
    # NOCS, mask and uncertainty output rows of the last head layer
    m.zero_grad()
    pred = m(x)
    m.predict_iou(pred, torch.rand(2, 4, 32, 32)).sum().backward()
    w = m.head[-1].weight.grad
    assert w is None or float(w.abs().sum()) == 0.0
    assert float(m.backbone.conv1.weight.grad.abs().sum()) > 0   # (residual branches start at 0: zero-init BN)


def test_jacobian_map_hand_checked_pixel():
    # o = (0.25, -0.1, 0.2), size (l, h, w) = (4, 1.5, 2) -> x = (1, -0.15, 0.4); yaw 0; t = (1, 1.5, 10);
    # b = (0.06, 0, 0): X = 2.06, Y = 1.35, Z = 10.4 ->
    # du/dtx = 1/Z = 0.0961538, du/dtz = -X/Z^2 = -0.0190459, dv/dty = 0.0961538, dv/dtz = -Y/Z^2 = -0.0124815
    nocs = torch.zeros(1, 4, 4, 3, dtype=torch.float64)
    nocs[0, 2, 1] = torch.tensor([0.25, -0.1, 0.2])
    J = jacobian_map(nocs, torch.tensor([[4.0, 1.5, 2.0]], dtype=torch.float64), torch.zeros(1, dtype=torch.float64),
                     torch.tensor([[1.0, 1.5, 10.0]], dtype=torch.float64), torch.tensor([0.06, 0.0, 0.0]))
    assert J.shape == (1, 4, 4, 4)
    np.testing.assert_allclose(J[0, :, 2, 1].numpy(), [0.0961538, -0.0190459, 0.0961538, -0.0124815], atol=2e-7)
    # every pixel, at a non-zero yaw: the four non-zero entries of neurocs.geometry.pnp.jacobian_wrt_t
    g = torch.Generator().manual_seed(0)
    nocs = torch.rand(2, 8, 8, 3, generator=g, dtype=torch.float64) - 0.5
    size = torch.tensor([[4.0, 1.5, 1.8], [3.8, 1.6, 1.7]], dtype=torch.float64)
    yaw, t, b = torch.tensor([0.7, -2.0], dtype=torch.float64), torch.tensor([[2.0, 1.0, 15.0], [-3.0, 0.8, 25.0]], dtype=torch.float64), torch.tensor([0.06, 0.0, 0.003])
    J = jacobian_map(nocs, size, yaw, t, b)
    Jr = jacobian_wrt_t(nocs.reshape(2, 64, 3) * size[:, None], yaw, t, b.double())
    torch.testing.assert_close(J[:, 0].reshape(2, 64), Jr[..., 0, 0])
    torch.testing.assert_close(J[:, 1].reshape(2, 64), Jr[..., 0, 2])
    torch.testing.assert_close(J[:, 2].reshape(2, 64), Jr[..., 1, 1])
    torch.testing.assert_close(J[:, 3].reshape(2, 64), Jr[..., 1, 2])
    assert float(Jr[..., 0, 1].abs().max()) == 0 and float(Jr[..., 1, 0].abs().max()) == 0


def test_label_set_load_reads_occlusion_levels(box_world, tmp_path):
    """LabelSet.load carries the label file's occlusion / truncation levels (stage3.mask_target =
    amodal_occluded gates on them), through subset too."""
    import shutil
    import h5py
    _, _, lab = box_world
    path = tmp_path / "labels_train.h5"
    shutil.copy(lab / "labels_train.h5", path)
    with h5py.File(path, "r+") as f:
        f["occluded"][0] = 2
        f["truncated"][1] = 0.4
    L = LabelSet.load(path)
    assert len(L) > 2 and L.occluded.dtype == np.int64 and L.truncated.dtype == np.float64
    assert [L.hidden(i) for i in range(3)] == [True, True, False]
    sub = L.subset([2, 0])
    assert [sub.hidden(i) for i in range(2)] == [False, True]


def test_pnp_on_batch_with_exact_nocs_gives_high_iou(box_world):
    """The PnP inside training, fed the exact NOCS (as a perfect prediction) of augmented (jittered,
    flipped) samples, recovers the boxes: IoU near 1 without size noise."""
    root, _, lab = box_world
    L = LabelSet.load(lab / "labels_train.h5")
    imgs = ImageCache(root / "training" / "image_2", L.frame_id)
    params = CropParams(crop_size=32, enlarge=1.0, jitter_pos=0.08, jitter_scale=0.1, flip_aug=True)
    rng = np.random.default_rng(0)
    big = np.argsort(L.bbox[:, 3] - L.bbox[:, 1])[-6:]
    samples = [make_sample(imgs[L.frame_id[i]], L, i, params, rng, flip=bool(k % 2)) for k, i in enumerate(big)]
    b = collate(samples)
    solid = b.mask > 0.999
    pred = StudentPrediction(fg_prob=solid.float(), nocs=b.nocs, weight=solid.float(), log_sigma=torch.zeros_like(b.mask),
                             features=torch.zeros(len(b), 1, 16, 16))
    tg = pnp_on_batch(pred, b, 0.0, rng, generator=torch.Generator().manual_seed(0))
    assert tg.iou.shape == (6,) and tg.jac_map.shape == (6, 4, 32, 32)
    assert float(tg.iou.min()) > 0.8, tg.iou


# ------------------------------------------------------------------------------------------- training

def _cfg(tmp_path, *extra):
    return load_config(None, [f"run.runs_dir={tmp_path / 'runs'}", "run.device=cpu", "run.progress=false",
                              "stage3.crop_size=32", "stage3.batch_size=8", "stage3.decoder_channels=32",
                              "stage3.score_channels=32", "stage3.bf16=false", *extra])


def test_tiny_training_reduces_the_loss(box_world, tmp_path):
    from stage3_student.driver import build_student, compute_losses, pnp_options
    from stage3_student.data import BatchLoader
    root, _, lab = box_world
    sec = _cfg(tmp_path, "stage3.photometric_aug=false", "stage3.jitter_pos=0", "stage3.jitter_scale=0",
               "stage3.flip_aug=false").stage3
    L = LabelSet.load(lab / "labels_train.h5")
    imgs = ImageCache(root / "training" / "image_2", L.frame_id)
    torch.manual_seed(0)
    m = build_student(sec)
    opt = torch.optim.Adam(m.parameters(), lr=2e-3)
    batch = next(iter(BatchLoader(imgs, L, CropParams.from_config(sec, True), 8, prefetch=0)))
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)
    losses = []
    for _ in range(8):
        terms, _ = compute_losses(m, batch, sec, rng, gen, pnp_options(sec))
        opt.zero_grad()
        terms.total.backward()
        opt.step()
        losses.append([float(t.detach()) for t in terms])
    losses = np.array(losses)
    assert losses[-3:, 0].mean() < 0.7 * losses[:3, 0].mean(), losses[:, 0]
    assert losses[-3:, 2].mean() < losses[:3, 2].mean()     # the NOCS term itself falls


def test_stage_run_resume_and_load_student_round_trip(box_world, tmp_path):
    from stage3_student.driver import STAGE, train_student
    root, _, lab = box_world
    cfg = _cfg(tmp_path, "stage3.epochs=2")
    work = tmp_path / "work"
    work.mkdir()
    ctx = StageContext(cfg=cfg, section=cfg.stage3, data=DataSource(root, root, "boxworld", False),
                       inputs={"stage2_labels": lab}, work_dir=work, key="k3", device="cpu", progress=False)
    # a kill after epoch 1 leaves a checkpoint; the rerun resumes from it
    # the stage trains on the frames it does not hold out (stage 4 calibrates on those)
    L, held = LabelSet.load(lab / "labels_train.h5").holdout(cfg.stage3.holdout_fraction, cfg.run.seed)
    assert held and not set(held) & set(L.frame_id.tolist())

    class Killed(Exception):
        pass

    def kill_after_1(epoch):
        if epoch == 1:
            raise Killed

    with pytest.raises(Killed):
        train_student(cfg.stage3, L, ImageCache(root / "training" / "image_2", L.frame_id), work,
                      on_progress=kill_after_1)
    assert (work / "checkpoint.pt").exists() and len((work / "metrics.jsonl").read_text().splitlines()) == 1
    out = STAGE.run(ctx)
    assert out["resumed_from_epoch"] == 1 and out["epochs"] == 2
    lines = [json.loads(s) for s in (work / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [1, 2]
    for k in ("labels_nocs_err_cm_median", "labels_nocs_err_cm_p90", "labels_mask_iou", "labels_score_spearman"):
        assert k in lines[-1]
    assert np.isfinite(lines[-1]["labels_nocs_err_cm_median"])
    st = load_student(work / "model.pt", "cpu")
    assert (st.crop_size, st.enlarge, st.mask_context) == (32, 1.0, False)
    assert st.meta["train_instances"] == len(L) and st.meta["crop_size"] == 32
    assert (work / "holdout_frames.txt").read_text().split() == held and st.meta["holdout_frames"] == len(held)
    img = ImageCache(root / "training" / "image_2", L.frame_id)[L.frame_id[0]]
    crops, wins = st.make_crops(img, L.bbox[:3])
    assert crops.shape == (3, 3, 32, 32) and wins.shape == (3, 4)
    a = st.predict(crops, tta_flip=True)
    st2 = load_student(work / "model.pt", "cpu")
    b = st2.predict(crops, tta_flip=True)
    for k in ("fg_prob", "nocs", "weight", "log_sigma", "features"):
        assert torch.equal(getattr(a, k), getattr(b, k)), k
    s = st2.predict_iou(b, torch.zeros(3, 4, 32, 32))
    assert s.shape == (3,)


def test_train_split_trainval_stage3_reads_the_labels_stage2_wrote(tmp_path):
    """With dataset.train_split: trainval, stage 2's "train" entry writes labels_trainval.h5 (split names are
    ImageSets names, neurocs.data.splits) and stage 3 trains on exactly that file; a missing file is an error
    that names it and says what stage 2 holds."""
    import dataclasses

    from neurocs.synth import generate_world
    from stage2_labels import driver as S2
    from stage3_student.driver import STAGE
    root = tmp_path / "world"
    generate_world(dataclasses.replace(load_config(None).synth, frames=4), root, progress=False)
    sets = root / "ImageSets"
    frames = (sets / "train.txt").read_text().split() + (sets / "val.txt").read_text().split()
    (sets / "trainval.txt").write_text("".join(f + "\n" for f in frames))
    cfg = _cfg(tmp_path, "dataset.train_split=trainval", "stage2.label_source=lidar", "stage2.map_size=16",
               "stage2.panels=0", "stage3.epochs=1", "stage3.score_head=false")
    data = DataSource(root, root / "detections", "w", False)
    lab = tmp_path / "s2"
    lab.mkdir()
    m2 = S2.run(StageContext(cfg=cfg, section=cfg.stage2, data=data, inputs={}, work_dir=lab, key="k2",
                             device="cpu", progress=False))
    assert sorted(p.name for p in lab.glob("labels_*.h5")) == ["labels_trainval.h5"]
    assert list(m2["splits"]) == ["trainval"]
    ctx = StageContext(cfg=cfg, section=cfg.stage3, data=data, inputs={"stage2_labels": lab}, work_dir=tmp_path / "s3",
                       key="k3", device="cpu", progress=False)
    out = STAGE.run(ctx)
    kept, held = LabelSet.load(lab / "labels_trainval.h5").holdout(cfg.stage3.holdout_fraction, cfg.run.seed)
    assert out["train_instances"] == len(kept) and out["holdout_frames"] == len(held) and load_student(tmp_path / "s3" / "model.pt", "cpu").meta["labels_file"] == \
        "labels_trainval.h5"
    (lab / "labels_trainval.h5").rename(lab / "labels_train.h5")
    with pytest.raises(FileNotFoundError, match=r"labels_trainval.h5: stage 3 trains on .*labels_train.h5"):
        STAGE.run(dataclasses.replace(ctx, work_dir=tmp_path / "s3b"))


def test_holdout_frames_are_whole_seeded_and_disjoint(tmp_path):
    from stage3_student.data import LabelSet
    n = 40
    frame = np.array([f"{i // 4:06d}" for i in range(n)])               # 10 frames x 4 instances
    ls = LabelSet(path=None, frame_id=frame, row=np.arange(n) % 4, window=np.zeros((n, 4)), box=np.zeros((n, 7)),
                  bbox=np.zeros((n, 4)), P2=np.zeros((n, 3, 4)), nocs=np.zeros((n, 2, 2, 3), np.float16),
                  mask=np.zeros((n, 2, 2), np.uint8))
    keep, out = ls.holdout(0.2, seed=3)
    assert len(out) == 2 and out == sorted(out)
    assert not set(out) & set(keep.frame_id.tolist()) and len(keep) == n - 8      # whole frames
    assert ls.holdout(0.2, seed=3)[1] == out                                      # seeded
    assert len({tuple(ls.holdout(0.2, seed=s)[1]) for s in range(10)}) > 3       # and the seed matters
    from neurocs.data.splits import HOLDOUT_FILE, holdout_text, read_holdout
    d = tmp_path / "artifact"
    d.mkdir()
    assert read_holdout(d) == (d / HOLDOUT_FILE, [])                               # no list: no frames
    (d / HOLDOUT_FILE).write_text(holdout_text(out))
    assert read_holdout(d) == (d / HOLDOUT_FILE, out)                              # round trip
    same, none = ls.holdout(0.0, seed=3)
    assert same is ls and none == []
    with pytest.raises(ValueError, match="holdout_fraction"):
        ls.holdout(1.0, seed=3)


def test_evaluate_student_counts_few_point_crops_and_reports_per_instance(box_world, tmp_path):
    # a stand-in student that predicts the label NOCS exactly and k foreground pixels in crop k: the few-points
    # share counts the crops below 8 pixels, the per-instance NOCS error is 0, the mask IoU is hand-known
    from stage3_student.data import BatchLoader
    from stage3_student.driver import FEW_POINTS_MIN, evaluate_student
    root, _, lab = box_world
    sec = _cfg(tmp_path, "stage3.score_head=false").stage3
    L = LabelSet.load(lab / "labels_val.h5")
    imgs = ImageCache(root / "training" / "image_2", L.frame_id)
    S = sec.crop_size
    gt = next(iter(BatchLoader(imgs, L, CropParams.from_config(sec, False), len(L), augment=False, drop_last=False,
                               prefetch=0)))

    class Fixed(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.seen = 0

        def predict(self, crops, tta_flip=True):
            n = len(crops)
            idx = torch.arange(self.seen, self.seen + n)
            self.seen += n
            fg = torch.zeros(n, S, S)
            for j, k in enumerate(idx.tolist()):
                fg[j].view(-1)[:k] = 1.0
            return StudentPrediction(fg_prob=fg, nocs=gt.nocs[idx].float(), weight=torch.ones(n, S, S),
                                     log_sigma=torch.zeros(n, S, S), features=torch.zeros(n, 4, S // 2, S // 2))

    per = {}
    out = evaluate_student(Fixed(), L, imgs, sec, "cpu", tta=False, batch_size=3, per_instance=per)
    n = len(L)
    few = np.arange(n) < FEW_POINTS_MIN
    assert out["few_points_frac"] == pytest.approx(few.mean())
    assert per["few_points"].tolist() == few.tolist()
    valid = gt.nocs_valid.flatten(1).any(1).numpy()
    assert np.all(per["nocs_err_cm_median"][valid] == 0) and np.isnan(per["nocs_err_cm_median"][~valid]).all()
    g = gt.mask.flatten(1).numpy() > 0.5
    p = np.arange(S * S)[None, :] < np.arange(n)[:, None]
    inter, union = (g & p).sum(1), (g | p).sum(1)
    np.testing.assert_allclose(per["mask_iou"], np.where(union > 0, inter / np.maximum(union, 1), 1.0), rtol=1e-6)


def test_training_with_ema_publishes_and_resumes_the_average(box_world, tmp_path):
    # the student returned (and published) is the weight average, which the checkpoint carries for a resume
    from stage3_student.driver import train_student
    root, _, lab = box_world
    cfg = _cfg(tmp_path, "stage3.epochs=2", "stage3.ema_decay=0.9", "stage3.score_head=false")
    L = LabelSet.load(lab / "labels_train.h5")
    imgs = ImageCache(root / "training" / "image_2", L.frame_id)
    res = train_student(cfg.stage3, L, imgs, tmp_path / "a")
    ck = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)
    avg = {k.removeprefix("module."): v for k, v in ck["ema"].items() if k.startswith("module.")}
    assert avg.keys() == res.model.state_dict().keys()
    assert all(torch.equal(avg[k], v) for k, v in res.model.state_dict().items())
    assert not all(torch.equal(ck["model"][k], v) for k, v in res.model.state_dict().items())

    class Killed(Exception):
        pass

    def kill(epoch):
        if epoch == 1:
            raise Killed
    with pytest.raises(Killed):
        train_student(cfg.stage3, L, imgs, tmp_path / "b", on_progress=kill)
    res_b = train_student(cfg.stage3, L, imgs, tmp_path / "b")
    assert res_b.resumed_from == 1
    for k, v in res.model.state_dict().items():
        torch.testing.assert_close(res_b.model.state_dict()[k], v, rtol=1e-4, atol=1e-5)


def test_score_every_trains_the_score_head_and_runs_its_pnp_on_every_kth_step_only(box_world, tmp_path, monkeypatch):
    # stage3.score_every = 3: steps 0, 3, 6 run the score targets' PnP and move the score head; the steps
    # between train the other heads alone and leave the score head's weights (and AdamW's state) untouched
    import stage3_student.driver as D
    from neurocs.train import collective as C
    from stage3_student.data import BatchLoader
    root, _, lab = box_world
    sec = _cfg(tmp_path, "stage3.score_every=3").stage3
    assert [D.score_step(sec, s) for s in range(7)] == [True, False, False, True, False, False, True]
    assert not D.score_step(_cfg(tmp_path, "stage3.score_every=3", "stage3.score_head=false").stage3, 0)
    with pytest.raises(ConfigError, match="stage3.score_every = 0: must be >= 1"):
        _cfg(tmp_path, "stage3.score_every=0")
    L = LabelSet.load(lab / "labels_train.h5")
    imgs = ImageCache(root / "training" / "image_2", L.frame_id)
    batch = next(iter(BatchLoader(imgs, L, CropParams.from_config(sec, True), 8, prefetch=0)))
    calls = []
    real = D.pnp_on_batch
    monkeypatch.setattr(D, "pnp_on_batch", lambda *a, **k: calls.append(1) or real(*a, **k))
    torch.manual_seed(0)
    model = D.build_student(sec)
    opt = D.make_optimizer(model, sec)
    loss_fn = D.ShardLoss(model, sec, D.pnp_options(sec), 1)
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)
    score_params = lambda: [p.detach().clone() for p in list(model.score_net.parameters()) + list(model.score_fc.parameters())]  # noqa: E731
    stem = lambda: model.backbone.conv1.weight.detach().clone()                                                     # noqa: E731
    for step in range(4):
        before, stem0 = score_params(), stem()
        vals = D.train_step(loss_fn, opt, batch, len(batch.mask), rng, gen, sec, C.Shard(), D.score_step(sec, step))
        moved = [not torch.equal(a, b) for a, b in zip(before, score_params())]
        assert not torch.equal(stem0, stem())                      # the backbone trains on every step
        if D.score_step(sec, step):
            assert all(moved) and vals[4] > 0
        else:
            assert not any(moved) and vals[4] == 0.0
    assert len(calls) == 2                                          # steps 0 and 3


def test_exact_amodal_set_judges_the_mask_on_the_amodal_silhouette_and_nocs_on_the_visible_pixels(tiny_world):
    # the exact reference of an amodal student: the same NOCS and windows as the visible one; its mask is
    # the world's amodal mask (a superset of the visible one, larger where a car is occluded) and its
    # labelled map the visible mask, so NOCS is still judged only where the exact NOCS is the car's own
    from neurocs.data.dataset import KittiDataset
    from stage3_student.driver import exact_label_set
    ds = KittiDataset(tiny_world, "val", load_config(None).dataset, load_lidar=False, load_depth=False, synthetic=True)
    vis, _ = exact_label_set(ds, 1.0, 32)
    amo, images = exact_label_set(ds, 1.0, 32, amodal=True)
    np.testing.assert_array_equal(vis.nocs, amo.nocs)
    np.testing.assert_array_equal(vis.window, amo.window)
    assert vis.labelled is None
    np.testing.assert_array_equal(amo.labelled, vis.mask > 0)
    assert np.all(amo.mask >= vis.mask)
    grown = (amo.mask > vis.mask).sum((1, 2))
    assert (grown > 0).sum() >= 2, grown                       # occluded cars gain their hidden part
    params = CropParams(crop_size=32, mask_target="amodal")
    for i in np.flatnonzero(grown > 0)[:3]:
        s = make_sample(images[amo.frame_id[i]], amo, int(i), params, None)
        np.testing.assert_array_equal(s["nocs_valid"], vis.mask[i] > 0)
        np.testing.assert_array_equal(s["mask"] > 0.5, amo.mask[i] > 0)
    # the labels' occlusion / truncation levels travel with it (from the frames' label files); the gated
    # target (amodal_occluded) takes the amodal mask where they say hidden, the visible one elsewhere
    np.testing.assert_array_equal(amo.occluded, [ds.frame(f).labels.occluded[r] for f, r in zip(amo.frame_id, amo.row)])
    hidden = np.array([amo.hidden(i) for i in range(len(amo))])
    assert hidden.any() and (~hidden).any()
    gated = CropParams(crop_size=32, mask_target="amodal_occluded")
    for i in list(np.flatnonzero(hidden)[:2]) + list(np.flatnonzero(~hidden)[:2]):
        s = make_sample(images[amo.frame_id[i]], amo, int(i), gated, None)
        np.testing.assert_array_equal(s["mask"] > 0.5, (amo.mask[i] if hidden[i] else vis.mask[i]) > 0)
