"""KITTI's real calibration (training frame 000000 of the object benchmark), embedded as constants.

The synthetic world uses exactly these matrices for every frame, so that geometry learnt on it transfers
to KITTI. The Lidar pose in the rectified camera frame is derived from ``Tr_velo_to_cam`` and ``R0_rect``.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from neurocs.data.kitti import Calib

IMAGE_W = 1242  # pixels, image 2 width
IMAGE_H = 375   # pixels, image 2 height

_P0 = [7.070493e+02, 0.0, 6.040814e+02, 0.0, 0.0, 7.070493e+02, 1.805066e+02, 0.0, 0.0, 0.0, 1.0, 0.0]
_P1 = [7.070493e+02, 0.0, 6.040814e+02, -3.797842e+02, 0.0, 7.070493e+02, 1.805066e+02, 0.0, 0.0, 0.0, 1.0, 0.0]
_P2 = [7.070493e+02, 0.0, 6.040814e+02, 4.575831e+01, 0.0, 7.070493e+02, 1.805066e+02, -3.454157e-01,
       0.0, 0.0, 1.0, 4.981016e-03]
_P3 = [7.070493e+02, 0.0, 6.040814e+02, -3.341081e+02, 0.0, 7.070493e+02, 1.805066e+02, 2.330660e+00,
       0.0, 0.0, 1.0, 3.201153e-03]
_R0 = [9.999128e-01, 1.009263e-02, -8.511932e-03, -1.012729e-02, 9.999406e-01, -4.037671e-03,
       8.470675e-03, 4.123522e-03, 9.999556e-01]
_TR_VELO = [6.927964e-03, -9.999722e-01, -2.757829e-03, -2.457729e-02, -1.162982e-03, 2.749836e-03,
            -9.999955e-01, -6.127237e-02, 9.999753e-01, 6.931141e-03, -1.143899e-03, -3.321029e-01]
_TR_IMU = [9.999976e-01, 7.553071e-04, -2.035826e-03, -8.086759e-01, -7.854027e-04, 9.998898e-01,
           -1.482298e-02, 3.195559e-01, 2.024406e-03, 1.482454e-02, 9.998881e-01, -7.997231e-01]


def kitti_calib() -> Calib:
    """The embedded KITTI calibration (fresh arrays on every call)."""
    m = lambda v, r, c: np.array(v, np.float64).reshape(r, c)  # noqa: E731
    return Calib(P0=m(_P0, 3, 4), P1=m(_P1, 3, 4), P2=m(_P2, 3, 4), P3=m(_P3, 3, 4), R0_rect=m(_R0, 3, 3),
                 Tr_velo_to_cam=m(_TR_VELO, 3, 4), Tr_imu_to_velo=m(_TR_IMU, 3, 4))


class LidarPose(NamedTuple):
    origin_rect: np.ndarray   # [3] Lidar centre in the rectified camera frame, metres
    R_velo_to_rect: np.ndarray  # [3, 3] rotation of Lidar-frame directions into the rect frame


def lidar_pose(calib: Calib) -> LidarPose:
    """Lidar centre and orientation in the rect frame: ``X_rect = R0 (R_tr x + t_tr)``."""
    R = calib.R0_rect @ calib.Tr_velo_to_cam[:, :3]
    o = calib.R0_rect @ calib.Tr_velo_to_cam[:, 3]
    return LidarPose(origin_rect=o, R_velo_to_rect=R)
