"""Pure geometry functions. Every convention of the project is written down once, here; the 3D IoU
(:mod:`neurocs.geometry.iou`) and the 4-DoF PnP (:mod:`neurocs.geometry.pnp`) are its subpackages.

Frames
------
* camera frame ("rect"): KITTI rectified camera-0 frame, x right, y down, z forward, metres.
* image: pixels of camera 2, ``uv ~ P2 @ [X; 1]``.
* velo: the Lidar frame; ``X_rect = R0_rect @ (Tr_velo_to_cam @ [x_velo; 1])``.
* object ("obj"): origin at the 3D box centre, x along the length (heading), y down, z along the width;
  ``X_cam = R_y(ry) @ X_obj + centre`` with ``R_y = [[c, 0, s], [0, 1, 0], [-s, 0, c]]``.
* NOCS: ``o = X_obj / [l, h, w]`` in [-0.5, 0.5]^3.

Boxes follow the KITTI label order: dimensions ``(h, w, l)``, location = the *bottom* centre
(centre = location - [0, h/2, 0] since y points down), ``ry`` about the camera y axis.

All functions take numpy arrays with arbitrary leading batch dimensions and compute in float64
unless said otherwise.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "wrap_angle", "yaw_to_rotation", "rotate_y_xz", "bottom_center_to_center", "center_to_bottom_center",
    "dims_hwl_to_lhw", "box_corners_obj", "boxes_to_corners_cam", "obj_to_cam", "cam_to_obj",
    "obj_to_nocs", "nocs_to_obj", "split_p2", "project_rect_to_image", "image_to_normalized",
    "velo_to_rect", "rect_to_velo", "ray_box_intersection_obj", "alpha_from_ry", "ry_from_alpha",
    "flip_nocs_horizontal", "flip_ry_horizontal", "box2d_from_corners", "pixel_rays_cam",
]


def wrap_angle(a):
    """Wrap angles to [-pi, pi)."""
    a = np.asarray(a, dtype=np.float64)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def yaw_to_rotation(ry):
    """Rotation about the camera y axis: ``R_y = [[c, 0, s], [0, 1, 0], [-s, 0, c]]``.

    ry: [...] radians -> [..., 3, 3]. ``ry = 0`` points the object's x (length) axis along camera x.
    """
    ry = np.asarray(ry, dtype=np.float64)
    c, s = np.cos(ry), np.sin(ry)
    z, o = np.zeros_like(ry), np.ones_like(ry)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rotate_y_xz(c, s, x, z):
    """``R_y`` of :func:`yaw_to_rotation` applied to points given by their x and z (y is unchanged), with
    ``c, s = cos(ry), sin(ry)``: ``(c x + s z, c z - s x)``. Plain arithmetic, so numpy arrays, torch
    tensors and numba kernels (:mod:`neurocs.geometry.pnp.kernels`, jitted inline) share this one definition."""
    return c * x + s * z, c * z - s * x


def bottom_center_to_center(loc, dims_hwl):
    """KITTI location (bottom centre) -> box centre: ``centre = loc - [0, h/2, 0]`` (y is down)."""
    loc = np.asarray(loc, dtype=np.float64)
    h = np.asarray(dims_hwl, dtype=np.float64)[..., 0]
    out = loc.copy()
    out[..., 1] -= h / 2.0
    return out


def center_to_bottom_center(center, dims_hwl):
    """Box centre -> KITTI location (bottom centre)."""
    center = np.asarray(center, dtype=np.float64)
    h = np.asarray(dims_hwl, dtype=np.float64)[..., 0]
    out = center.copy()
    out[..., 1] += h / 2.0
    return out


def dims_hwl_to_lhw(dims_hwl):
    """Label order (h, w, l) -> object-frame extent order (l, h, w) = the NOCS scale ``s``."""
    d = np.asarray(dims_hwl, dtype=np.float64)
    return d[..., [2, 0, 1]]


# Corner order (object frame, signs of x, y, z as multiples of l/2, h/2, w/2):
# 0..3 bottom face (y = +h/2), 4..7 top face (y = -h/2); 0: (+,+,+) 1: (+,+,-) 2: (-,+,-) 3: (-,+,+).
_CORNER_SIGNS = np.array(
    [[1, 1, 1], [1, 1, -1], [-1, 1, -1], [-1, 1, 1], [1, -1, 1], [1, -1, -1], [-1, -1, -1], [-1, -1, 1]],
    dtype=np.float64,
)


def box_corners_obj(dims_hwl):
    """Corners of boxes in their object frames. dims_hwl: [..., 3] -> [..., 8, 3].

    Corners 0-3 are the bottom face (y = +h/2, y points down), 4-7 the top face; corners 0, 1, 4, 5
    are at the front (x = +l/2)."""
    lhw = dims_hwl_to_lhw(dims_hwl)
    return 0.5 * lhw[..., None, :] * _CORNER_SIGNS


def obj_to_cam(x_obj, center, ry):
    """Object frame -> camera frame. x_obj: [..., K, 3], center: [..., 3], ry: [...]."""
    R = yaw_to_rotation(ry)
    return np.einsum("...ij,...kj->...ki", R, np.asarray(x_obj, np.float64)) + np.asarray(center)[..., None, :]


def cam_to_obj(x_cam, center, ry):
    """Camera frame -> object frame (inverse of :func:`obj_to_cam`)."""
    R = yaw_to_rotation(ry)
    d = np.asarray(x_cam, np.float64) - np.asarray(center)[..., None, :]
    return np.einsum("...ji,...kj->...ki", R, d)


def boxes_to_corners_cam(loc, dims_hwl, ry):
    """KITTI boxes (bottom-centre location, h w l, ry) -> corners in the camera frame [..., 8, 3]."""
    center = bottom_center_to_center(loc, dims_hwl)
    return obj_to_cam(box_corners_obj(dims_hwl), center, ry)


def obj_to_nocs(x_obj, dims_hwl):
    """Object frame metres -> NOCS ``o = X_obj / [l, h, w]``. dims_hwl broadcasts against x_obj[..., 3]."""
    return np.asarray(x_obj, np.float64) / dims_hwl_to_lhw(dims_hwl)


def nocs_to_obj(nocs, dims_hwl):
    """NOCS -> object frame metres ``X_obj = o * [l, h, w]``."""
    return np.asarray(nocs, np.float64) * dims_hwl_to_lhw(dims_hwl)


def split_p2(P2):
    """Split ``P2 = K [I | b]`` into the intrinsics K [3, 3] and the offset ``b = K^-1 P2[:, 3]`` [3].

    For KITTI's camera 2, b is about 6 cm along x; projecting ``X`` with P2 equals projecting ``X + b``
    with K, so PnP in normalized coordinates must add b."""
    P2 = np.asarray(P2, np.float64)
    K = P2[..., :3, :3]
    b = np.linalg.solve(K, P2[..., :3, 3:4])[..., 0]
    return K, b


def project_rect_to_image(x_cam, P2):
    """Project camera-frame points with P2. x_cam: [..., 3] -> (uv [..., 2], depth [...]).

    depth is the homogeneous coordinate (z + b_z); points at or behind the camera give non-finite or
    negative depth and should be masked by the caller."""
    x = np.asarray(x_cam, np.float64)
    P2 = np.asarray(P2, np.float64)
    h = x @ P2[:3, :3].T + P2[:3, 3]
    depth = h[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = h[..., :2] / depth[..., None]
    return uv, depth


def image_to_normalized(uv, K):
    """Pixels -> normalized image points ``K^-1 [u, v, 1]`` (first two components)."""
    uv = np.asarray(uv, np.float64)
    K = np.asarray(K, np.float64)
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * (uv[..., 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y], -1)


def pixel_rays_cam(uv, P2):
    """Rays through pixel centres of image 2, in the camera frame.

    Returns (origin [3], directions [..., 3] unit). The origin is ``-b`` (camera 2's centre in the rect
    frame) so that ``origin + t * dir`` projects onto uv for every t > 0."""
    K, b = split_p2(P2)
    n = image_to_normalized(uv, K)
    d = np.concatenate([n, np.ones(n.shape[:-1] + (1,))], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return -b, d


def velo_to_rect(pts_velo, R0_rect, Tr_velo_to_cam):
    """Lidar frame -> rectified camera frame: ``X_rect = R0_rect (Tr_velo_to_cam [x; 1])``. [..., 3]."""
    p = np.asarray(pts_velo, np.float64)[..., :3]
    Tr = np.asarray(Tr_velo_to_cam, np.float64)
    return (p @ Tr[:3, :3].T + Tr[:3, 3]) @ np.asarray(R0_rect, np.float64).T


def rect_to_velo(pts_rect, R0_rect, Tr_velo_to_cam):
    """Rectified camera frame -> Lidar frame (inverse of :func:`velo_to_rect`)."""
    p = np.asarray(pts_rect, np.float64)
    R0 = np.asarray(R0_rect, np.float64)
    Tr = np.asarray(Tr_velo_to_cam, np.float64)
    cam = p @ np.linalg.inv(R0).T
    return (cam - Tr[:3, 3]) @ np.linalg.inv(Tr[:3, :3]).T


def ray_box_intersection_obj(origins, dirs, half_extents):
    """Slab intersection of rays with an axis-aligned box centred at the origin (object frame).

    origins, dirs: [..., 3]; half_extents: broadcastable [..., 3] (0.5 for the NOCS cube).
    Returns (t_near [...], t_far [...], hit [...] bool); hit requires t_far > max(t_near, 0).
    Rays parallel to a slab are handled through IEEE infinities."""
    o = np.asarray(origins, np.float64)
    d = np.asarray(dirs, np.float64)
    he = np.asarray(half_extents, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0 = (-he - o) * inv
        t1 = (he - o) * inv
    # 0 * inf = nan for rays on a slab boundary: treat as inside that slab.
    lo = np.where(np.isnan(t0), -np.inf, np.minimum(t0, t1))
    hi = np.where(np.isnan(t1), np.inf, np.maximum(t0, t1))
    t_near = lo.max(-1)
    t_far = hi.min(-1)
    hit = t_far > np.maximum(t_near, 0.0)
    return t_near, t_far, hit


def alpha_from_ry(ry, x, z):
    """Observation angle: ``alpha = ry - atan2(x, z)``, wrapped to [-pi, pi)."""
    return wrap_angle(np.asarray(ry) - np.arctan2(x, z))


def ry_from_alpha(alpha, x, z):
    """Inverse of :func:`alpha_from_ry`: ``ry = alpha + atan2(x, z)``, wrapped."""
    return wrap_angle(np.asarray(alpha) + np.arctan2(x, z))


def flip_nocs_horizontal(nocs):
    """NOCS under a horizontal image flip.

    Flipping the image mirrors camera x (x -> -x). A car at yaw ry becomes a car at yaw ``pi - ry``, and
    since ``diag(-1, 1, 1) R_y(ry) = R_y(pi - ry) diag(1, 1, -1)``, the point seen at a pixel has NOCS
    ``(o_x, o_y, -o_z)`` in the flipped car's frame: only the lateral (width) axis changes sign."""
    n = np.array(nocs, dtype=np.result_type(np.asarray(nocs).dtype, np.float32), copy=True)
    n[..., 2] = -n[..., 2]
    return n


def flip_ry_horizontal(ry):
    """Yaw under a horizontal image flip: ``ry -> pi - ry`` (wrapped)."""
    return wrap_angle(np.pi - np.asarray(ry, np.float64))


def box2d_from_corners(corners_cam, P2, image_size=None):
    """2D box [x1, y1, x2, y2] of projected 3D corners, clipped to image_size=(W, H) when given.

    corners_cam: [..., 8, 3]. Corners behind the camera are not handled (callers clip boxes first)."""
    uv, _ = project_rect_to_image(corners_cam, P2)
    box = np.concatenate([uv.min(-2), uv.max(-2)], -1)
    if image_size is not None:
        W, H = image_size
        box[..., [0, 2]] = np.clip(box[..., [0, 2]], 0, W - 1)
        box[..., [1, 3]] = np.clip(box[..., [1, 3]], 0, H - 1)
    return box
