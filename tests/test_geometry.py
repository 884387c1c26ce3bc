"""Round trips and hand-computed cases for every convention of neurocs.geometry."""
import numpy as np
import pytest

from neurocs import geometry as g

RNG = np.random.default_rng(0)
P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]])


def test_yaw_rotation_hand_case():
    # ry = pi/2: object x (heading) -> camera -z;  R_y = [[c,0,s],[0,1,0],[-s,0,c]] = [[0,0,1],[0,1,0],[-1,0,0]]
    R = g.yaw_to_rotation(np.pi / 2)
    assert np.allclose(R @ [1, 0, 0], [0, 0, -1])
    assert np.allclose(R @ [0, 0, 1], [1, 0, 0])
    Rs = g.yaw_to_rotation(RNG.uniform(-4, 4, 10))
    assert np.allclose(Rs @ Rs.transpose(0, 2, 1), np.eye(3)) and np.allclose(np.linalg.det(Rs), 1)


def test_rotate_y_xz_is_yaw_to_rotation_on_points():
    # ry = pi/2: (x, z) = (1, 0) -> (0, -1), (0, 1) -> (1, 0), as the hand case above
    assert np.allclose(g.rotate_y_xz(0.0, 1.0, np.array([1.0, 0.0]), np.array([0.0, 1.0])), [[0, 1], [-1, 0]])
    ry, pts = RNG.uniform(-4, 4, 10), RNG.normal(size=(10, 3))
    xr, zr = g.rotate_y_xz(np.cos(ry), np.sin(ry), pts[:, 0], pts[:, 2])
    want = np.einsum("nij,nj->ni", g.yaw_to_rotation(ry), pts)
    np.testing.assert_allclose(np.stack([xr, pts[:, 1], zr], -1), want, rtol=0, atol=1e-12)


def test_bottom_center_round_trip():
    loc, dims = RNG.normal(size=(5, 3)), RNG.uniform(1, 4, (5, 3))
    c = g.bottom_center_to_center(loc, dims)
    assert np.allclose(c[:, 1], loc[:, 1] - dims[:, 0] / 2)   # y is down: the centre is above the bottom
    assert np.allclose(g.center_to_bottom_center(c, dims), loc)


def test_corners_hand_case():
    # h=2, w=1, l=4 at the origin, ry=0: x spans +-2 (length), y spans [-2, 0] (bottom at y=0), z spans +-0.5
    c = g.boxes_to_corners_cam(np.zeros(3), np.array([2.0, 1.0, 4.0]), 0.0)
    assert np.allclose(c.min(0), [-2, -2, -0.5]) and np.allclose(c.max(0), [2, 0, 0.5])
    assert np.allclose(c[:4, 1], 0.0)  # corners 0-3 are the bottom face


def test_obj_cam_nocs_round_trip():
    n = 7
    center, ry, dims = RNG.normal(size=(n, 3)) * 10, RNG.uniform(-np.pi, np.pi, n), RNG.uniform(1, 5, (n, 3))
    x = RNG.uniform(-0.5, 0.5, (n, 20, 3))
    xo = g.nocs_to_obj(x, dims[:, None, :])
    xc = g.obj_to_cam(xo, center, ry)
    assert np.allclose(g.obj_to_nocs(g.cam_to_obj(xc, center, ry), dims[:, None, :]), x)


def test_p2_offset_projection_equivalence():
    K, b = g.split_p2(P2)
    assert abs(b[0] - 0.06) < 0.01          # camera 2 sits ~6 cm along x in the rect frame
    X = RNG.uniform([-10, -2, 5], [10, 2, 60], (50, 3))
    uv, depth = g.project_rect_to_image(X, P2)
    n = (X + b)[:, :2] / (X + b)[:, 2:]
    assert np.allclose(g.image_to_normalized(uv, K), n)
    origin, d = g.pixel_rays_cam(uv, P2)
    t = np.linalg.norm(X - origin, axis=1)
    assert np.allclose(origin + d * t[:, None], X, atol=1e-9)


def test_velo_rect_round_trip():
    R0 = g.yaw_to_rotation(0.01) @ np.array([[1, 0.002, 0], [-0.002, 1, 0], [0, 0, 1]])
    Tr = np.array([[0, -1, 0, 0.01], [0, 0, -1, -0.07], [1, 0, 0, -0.27]], float)
    p = RNG.normal(size=(30, 3)) * 20
    assert np.allclose(g.rect_to_velo(g.velo_to_rect(p, R0, Tr), R0, Tr), p)
    # Lidar forward (x) is camera z
    assert g.velo_to_rect(np.array([[10.0, 0, 0]]), np.eye(3), Tr)[0, 2] == pytest.approx(9.73)


def test_ray_box_hand_case():
    # ray from (-2, 0, 0) along +x enters the unit cube at t=1.5 and leaves at 2.5
    tn, tf, hit = g.ray_box_intersection_obj(np.array([-2.0, 0, 0]), np.array([1.0, 0, 0]), 0.5)
    assert (tn, tf, bool(hit)) == (1.5, 2.5, True)
    _, _, hit = g.ray_box_intersection_obj(np.array([-2.0, 0.6, 0]), np.array([1.0, 0, 0]), 0.5)
    assert not hit
    _, _, hit = g.ray_box_intersection_obj(np.array([-2.0, 0, 0]), np.array([-1.0, 0, 0]), 0.5)
    assert not hit  # box behind the origin


def test_alpha_ry_round_trip():
    ry, x, z = RNG.uniform(-np.pi, np.pi, 100), RNG.uniform(-20, 20, 100), RNG.uniform(1, 60, 100)
    a = g.alpha_from_ry(ry, x, z)
    assert np.allclose(g.wrap_angle(g.ry_from_alpha(a, x, z) - ry), 0, atol=1e-12)
    assert g.alpha_from_ry(0.0, 0.0, 10.0) == 0.0    # straight ahead: alpha = ry


def test_flip_mapping_is_exact():
    # flipping the image mirrors camera x; the mirrored car has yaw pi - ry and NOCS (ox, oy, -oz)
    center, ry, dims = np.array([3.0, 1.0, 20.0]), 0.7, np.array([1.5, 1.6, 3.9])
    o = RNG.uniform(-0.5, 0.5, (40, 3))
    X = g.obj_to_cam(g.nocs_to_obj(o, dims), center, ry)
    Xf = X * [-1, 1, 1]
    cf = center * [-1, 1, 1]
    o_f = g.obj_to_nocs(g.cam_to_obj(Xf, cf, g.flip_ry_horizontal(ry)), dims)
    assert np.allclose(o_f, g.flip_nocs_horizontal(o))
    assert np.allclose(g.flip_nocs_horizontal(g.flip_nocs_horizontal(o)), o)
