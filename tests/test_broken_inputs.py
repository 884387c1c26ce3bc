"""Each broken input in tests/broken_inputs/ gets a clear error naming the file and the problem, or is
skipped with a counted warning where that is what a user wants — never a traceback from deep inside."""
from pathlib import Path

import numpy as np
import pytest

from neurocs.data import kitti
from neurocs.data.labels_h5 import LabelFileError, open_label_file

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


# ------------------------------------------------------------------------------------------ issue 15: AP inputs
# Each of these gave exit 0 with a wrong AP (or a traceback) before; now: the clean AP, or an error naming
# the file and line.

def _eval_pair(tmp_path, label_file, result_file, **kw):
    from neurocs.evaluation import evaluate_dirs
    # label_file / result_file: names in tests/broken_inputs/, or absolute paths (D / absolute = absolute)
    (tmp_path / "label_2").mkdir(exist_ok=True)
    (tmp_path / "res").mkdir(exist_ok=True)
    (tmp_path / "label_2" / "000000.txt").write_bytes((D / label_file).read_bytes())
    (tmp_path / "res" / "000000.txt").write_bytes((D / result_file).read_bytes())
    return evaluate_dirs(tmp_path / "label_2", tmp_path / "res", **kw)


def _cli(args):
    from click.testing import CliRunner
    from neurocs.run.cli import main
    return CliRunner().invoke(main, args)


@pytest.mark.parametrize("name", ["result_15_no_score.txt", "result_15_no_alpha.txt"])
def test_result_with_15_fields_is_an_error(tmp_path, name):
    with pytest.raises(kitti.KittiFormatError, match=r"res/000000.txt:1: expected 16 fields, got 15"):
        _eval_pair(tmp_path, "clean_label.txt", name)
    r = _cli(["eval", "--labels", str(tmp_path / "label_2"), "--results", str(tmp_path / "res")])
    assert r.exit_code == 1 and r.output.startswith(f"Error: {tmp_path / 'res' / '000000.txt'}:1: expected 16 fields")
    assert "Traceback" not in r.output


def test_bom_and_crlf_read_like_the_clean_file(tmp_path):
    clean = kitti.read_label(D / "clean_label.txt")
    bom = kitti.read_label(D / "label_bom.txt")
    assert len(bom) == len(clean) == 3 and list(bom.type) == list(clean.type)
    np.testing.assert_array_equal(bom.loc, clean.loc)
    res = kitti.read_label(D / "result_bom_crlf.txt", result=True)
    np.testing.assert_array_equal(res.score, kitti.read_label(D / "clean_result.txt", result=True).score)
    (tmp_path / "a").mkdir()
    want = _eval_pair(tmp_path / "a", "clean_label.txt", "clean_result.txt")
    got = _eval_pair(tmp_path, "label_bom.txt", "result_bom_crlf.txt")
    assert got.num_gt == want.num_gt == 2 and got.num_dt == want.num_dt == 3
    assert got.ap40 == want.ap40 and got.ap11 == want.ap11


def test_byte_that_is_not_utf8_names_file_and_line():
    with pytest.raises(kitti.KittiFormatError, match=r"label_not_utf8.txt:2: byte 0xe9 at column \d+ is not UTF-8"):
        kitti.read_label(D / "label_not_utf8.txt")


def test_unknown_object_type_names_file_and_line(tmp_path):
    with pytest.raises(kitti.KittiFormatError, match=r"label_unknown_type.txt:1: unknown object type 'Cra'"):
        kitti.read_label(D / "label_unknown_type.txt")
    assert len(kitti.read_label(D / "label_unknown_type.txt", types=None)) == 2   # opt-out for other datasets
    kitti.read_label(D / "clean_label.txt", types=("car", "dontcare"))            # case-insensitive


def test_results_of_another_class_and_labels_without_the_class(tmp_path):
    (tmp_path / "van").write_text((D / "clean_result.txt").read_text().replace("Car ", "Van "))
    with pytest.raises(kitti.KittiFormatError, match=r"res: 3 result rows, none of class Car \(types found: Van 3\)"):
        _eval_pair(tmp_path, "clean_label.txt", tmp_path / "van")
    (tmp_path / "lab_van").write_text((D / "clean_label.txt").read_text().replace("Car ", "Van "))
    with pytest.raises(kitti.KittiFormatError, match=r"label_2: no Car object in the 1 label files \(types found: Van 2, DontCare 1\)"):
        _eval_pair(tmp_path, tmp_path / "lab_van", "clean_result.txt")
    r = _cli(["eval", "--labels", str(tmp_path / "label_2"), "--results", str(tmp_path / "res"), "--class", "Tram"])
    assert r.exit_code == 2 and "'Tram' is not one of" in r.output and "Traceback" not in r.output


