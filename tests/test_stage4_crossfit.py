"""Stage 4's detector calibration where the detector did not train: the cross-fitted halves of the evaluated
split (each half calibrated on the other, never on itself, never on the train split the detector trained on)."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from neurocs.utils.seeds import crossfit_halves
from stage4_localize import calibration as C
from stage4_localize import driver as D
from stage4_localize import sources as S


def test_crossfit_halves_are_seeded_whole_frame_halves():
    ids = [f"{i:06d}" for i in range(11)]
    h = crossfit_halves(0, ids)
    assert h.tolist().count(0) == 6 and h.tolist().count(1) == 5           # ceil / floor
    assert crossfit_halves(0, ids).tolist() == h.tolist()                   # deterministic
    assert crossfit_halves(0, ids[::-1]).tolist() == h[::-1].tolist()       # a frame's half, not its position
    assert crossfit_halves(1, ids).tolist() != h.tolist()                   # seeded by run.seed


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from neurocs.configs.synth import SynthConfig
    from neurocs.synth import generate_world
    root = tmp_path_factory.mktemp("xfit") / "w"
    generate_world(SynthConfig(frames=8, workers=1, val_fraction=0.5, cars_min=5, cars_max=8), root, progress=False)
    return root


def _ctx(tmp_path, root, detections, *extra):
    from neurocs.run.config import load_config
    from neurocs.run.stage import DataSource, StageContext
    cfg = load_config(None, ["run.device=cpu", "run.progress=false", *extra])
    return StageContext(cfg=cfg, section=cfg.stage4, data=DataSource(root, detections, "x", True), inputs={},
                        work_dir=tmp_path, key="k", device="cpu", progress=False)


def test_each_half_is_calibrated_on_the_other_and_the_train_split_is_never_read(world, tmp_path):
    ctx = _ctx(tmp_path, world, world / "detections")
    classes = tuple(ctx.cfg.dataset.classes)
    ds, sd = S.open_split(ctx, "val", classes)
    gt = S.match_gt(ds, sd, classes)
    cal = C.calibrate_detector(ctx, None, sd, gt, "val")
    half = crossfit_halves(ctx.cfg.run.seed, sd.frame_ids)[sd.frame_of]
    assert cal is not None and cal.half.tolist() == half.tolist() and set(half) == {0, 1}
    for h in (0, 1):
        other = C.detector_profiles(sd, gt, half == 1 - h)
        mine = C.detector_profiles(sd, gt, half == h)
        sel = half == h
        for p in C.FUSION_PARAMS:
            np.testing.assert_array_equal(cal.variance[p][sel], C.variance_at(other["fusion_profile"], sd.depth[sel])[p])
        np.testing.assert_array_equal(cal.expected_iou[sel], C.expected_detector_iou(other, sd.depth[sel]))
        assert mine["detections"] == sel.sum() and other["detections"] == (~sel).sum()
    assert not all(np.array_equal(cal.variance[p], C.variance_at(C.detector_profiles(sd, gt)["fusion_profile"],
                                                                 sd.depth)[p]) for p in C.FUSION_PARAMS)
    # the train split's detections (optimistic: the detector "trained" there) are not read at all
    det = tmp_path / "dets"
    shutil.copytree(world / "detections" / "val", det / "val")
    ctx2 = _ctx(tmp_path, world, det)
    _, sd2 = S.open_split(ctx2, "val", classes)
    cal2 = C.calibrate_detector(ctx2, None, sd2, gt, "val")
    for p in C.FUSION_PARAMS:
        np.testing.assert_array_equal(cal.variance[p], cal2.variance[p])


def test_a_named_split_calibrates_on_that_split_and_none_turns_it_off(world, tmp_path):
    ctx = _ctx(tmp_path, world, world / "detections", "stage4.detector_calibration=train")
    classes = tuple(ctx.cfg.dataset.classes)
    prof = D.split_calibration(ctx, "train")
    assert prof["split"] == "train"
    ds, sd = S.open_split(ctx, "val", classes)
    cal = C.calibrate_detector(ctx, prof, sd, None, "val")
    assert cal.half is None and "train" in cal.source
    np.testing.assert_array_equal(cal.variance["depth_rel"], C.variance_at(prof["fusion_profile"], sd.depth)["depth_rel"])
    # the detector's train-split errors are smaller than val's (the simulated optimism), so a calibration there
    # gives it a smaller depth variance than the cross-fitted one
    gt = S.match_gt(ds, sd, classes)
    val = C.detector_profiles(sd, gt)
    assert prof["fusion_profile"]["pooled"]["depth_rel"] < val["fusion_profile"]["pooled"]["depth_rel"]
    off = _ctx(tmp_path, world, world / "detections", "stage4.detector_calibration=")
    assert C.calibrate_detector(off, None, sd, gt, "val") is None
