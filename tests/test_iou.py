"""Rotated BEV / 3D IoU: hand-computed cases, conventions against geometry.py, the slow reference."""
import math

import numpy as np
import pytest

from neurocs.geometry import boxes_to_corners_cam
from neurocs.geometry.iou import (bev_boxes_from_kitti, bev_corners, bev_intersection, bev_iou, bev_iou_reference,
                         bev_overlap_blocks, iou_3d, iou_3d_reference, overlap_3d_blocks, vertical_overlap,
                         boxes7_from_kitti)

# float64 polygon clipping: errors are a few ulps of the coordinates (|x| <= ~50 m, areas ~10 m^2)
TOL = 1e-9


def _random_boxes(rng, n, spread=4.0):
    return np.c_[rng.uniform(-spread, spread, (n, 2)), rng.uniform(0.3, 5.0, (n, 2)), rng.uniform(-4, 4, n)]


def test_footprint_matches_geometry_corners():
    rng = np.random.default_rng(1)
    loc = np.c_[rng.uniform(-20, 20, 50), rng.uniform(0, 3, 50), rng.uniform(2, 60, 50)]
    dims = rng.uniform(0.5, 5, (50, 3))
    ry = rng.uniform(-np.pi, np.pi, 50)
    ours = bev_corners(bev_boxes_from_kitti(loc, dims, ry))               # [N, 4, 2] (x, z)
    ref = boxes_to_corners_cam(loc, dims, ry)[:, :4][:, :, [0, 2]]         # bottom face in x-z
    for i in range(50):
        d = np.linalg.norm(ours[i][:, None] - ref[i][None], axis=-1)      # every corner has a twin
        assert d.min(1).max() < 1e-12 and d.min(0).max() < 1e-12
        x, z = ours[i, :, 0], ours[i, :, 1]
        signed = 0.5 * np.sum(x * np.roll(z, -1) - np.roll(x, -1) * z)
        assert signed == pytest.approx(dims[i, 1] * dims[i, 2], rel=1e-12)  # CCW, area w * l


def test_coincident_boxes_are_one():
    rng = np.random.default_rng(2)
    b = _random_boxes(rng, 20)
    b[0, 4], b[1, 4] = 0.0, np.pi / 2
    iou = bev_iou(b, b)
    assert np.abs(np.diag(iou) - 1.0).max() < 1e-12
    loc = np.c_[b[:, 0], rng.uniform(0, 2, 20), b[:, 1]]
    dims = np.c_[rng.uniform(1, 2, 20), b[:, 3], b[:, 2]]
    iou3 = iou_3d(loc, dims, b[:, 4], loc, dims, b[:, 4])
    assert np.abs(np.diag(iou3) - 1.0).max() < 1e-12


def test_touching_and_disjoint_boxes_are_zero():
    # shared edge (axis-aligned and rotated), shared corner, far apart, bounding circles overlapping only
    c, s = math.cos(0.7), math.sin(0.7)
    a = np.array([[0, 0, 4, 2, 0.0], [0, 0, 4, 2, 0.0], [0, 0, 4, 2, 0.7], [0, 0, 2, 2, 0.0], [0, 0, 4, 2, 0.0]])
    # box b of a[2] rotated: shift by l along the heading axis (x_o) = (c * 4, -s * 4) in x-z
    b = np.array([[4, 0, 4, 2, 0.0], [0, 2, 4, 2, 0.0], [4 * c, -4 * s, 4, 2, 0.7], [2, 2, 2, 2, 0.0],
                  [100, 100, 4, 2, 0.0]])
    iou = np.diag(bev_iou(a, b))
    assert np.abs(iou).max() < 1e-12, iou
    # bounding circles overlap (centres 1.5 apart, radii 2.0 + 0.35) but the boxes do not
    assert bev_iou([[0, 0, 4, 0.2, 0.0]], [[0, 1.5, 0.5, 0.5, 0.0]])[0, 0] == 0.0