def test_missing_results_empty_split_and_wrong_folder(tmp_path):
    from neurocs.evaluation import evaluate_dirs
    lab, res = tmp_path / "label_2", tmp_path / "res"
    (res / "val" / "data").mkdir(parents=True)
    lab.mkdir()
    for i in range(4):
        (lab / f"{i:06d}.txt").write_text((D / "clean_label.txt").read_text())
        (res / "val" / "data" / f"{i:06d}.txt").write_text((D / "clean_result.txt").read_text())
    with pytest.raises(kitti.KittiFormatError, match=r"res: 4 of 4 frames have no result file \(e.g. 000000.txt\); "
                                                     r"result files are in the subfolders val/data"):
        evaluate_dirs(lab, res)
    r = _cli(["eval", "--labels", str(lab), "--results", str(res), "--allow-missing"])   # no result at all: an error
    assert r.exit_code == 1 and "the results hold no object of class Car: no frame has a result file" in r.output
    assert "--allow-empty" in r.output and "Traceback" not in r.output
    r = _cli(["eval", "--labels", str(lab), "--results", str(res), "--allow-missing", "--allow-empty"])  # all-zero AP
    assert r.exit_code == 0 and "warning: " in r.output and "4 of 4 frames have no result file" in r.output
    assert "UserWarning" not in r.output
    r = _cli(["eval", "--labels", str(lab), "--results", str(res), "--split", str(D / "split_empty.txt")])
    assert r.exit_code == 1 and "split_empty.txt: the split file lists no frame ids" in r.output
    ok = evaluate_dirs(lab, res / "val")                    # <split>/data is found
    assert ok.num_frames == 4 and ok.num_dt == 12


def test_ap40_quantisation_note():
    from neurocs.evaluation import format_table, quantisation_note
    from neurocs.data.kitti import Labels

    def world(n):
        one = dict(truncated=[0], occluded=[0], alpha=[0.1], bbox=[[100, 100, 200, 200]], dims=[[1.5, 1.6, 4]],
                   loc=[[0, 1.6, 10]], ry=[0.1])
        gt = {f"{i:06d}": Labels.from_arrays(["Car"], **one) for i in range(n)}
        dt = {f"{i:06d}": Labels.from_arrays(["Car"], **one, score=[0.5 + i / (2 * n)]) for i in range(n)}
        return gt, dt
    from neurocs.evaluation import evaluate
    r40, r41 = evaluate(*world(40)), evaluate(*world(41))
    assert r40.ap40["iou_0.7"]["3d"]["easy"] == pytest.approx(97.5)   # GT as results, 40 GT: not 100
    assert r41.ap40["iou_0.7"]["3d"]["easy"] == pytest.approx(100.0)
    assert "note: only easy 40, moderate 40, hard 40 valid GT: AP40 there is quantised" in format_table(r40)
    assert quantisation_note(r41) == "" and "note:" not in format_table(r41)


# ------------------------------------------------------------------------------------------ issue 15: label HDF5

def _label_h5(path, n=4, S=16):
    from neurocs.data.labels_h5 import create_label_file, mark_complete
    f = create_label_file(path, n, S, "train", "k", "")
    f["frame_id"][:] = [b"%06d" % i for i in range(n)]
    f["nocs"][:] = np.random.default_rng(0).random((n, S, S, 3)).astype(np.float16)
    f["done"][:] = True
    mark_complete(f)
    f.close()


def test_hdf5_held_open_by_a_writer_says_in_use(tmp_path):
    import subprocess
    import sys
    p = tmp_path / "labels_train.h5"
    _label_h5(p)
    writer = subprocess.Popen([sys.executable, "-c", f"import h5py, time; f = h5py.File({str(p)!r}, 'a'); "
                               "print('open', flush=True); time.sleep(30)"], stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "open"
        with pytest.raises(LabelFileError, match=r"labels_train.h5: in use: another process holds it open for writing"):
            open_label_file(p)
    finally:
        writer.kill()
        writer.wait()
    open_label_file(p).close()                                   # readable once the writer is gone


def test_hdf5_zeroed_block_names_file_and_instance(tmp_path):
    import h5py
    from neurocs.data.labels_h5 import read_instance
    p = tmp_path / "labels_train.h5"
    _label_h5(p)
    with h5py.File(p, "r") as f:
        info = f["nocs"].id.get_chunk_info(2)
    raw = bytearray(p.read_bytes())
    raw[info.byte_offset:info.byte_offset + info.size] = bytes(info.size)
    p.write_bytes(bytes(raw))
    f = open_label_file(p)
    try:
        assert read_instance(f, 1).frame_id == "000001"          # the others still read
        with pytest.raises(LabelFileError, match=r"labels_train.h5: instance 2 cannot be read .*damaged"):
            read_instance(f, 2)
    finally:
        f.close()
