"""KINS json reading: both generations, frames through images[].file_name, categories, bad files."""
from __future__ import annotations

import json

import numpy as np
import pytest

from neurocs.data import kins, kitti

H, W = 40, 60


def _labels(types, boxes):
    n = len(types)
    return kitti.Labels.from_arrays(types, [0] * n, [0] * n, [0] * n, boxes, [[1.5, 1.6, 3.9]] * n,
                                    [[0, 1.6, 10]] * n, [0] * n)


def _rect(x1, y1, x2, y2):
    """Polygon of the rectangle [x1, x2] x [y1, y2] (pixel edges): covers pixels x1..x2-1, y1..y2-1."""
    return [[x1, y1, x2, y1, x2, y2, x1, y2]]


def _mask(x1, y1, x2, y2):
    m = np.zeros((H, W), bool)
    m[y1:y2, x1:x2] = True
    return m


def _write(path, anns, images=True, cats=True):
    d = {"annotations": anns}
    if images:
        # image ids 101 / 102 are not frame numbers: the frames are 7 and 3
        d["images"] = [{"id": 101, "file_name": "000007.png", "height": H, "width": W},
                       {"id": 102, "file_name": "training/image_2/000003.png", "height": H, "width": W}]
    if cats:
        d["categories"] = [{"id": i, "name": n} for i, n in kins.KINS_CATEGORIES.items()]
    path.write_text(json.dumps(d))
    kins.clear_cache()
    return path


def _ann_2020(aid, iid, cat, amodal_box, visible_box):
    return {"id": aid, "image_id": iid, "category_id": cat, "a_segm": _rect(*amodal_box),
            "i_segm": _rect(*visible_box), "a_bbox": [amodal_box[0], amodal_box[1], amodal_box[2] - amodal_box[0],
                                                       amodal_box[3] - amodal_box[1]],
            "i_bbox": [0, 0, 1, 1], "oco_id": 1, "ico_id": aid}


def _ann_2019(aid, iid, cat, amodal_box, visible_box):
    rle = kins._to_rle(_rect(*visible_box), H, W)
    return {"id": aid, "image_id": iid, "category_id": cat, "segmentation": _rect(*amodal_box),
            "inmodal_seg": {"size": [H, W], "counts": rle["counts"].decode()},
            "bbox": [amodal_box[0], amodal_box[1], amodal_box[2] - amodal_box[0], amodal_box[3] - amodal_box[1]],
            "inmodal_bbox": [0, 0, 1, 1], "layer_order": aid}


@pytest.mark.parametrize("gen,make", [("kins2020", _ann_2020), ("kins2019", _ann_2019)])
def test_both_generations_frames_by_file_name(tmp_path, gen, make):
    # frame 7 (image id 101): a car, amodal [10, 30] x [5, 25], visible its left half; frame 3: a van
    p = _write(tmp_path / "k.json", [make(1, 101, 4, (10, 5, 30, 25), (10, 5, 20, 25)),
                                     make(2, 102, 7, (40, 10, 55, 30), (40, 10, 55, 20))])
    idx = kins.load_kins(p)
    assert idx.generation == gen and set(idx.frames) == {"000007", "000003"}
    L = _labels(["Car", "Van"], [[10.4, 5.2, 29.7, 24.8], [40, 10, 55, 30]])
    vis, amo, layer = kins.read_kins_masks(p, 7, L, (H, W))
    assert (vis[0] == _mask(10, 5, 20, 25)).all() and (amo[0] == _mask(10, 5, 30, 25)).all()
    assert layer.tolist() == [1, -1]            # the van of frame 3 is not in frame 7
    vis, amo, layer = kins.read_kins_masks(p, "000003", L, (H, W))
    assert layer.tolist() == [-1, 2] and (vis[1] == _mask(40, 10, 55, 20)).all()
    # the image id is not a frame: "frame 101" is not in the file
    m = kins.match_frame(idx, "000101", L.type, L.bbox)
    assert m.reason == ["no_frame", "no_frame"]
    # masks are kept encoded: polygons as float32 arrays, RLE as compressed bytes
    a = idx.frames["000007"][0]
    if gen == "kins2019":
        assert isinstance(a.visible, dict) and isinstance(a.visible["counts"], bytes)
    else:
        assert isinstance(a.visible, list) and a.visible[0].dtype == np.float32
    assert isinstance(a.amodal, list) and a.amodal[0].dtype == np.float32


def test_category_decides_pedestrian_never_on_a_car(tmp_path):
    # one pedestrian annotation whose box is exactly the car row's box
    p = _write(tmp_path / "k.json", [_ann_2020(1, 101, 2, (10, 5, 30, 25), (10, 5, 30, 25))])
    L = _labels(["Car", "Pedestrian", "DontCare"], [[10, 5, 30, 25]] * 3)
    m = kins.match_frame(kins.load_kins(p), "000007", L.type, L.bbox)
    assert m.ann[0] is None and m.reason[0] == "no_category"
    assert m.ann[1] is not None and m.reason[2] == "no_type"