def test_hand_computed_overlaps():
    # 2x2 square vs itself rotated 45 deg: intersection is a regular octagon = square minus 4 corner
    # triangles with legs 2 - sqrt(2): 4 - 4 * (2 - sqrt2)^2 / 2 = 8 sqrt2 - 8 = 3.3137;
    # IoU = (8 sqrt2 - 8) / (8 - (8 sqrt2 - 8)) = 1 / sqrt2.
    assert bev_iou([[0, 0, 2, 2, 0]], [[0, 0, 2, 2, np.pi / 4]])[0, 0] == pytest.approx(1 / math.sqrt(2), abs=1e-12)
    assert bev_intersection([[0, 0, 2, 2, 0]], [[0, 0, 2, 2, np.pi / 4]])[0, 0] == pytest.approx(8 * math.sqrt(2) - 8)
    # shifted along x by half the length: inter 2 * 2 = 4, union 8 + 8 - 4 = 12 -> 1/3
    assert bev_iou([[0, 0, 4, 2, 0]], [[2, 0, 4, 2, 0]])[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    # nested (same centre and yaw): 2 / 8 = 0.25; criterion 0/1 = inter / area_a or area_b
    a, b = [[0.5, 3, 4, 2, 0.3]], [[0.5, 3, 2, 1, 0.3]]
    assert bev_iou(a, b)[0, 0] == pytest.approx(0.25, abs=1e-12)
    assert bev_iou(a, b, criterion=0)[0, 0] == pytest.approx(0.25, abs=1e-12)
    assert bev_iou(a, b, criterion=1)[0, 0] == pytest.approx(1.0, abs=1e-12)
    # 3D: same footprint 4 x 2 (l = 4, w = 2); y spans [0, 1.5] and [0.5, 2.0] -> overlap 1.0;
    # inter = 8 * 1 = 8, volumes 12 + 12 -> IoU = 8 / 16 = 0.5
    v = iou_3d([[0, 1.5, 10]], [[1.5, 2, 4]], [0.2], [[0, 2.0, 10]], [[1.5, 2, 4]], [0.2])
    assert v[0, 0] == pytest.approx(0.5, abs=1e-12)
    # vertically disjoint -> 0 even though the footprints coincide
    assert iou_3d([[0, 1.5, 10]], [[1.5, 2, 4]], [0.2], [[0, 3.0, 10]], [[1.5, 2, 4]], [0.2])[0, 0] == 0.0


def test_vertical_overlap():
    # [y - h, y]: [0, 1.5] & [0.5, 2.0] -> 1.0; [0, 1.5] & [1.5, 3] -> 0 (touching); [0, 1.5] & [0.2, 1.0] -> 0.8
    v = vertical_overlap([1.5], [1.5], [2.0, 3.0, 1.0], [1.5, 1.5, 0.8])
    np.testing.assert_allclose(v, [[1.0, 0.0, 0.8]], atol=1e-12)


def test_matches_slow_reference_on_random_boxes():
    rng = np.random.default_rng(3)
    a = _random_boxes(rng, 60)
    b = _random_boxes(rng, 50)
    b[:10] = a[:10]                                   # coincident
    b[10:20] = a[10:20] * [1, 1, 0.5, 0.7, 1]         # nested
    b[20:25, :4] = a[20:25, :4]
    b[20:25, 4] = a[20:25, 4] + np.pi / 2             # same centre, crossed
    fast, ref = bev_iou(a, b), bev_iou_reference(a, b)
    diff = np.abs(fast - ref)
    i, j = np.unravel_index(diff.argmax(), diff.shape)
    print(f"BEV max |fast - reference| = {diff.max():.3e} at ({i}, {j}); {np.mean(ref > 0):.0%} pairs overlap")
    assert diff.max() < TOL, (i, j, fast[i, j], ref[i, j])
    assert (ref > 0).mean() > 0.3

    loc_a = np.c_[a[:, 0], rng.uniform(0, 2, 60), a[:, 1]]
    dims_a = np.c_[rng.uniform(0.5, 2, 60), a[:, 3], a[:, 2]]
    loc_b = np.c_[b[:, 0], rng.uniform(0, 2, 50), b[:, 1]]
    dims_b = np.c_[rng.uniform(0.5, 2, 50), b[:, 3], b[:, 2]]
    for crit in (-1, 0, 1, 2):
        f3 = iou_3d(loc_a, dims_a, a[:, 4], loc_b, dims_b, b[:, 4], criterion=crit)
        r3 = iou_3d_reference(loc_a, dims_a, a[:, 4], loc_b, dims_b, b[:, 4], criterion=crit)
        d3 = np.abs(f3 - r3).max()
        print(f"3D criterion {crit}: max |fast - reference| = {d3:.3e}")
        assert d3 < TOL


def test_matches_dense_grid_sampling():
    # independent check of the reference itself: fraction of a 1,000 x 1,000 grid inside both boxes
    rng = np.random.default_rng(4)
    a = _random_boxes(rng, 4, spread=1.0)
    b = _random_boxes(rng, 4, spread=1.0)
    g = np.linspace(-8, 8, 1000)
    X, Z = np.meshgrid(g, g)
    cell = (g[1] - g[0]) ** 2

    def inside(box):
        x, z, l, w, r = box
        dx, dz = X - x, Z - z
        # invert (x_o, z_o) -> (c x_o + s z_o, -s x_o + c z_o)
        xo = math.cos(r) * dx - math.sin(r) * dz
        zo = math.sin(r) * dx + math.cos(r) * dz
        return (np.abs(xo) <= l / 2) & (np.abs(zo) <= w / 2)

    inter = bev_intersection(a, b)
    for i in range(4):
        for j in range(4):
            est = (inside(a[i]) & inside(b[j])).sum() * cell
            assert abs(est - inter[i, j]) < 0.06, (i, j, est, inter[i, j])  # grid error ~ perimeter * cell


def test_blocks_equal_per_frame_calls_and_empty_inputs():
    rng = np.random.default_rng(5)
    na, nb = [3, 0, 5, 2], [4, 2, 0, 3]
    a = _random_boxes(rng, sum(na), 2.0)
    b = _random_boxes(rng, sum(nb), 2.0)
    oa, ob = np.r_[0, np.cumsum(na)], np.r_[0, np.cumsum(nb)]
    flat, off = bev_overlap_blocks(a, oa, b, ob)
    for f in range(4):
        want = bev_iou(a[oa[f]:oa[f + 1]], b[ob[f]:ob[f + 1]])
        np.testing.assert_array_equal(flat[off[f]:off[f + 1]].reshape(na[f], nb[f]), want)
    a7 = boxes7_from_kitti(np.c_[a[:, 0], np.ones(len(a)), a[:, 1]], np.c_[np.ones(len(a)) * 1.5, a[:, 3], a[:, 2]], a[:, 4])
    b7 = boxes7_from_kitti(np.c_[b[:, 0], np.ones(len(b)) * 1.2, b[:, 1]], np.c_[np.ones(len(b)) * 1.5, b[:, 3], b[:, 2]], b[:, 4])
    flat3, off3 = overlap_3d_blocks(a7, oa, b7, ob)
    for f in range(4):
        want = iou_3d(a7[oa[f]:oa[f + 1], :3], a7[oa[f]:oa[f + 1], 3:6], a7[oa[f]:oa[f + 1], 6],
                      b7[ob[f]:ob[f + 1], :3], b7[ob[f]:ob[f + 1], 3:6], b7[ob[f]:ob[f + 1], 6])
        np.testing.assert_array_equal(flat3[off3[f]:off3[f + 1]].reshape(na[f], nb[f]), want)
    assert bev_iou(np.zeros((0, 5)), b).shape == (0, len(b))


def test_bad_input_raises():
    with pytest.raises(ValueError, match="boxes_a"):
        bev_iou(np.zeros((3, 4)), np.zeros((2, 5)))
    with pytest.raises(ValueError, match="non-finite"):
        bev_iou([[0, 0, np.nan, 1, 0]], [[0, 0, 1, 1, 0]])
