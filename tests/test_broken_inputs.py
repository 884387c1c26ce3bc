"""Each broken input in tests/broken_inputs/ gets a clear error naming the file and the problem, or is
skipped with a counted warning where that is what a user wants — never a traceback from deep inside."""
from pathlib import Path

import numpy as np
import pytest

from neurocs import kitti
from neurocs.labels_h5 import LabelFileError, open_label_file

D = Path(__file__).parent / "broken_inputs"


def test_truncated_png():
    with pytest.raises(kitti.KittiFormatError, match=r"truncated.png: cannot decode image"):
        kitti.read_image(D / "truncated.png")


def test_label_with_14_fields():
    with pytest.raises(kitti.KittiFormatError, match=r"label_14_fields.txt:1: expected 15 fields, got 14"):
        kitti.read_label(D / "label_14_fields.txt")


def test_label_with_nan():
    with pytest.raises(kitti.KittiFormatError, match=r"label_nan.txt:1: field 9 \(h\) is not finite"):
        kitti.read_label(D / "label_nan.txt")


def test_calib_missing_matrix():
    with pytest.raises(kitti.KittiFormatError, match=r"calib_missing_P2.txt: calibration is missing P2"):
        kitti.read_calib(D / "calib_missing_P2.txt")


def test_nan_lidar_dropped_with_count():
    with pytest.warns(UserWarning, match=r"nan_lidar.bin: dropped 3 non-finite Lidar points of 16"):
        pts = kitti.read_velodyne(D / "nan_lidar.bin")
    assert pts.shape == (13, 4) and np.isfinite(pts).all()


def test_empty_mask_reads_as_no_visible_pixels():
    ids = kitti.read_instance_png(D / "empty_mask.png")
    assert ids.shape == (375, 1242) and ids.max() == 0   # consumers skip such instances with a counted warning


def test_detections_zero_size_or_behind_camera():
    dets = kitti.read_label(D / "detections_bad.txt", result=True)
    kept, reasons = kitti.sanitize_detections(dets, D / "detections_bad.txt")
    assert len(kept) == 1 and kept.score[0] == pytest.approx(0.7)
    assert "detections_bad.txt:1: zero or negative size" in reasons[0]
    assert "detections_bad.txt:2: behind or at the camera" in reasons[1]


def test_hdf5_of_another_schema():
    with pytest.raises(LabelFileError, match=r"labels_schema_v0.h5: schema version 0"):
        open_label_file(D / "labels_schema_v0.h5")
