"""Layout of one synthetic frame: road, sidewalks, buildings, trees, cars, pedestrians, poles, boxes.

Road frame: (lat, y, lon) with lon along the road, lat to its right, y down; the camera frame is
``X_cam = R_y(psi) @ [lat - cam_lat, y, lon]`` (psi = road heading relative to the camera, small). The road
surface is the plane y = camera_height. Traffic drives on the right: lanes with lat > 0 go along +lon
(camera ry = psi - pi/2), lanes with lat < 0 come towards the camera (ry = psi + pi/2); crossing cars on
a cross street have ry = psi or psi + pi.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from neurocs import geometry as G
from neurocs.configs.synth import SynthConfig
from neurocs.synth import meshes as M
from neurocs.synth.calib import IMAGE_H, IMAGE_W

# paint colours (linear-ish RGB in [0, 1]) and their frequencies: white, silver, grey, black, blue, red, ...
_PAINTS = np.array([[0.80, 0.80, 0.80], [0.58, 0.60, 0.62], [0.33, 0.34, 0.36], [0.05, 0.05, 0.06],
                    [0.08, 0.14, 0.32], [0.50, 0.06, 0.06], [0.15, 0.25, 0.15], [0.55, 0.45, 0.30],
                    [0.75, 0.62, 0.10], [0.30, 0.45, 0.60]])
_PAINT_P = np.array([0.2, 0.18, 0.16, 0.16, 0.08, 0.08, 0.04, 0.04, 0.02, 0.04])


@dataclass
class SceneObject:
    """One object of a frame, with its mesh in the camera frame."""
    kind: str                    # "car", "ped", "misc" (labelled) or "bg" (background, unlabelled)
    vertices: np.ndarray         # [V, 3] float64 camera frame
    triangles: np.ndarray        # [T, 3] int32
    material: np.ndarray         # [T] int8
    label_type: str = ""         # KITTI type for labelled objects: Car, Pedestrian, Misc
    dims_hwl: np.ndarray | None = None   # [3] box dims (labelled objects)
    center: np.ndarray | None = None     # [3] box centre, camera frame
    ry: float = 0.0                      # yaw about camera y
    car: M.CarModel | None = None        # car model (materials, stations)
    colour: np.ndarray | None = None     # [3] paint / clothing colour
    vertex_normals: np.ndarray | None = None  # [V, 3] camera frame, smooth shading (cars)
    part: np.ndarray | None = None       # [T] int32 component index (background: one per building, tree, ...)


@dataclass
class Layout:
    """Everything about one frame's world."""
    psi: float                   # road heading relative to the camera (radians)
    cam_lat: float               # camera's lateral position in the road frame
    road_half: float             # lat extent of the asphalt (driving lanes + parking lane)
    lane_width: float
    lanes: int                   # lanes per direction
    sidewalk: float              # sidewalk width
    intersection: tuple | None   # (lon0, lon1) of a cross street, or None
    sun: np.ndarray              # [3] unit vector towards the sun, camera frame
    sky_top: np.ndarray          # [3] zenith colour
    sky_horizon: np.ndarray      # [3] horizon colour
    asphalt: np.ndarray          # [3] asphalt colour
    objects: list                # [SceneObject]
    ground_y: float = 1.65       # camera-frame y of the road plane

    def road_coords(self, x_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points [N, 3] -> (lat [N], lon [N])."""
        c, s = np.cos(self.psi), np.sin(self.psi)
        lat = c * x_cam[:, 0] - s * x_cam[:, 2] + self.cam_lat
        lon = s * x_cam[:, 0] + c * x_cam[:, 2]
        return lat, lon


def _road_to_cam(psi, cam_lat, p_road):
    p = np.asarray(p_road, np.float64).copy()
    p[..., 0] -= cam_lat
    return p @ G.yaw_to_rotation(psi).T


def _vertex_normals(v, t):
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, t[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


def _footprint(center, dims_hwl, ry, margin):
    """BEV rectangle (centre xz [2], axes [2, 2], half extents [2])."""
    c, s = np.cos(ry), np.sin(ry)
    ax = np.array([[c, -s], [s, c]])  # object x -> (x, z) = (c, -s); object z -> (s, c)
    return np.array([center[0], center[2]]), ax, np.array([dims_hwl[2] / 2 + margin, dims_hwl[1] / 2 + margin])


def rects_overlap(a, b) -> bool:
    """Separating-axis test of two oriented BEV rectangles from :func:`_footprint`."""
    ca, axa, ha = a
    cb, axb, hb = b
    d = cb - ca
    for ax in (axa[0], axa[1], axb[0], axb[1]):
        ra = ha[0] * abs(ax @ axa[0]) + ha[1] * abs(ax @ axa[1])
        rb = hb[0] * abs(ax @ axb[0]) + hb[1] * abs(ax @ axb[1])
        if abs(d @ ax) > ra + rb:
            return False
    return True


def _in_view(center, dims_hwl, ry, P2) -> bool:
    corners = G.obj_to_cam(G.box_corners_obj(dims_hwl), center, ry)
    if corners[:, 2].min() < 0.3:
        return False
    uv, _ = G.project_rect_to_image(corners, P2)
    return uv[:, 0].max() > 0 and uv[:, 0].min() < IMAGE_W - 1 and uv[:, 1].max() > 0 and uv[:, 1].min() < IMAGE_H - 1


def _labelled(kind, label_type, model, center, ry, colour=None, car=None):
    """Place a model. Dims, bottom-centre location and ry are rounded to the label files' 2 decimals
    first (the mesh is rescaled to the rounded box), so the written labels are the exact truth."""
    dims = np.round(np.asarray(model.dims_hwl, np.float64), 2)
    model = model.scaled(dims)
    if car is not None:
        car = model
    loc = np.round(G.center_to_bottom_center(np.asarray(center, np.float64), dims), 2)
    center = G.bottom_center_to_center(loc, dims)
    ry = float(np.round(ry, 2))
    R = G.yaw_to_rotation(ry)
    v = model.mesh.vertices @ R.T + center
    vn = _vertex_normals(v, model.mesh.triangles) if car is not None else None
    return SceneObject(kind, v, model.mesh.triangles, model.mesh.material, label_type, np.asarray(model.dims_hwl),
                       np.asarray(center, np.float64), float(ry), car, colour, vn)


def sample_layout(cfg: SynthConfig, rng: np.random.Generator, P2: np.ndarray) -> Layout:
    """Sample one frame's world (deterministic given rng)."""
    lw, nl = cfg.lane_width, cfg.lanes_each_way
    park = rng.uniform(2.0, 2.6) if rng.random() < 0.85 else 0.0
    road_half = nl * lw + park
    ego_lane = int(rng.integers(0, nl))
    cam_lat = lw * (ego_lane + 0.5) + rng.normal(0, 0.25)
    psi = float(np.clip(rng.normal(0, cfg.road_yaw_std), -0.1, 0.1))
    sidewalk = rng.uniform(2.5, 5.0)
    inter = None
    if rng.random() < cfg.intersection_prob:
        c = rng.uniform(18, 45)
        inter = (c - rng.uniform(5, 7), c + rng.uniform(5, 7))
    el, az = np.deg2rad(rng.uniform(25, 65)), rng.uniform(-np.pi, np.pi)
    sun = np.array([np.cos(el) * np.sin(az), -np.sin(el), np.cos(el) * np.cos(az)])
    sky_top = np.array([0.35, 0.55, 0.85]) * rng.uniform(0.8, 1.1) + rng.normal(0, 0.03, 3)
    sky_hor = np.array([0.82, 0.86, 0.9]) * rng.uniform(0.85, 1.05)
    asphalt = np.array([0.26, 0.26, 0.27]) * rng.uniform(0.75, 1.2)
    lay = Layout(psi, cam_lat, road_half, lw, nl, sidewalk, inter, sun, np.clip(sky_top, 0, 1), sky_hor, asphalt, [], cfg.camera_height)
    road = lambda p: _road_to_cam(psi, cam_lat, p)  # noqa: E731
    yg = cfg.camera_height
    objs: list[SceneObject] = []
    feet: list = [_footprint(road([cam_lat, yg, -1.5]), np.array([1.5, 1.9, 5.0]), psi - np.pi / 2, 0.3)]

    def lon_ok(lon0, lon1):
        return inter is None or lon1 < inter[0] or lon0 > inter[1]

    # ---------------- cars
    n_cars = int(rng.integers(cfg.cars_min, cfg.cars_max + 1))
    placed: list = []  # (kind, lat, lon, length) of the cars placed so far
    for _ in range(n_cars):
        shape = M.sample_car_shape(rng)
        car = M.build_car(shape)
        h, w, l = car.dims_hwl
        for _try in range(25):
            u = rng.random()
            lon = cfg.dist_min + (cfg.dist_max - cfg.dist_min) * rng.beta(1.2, 1.6)
            follow = rng.random() < cfg.queue_prob
            gap = rng.uniform(0.6, 3.0)
            if u < cfg.parked_fraction and park > 0:
                side = 1 if rng.random() < 0.6 else -1
                lat = side * (nl * lw + park / 2 + rng.normal(0, 0.12))
                rho = (-np.pi / 2 if side > 0 else np.pi / 2) + rng.normal(0, 0.04)
                if rng.random() < 0.15:
                    rho += np.pi  # parked against the traffic direction
                row = [q for q in placed if q[0] == "parked" and np.sign(q[1]) == side]
                if follow and row:  # parked rows: bumper to bumper behind or ahead of a parked car
                    q = row[int(rng.integers(len(row)))]
                    lon = q[2] + rng.choice([-1, 1]) * (q[3] / 2 + l / 2 + gap)
                kind = "parked"
            elif u < cfg.parked_fraction + cfg.crossing_fraction and inter is not None:
                lon = rng.uniform(inter[0] + 1.5, inter[1] - 1.5)
                lat = rng.uniform(-road_half - 12, road_half + 12)
                rho = (0.0 if rng.random() < 0.5 else np.pi) + rng.normal(0, 0.05)
                kind = "crossing"
            else:
                d = 1 if rng.random() < 0.55 else -1
                lane = int(rng.integers(0, nl))
                lat = d * lw * (lane + 0.5) + rng.normal(0, 0.25)
                rho = (-np.pi / 2 if d > 0 else np.pi / 2) + rng.normal(0, 0.03)
                if rng.random() < 0.06:
                    rho += rng.normal(0, 0.5)  # lane change / turning
                row = [q for q in placed if q[0] == "driving" and abs(q[1] - lat) < lw / 2]
                if follow and row:  # traffic queues: a few metres behind or ahead of a car in the lane
                    q = row[int(rng.integers(len(row)))]
                    lon = q[2] + rng.choice([-1, 1]) * (q[3] / 2 + l / 2 + 2 * gap + rng.uniform(0, 6))
                kind = "driving"
            ctr = road([lat, yg - h / 2, lon])
            ry = float(G.wrap_angle(psi + rho))
            if not (cfg.dist_min <= ctr[2] <= cfg.dist_max) or not _in_view(ctr, car.dims_hwl, ry, P2):
                continue
            fp = _footprint(ctr, car.dims_hwl, ry, 0.25)
            if any(rects_overlap(fp, f) for f in feet):
                continue
            feet.append(fp)
            placed.append((kind, lat, lon, l))
            colour = _PAINTS[rng.choice(len(_PAINTS), p=_PAINT_P)] * rng.uniform(0.85, 1.1) + rng.normal(0, 0.015, 3)
            objs.append(_labelled("car", "Car", car, ctr, ry, np.clip(colour, 0.02, 0.95), car))
            break

    # ---------------- labelled occluders on sidewalks (and a few pedestrians on the road)
    def place_small(model, kind, ltype, lat_fn, colour=None, face_road=False):
        for _try in range(15):
            lon = rng.uniform(3.0, 50.0)
            lat = lat_fn()
            rho = rng.uniform(-np.pi, np.pi) if not face_road else (np.pi / 2 * rng.choice([-1, 1]) + rng.normal(0, 0.3))
            h = model.dims_hwl[0]
            base = yg - (0.12 if abs(lat) > road_half else 0.0)
            if abs(lat) > road_half and not lon_ok(lon - 1.0, lon + 1.0):
                continue  # no sidewalk inside the cross street
            ctr = road([lat, base - h / 2, lon])
            ry = float(G.wrap_angle(psi + rho))
            corners = G.obj_to_cam(G.box_corners_obj(model.dims_hwl), ctr, ry)
            if corners[:, 2].min() < 0.5:
                continue
            fp = _footprint(ctr, model.dims_hwl, ry, 0.15)
            if any(rects_overlap(fp, f) for f in feet):
                continue
            feet.append(fp)
            objs.append(_labelled(kind, ltype, model, ctr, ry, colour))
            return

    def sidewalk_lat(lo=0.3, hi=None):
        hi = sidewalk - 0.3 if hi is None else hi
        return rng.choice([-1, 1]) * (road_half + rng.uniform(lo, hi))

    for _ in range(int(rng.integers(0, cfg.pedestrians_max + 1))):
        on_road = rng.random() < 0.12
        latf = (lambda: rng.uniform(-road_half, road_half)) if on_road else sidewalk_lat
        cloth = np.clip(rng.uniform(0.03, 0.7, 3) * rng.uniform(0.5, 1.0), 0, 1)
        place_small(M.build_pedestrian(rng), "ped", "Pedestrian", latf, cloth, face_road=on_road)
    for _ in range(int(rng.integers(0, cfg.poles_max + 1))):
        place_small(M.build_pole(rng), "misc", "Misc", lambda: sidewalk_lat(0.25, 0.45))
    for _ in range(int(rng.integers(0, cfg.boxes_max + 1))):
        place_small(M.build_box(rng), "misc", "Misc", sidewalk_lat, np.clip(rng.uniform(0.1, 0.6, 3), 0, 1))

    # ---------------- background: ground, sidewalks, buildings / walls, trees (unlabelled)
    bg: list[M.Mesh] = []
    L0, L1 = -20.0, 260.0
    gq = np.array([[-300, yg, L0], [300, yg, L0], [300, yg, L1], [-300, yg, L1]], np.float64)
    bg.append(M.Mesh(gq, np.array([[0, 2, 1], [0, 3, 2]], np.int32), np.full(2, M.ROAD, np.int8)))
    segs = [(L0, L1)] if inter is None else [(L0, inter[0]), (inter[1], L1)]
    for side in (-1, 1):
        for a, b in segs:
            lo_lat, hi_lat = sorted([side * road_half, side * (road_half + sidewalk)])
            bg.append(M.box_mesh([lo_lat, yg - 0.12, a], [hi_lat, yg + 0.01, b], M.SIDEWALK))
            lon = a
            while lon < b:
                blen = rng.uniform(8, 30)
                gap = rng.uniform(0, 6) if rng.random() < 0.5 else 0.0
                e = min(lon + blen, b)
                setback = rng.uniform(0, 3)
                f0 = road_half + sidewalk + setback
                if rng.random() < 0.78:
                    hgt, dep = rng.uniform(5, 20), rng.uniform(8, 15)
                    mat = M.BUILDING
                else:
                    hgt, dep = rng.uniform(0.8, 2.5), rng.uniform(0.2, 0.4)
                    mat = M.WALL
                lo_lat, hi_lat = sorted([side * f0, side * (f0 + dep)])
                if e - lon > 1.0:
                    bg.append(M.box_mesh([lo_lat, yg - hgt, lon], [hi_lat, yg + 0.01, e], mat))
                lon = e + gap
    n_trees = int(rng.integers(0, cfg.trees_max + 1))
    for _ in range(n_trees):
        tree = M.build_tree(rng)
        lat = rng.choice([-1, 1]) * (road_half + rng.uniform(0.8, max(sidewalk - 0.3, 0.9)))
        lon = rng.uniform(5, 90)
        if not lon_ok(lon - 3, lon + 3):
            continue
        base = yg - 0.12
        # keep trees clear of the labelled objects
        p = np.array([lat, base, lon])
        pc = road(p)
        cr = float(np.abs(tree.vertices[:, [0, 2]]).max())
        fp = _footprint(pc, np.array([1.0, 2 * cr, 2 * cr]), 0.0, 0.2)
        if any(rects_overlap(fp, f) for f in feet):
            continue
        bg.append(M.Mesh(tree.vertices + p, tree.triangles, tree.material))
    if bg:
        merged = M.Mesh.merge(bg)
        v = road(merged.vertices)
        part = np.concatenate([np.full(len(b.triangles), i, np.int32) for i, b in enumerate(bg)])
        objs.append(SceneObject("bg", v, merged.triangles, merged.material, part=part))
    lay.objects = objs
    return lay