def test_categories_by_name_and_default_ids(tmp_path):
    # our old synthetic files: one category {"id": 1, "name": "car"} -> by name it is a car
    d = {"images": [{"id": 5, "file_name": "000000.png", "height": H, "width": W}],
         "annotations": [_ann_2020(1, 5, 1, (10, 5, 30, 25), (10, 5, 30, 25))], "categories": [{"id": 1, "name": "car"}]}
    (tmp_path / "a.json").write_text(json.dumps(d))
    assert kins.load_kins(tmp_path / "a.json").frames["000000"][0].kitti_type == "Car"
    # no categories list: KINS ids, 1 = cyclist
    del d["categories"]
    (tmp_path / "b.json").write_text(json.dumps(d))
    assert kins.load_kins(tmp_path / "b.json").frames["000000"][0].kitti_type == "Cyclist"


def test_no_images_list_falls_back_to_image_id_with_a_warning(tmp_path):
    p = _write(tmp_path / "k.json", [_ann_2020(1, 12, 4, (10, 5, 30, 25), (10, 5, 30, 25))], images=False)
    with pytest.warns(UserWarning, match="no 'images' list: taking annotation image_id as the KITTI frame number"):
        idx = kins.load_kins(p)
    assert set(idx.frames) == {"000012"} and idx.image_ids_are_frames


def test_parsed_once_and_again_when_rewritten(tmp_path, kins_parses):
    p = _write(tmp_path / "k.json", [_ann_2020(1, 101, 4, (10, 5, 30, 25), (10, 5, 20, 25))])
    parsed = kins_parses
    L = _labels(["Car"], [[10, 5, 30, 25]])
    for _ in range(5):
        kins.read_kins_masks(p, 7, L, (H, W))
    assert len(parsed) == 1
    import os
    _write(tmp_path / "k.json", [_ann_2020(1, 101, 4, (10, 5, 30, 25), (10, 5, 12, 25))])
    os.utime(p, ns=(1, 1))                      # a different mtime: the cache key changes
    vis, _, _ = kins.read_kins_masks(p, 7, L, (H, W))
    assert len(parsed) == 2 and vis[0].sum() == 2 * 20


def test_plain_coco_segmentation_is_both_masks(tmp_path):
    a = {"id": 3, "image_id": 101, "category_id": 4, "segmentation": _rect(10, 5, 30, 25), "bbox": [10, 5, 20, 20]}
    p = _write(tmp_path / "k.json", [a])
    vis, amo, _ = kins.read_kins_masks(p, 7, _labels(["Car"], [[10, 5, 30, 25]]), (H, W))
    assert (vis[0] == amo[0]).all() and vis[0].sum() == 400 and kins.load_kins(p).generation == "coco"


@pytest.mark.parametrize("edit,match", [
    (lambda d: [d["annotations"][0].pop(k) for k in ("a_bbox", "i_bbox")], r"k.json: annotation 1 has no box"),
    (lambda d: d["annotations"][0].update(a_bbox=[1, 2, 3]), r"k.json: annotation 1: box \[1.0, 2.0, 3.0\] is not 4"),
    (lambda d: d["annotations"][0].update(i_segm={"size": [H, W], "counts": [5, 6]}),
     r"k.json: annotation 1 has a bad segmentation: RLE counts sum to 11"),
    (lambda d: d["images"].append({"id": 7, "file_name": "000007.png"}), r"k.json: images 101 and 7 both name frame 000007"),
    (lambda d: d.pop("annotations"), r"k.json: not a COCO-style json"),
])
def test_bad_files_name_the_file_and_annotation(tmp_path, edit, match):
    p = _write(tmp_path / "k.json", [_ann_2020(1, 101, 4, (10, 5, 30, 25), (10, 5, 20, 25))])
    d = json.loads(p.read_text())
    edit(d)
    p.write_text(json.dumps(d))
    kins.clear_cache()
    with pytest.raises(kitti.KittiFormatError, match=match):
        kins.load_kins(p)


def test_truncated_json_is_named(tmp_path):
    p = _write(tmp_path / "k.json", [_ann_2020(1, 101, 4, (10, 5, 30, 25), (10, 5, 20, 25))])
    p.write_text(p.read_text()[:50])
    kins.clear_cache()
    with pytest.raises(kitti.KittiFormatError, match=r"k.json: cannot read KINS json"):
        kins.load_kins(p)


def test_writer_round_trip_with_kins_ids(tmp_path):
    m = _mask(10, 5, 20, 25)
    kins.write_kins_json(tmp_path / "w.json", [{"image_id": 900, "file_name": "000004.png", "height": H, "width": W,
                                                 "masks": [(0, [10, 5, 30, 25], m, _mask(10, 5, 30, 25), 0, "Car"),
                                                           (1, [40, 5, 50, 25], _mask(40, 5, 50, 25),
                                                            _mask(40, 5, 50, 25), 1, "Pedestrian")]}])
    d = json.loads((tmp_path / "w.json").read_text())
    assert [a["category_id"] for a in d["annotations"]] == [4, 2]
    assert d["annotations"][0]["i_bbox"] == [10.0, 5.0, 10.0, 20.0]     # from the visible mask
    L = _labels(["Pedestrian", "Car"], [[40, 5, 50, 25], [10, 5, 30, 25]])
    vis, amo, layer = kins.read_kins_masks(tmp_path / "w.json", 4, L, (H, W))
    assert (vis[1] == m).all() and (amo[1] == _mask(10, 5, 30, 25)).all() and layer.tolist() == [1, 0]
