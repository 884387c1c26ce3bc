"""Procedural meshes of the synthetic world: a continuous car family, pedestrians, poles, boxes, trees.

All meshes are built in their own object frame (geometry.py convention: x along the length / heading,
y down, z along the width) and are left-right symmetric where it matters. A car's 3D box is the tight
axis-aligned box of its mesh: the mesh is re-centred so that the box centre is the origin and
``dims_hwl`` are its extents.

Car shape: a side profile (ground clearance with wheel arches below, nose / hood / windshield / roof /
rear window / deck / tail above) is lofted across the width with a rounded (super-elliptic) cross
section whose upper part (the greenhouse) tapers inwards (tumblehome), and whose plan view is rounded at
both ends; four cylinder wheels sit in the arches. Parameters are continuous; six body types (sedan,
hatchback, wagon, SUV, van, pickup) are points of the family around which instances are sampled.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# ------------------------------------------------------------------ materials (albedo / Lidar classes)
PAINT, GLASS, TYRE, RIM, UNDER, HEADLIGHT, TAILLIGHT, TRIM = 0, 1, 2, 3, 4, 5, 6, 7
ROAD, SIDEWALK, KERB, GROUND, BUILDING, WALL, TRUNK, FOLIAGE, POLE, BOXMAT, CLOTH, SKIN, HAIR, MARKING, WINDOW = range(8, 23)
N_MATERIALS = 23

BODY_TYPES = ("sedan", "hatchback", "wagon", "suv", "van", "pickup")
# prior probability of each body type
BODY_PROBS = np.array([0.34, 0.26, 0.15, 0.12, 0.07, 0.06])
# per type: mean (h, w, l) in metres; the mixture gives about KITTI's 1.53 / 1.63 / 3.88
_BODY_DIMS = np.array([[1.45, 1.62, 3.95], [1.47, 1.58, 3.45], [1.50, 1.63, 4.05],
                       [1.70, 1.72, 4.10], [1.85, 1.75, 4.30], [1.72, 1.78, 4.60]])
_DIM_STD = np.array([0.07, 0.07, 0.24])  # within-type std of h, w, l
# per type profile (fractions: heights of H from the ground, positions u of L from the front):
# nose_h, hood_h, deck_h, tail_h, u_ws0 (windshield base), u_roof0, u_roof1, u_deck0 (rear window base),
# u_wf, u_wr (wheel centres), tumble, clearance [m], wheel radius [m]
_PROFILES = np.array([
    # nose  hood  deck  tail  ws0   roof0 roof1 deck0  wf    wr   tumble clear  r
    [0.46, 0.62, 0.64, 0.55, 0.30, 0.46, 0.71, 0.84, 0.17, 0.80, 0.15, 0.15, 0.31],  # sedan
    [0.47, 0.61, 0.50, 0.58, 0.25, 0.43, 0.84, 0.97, 0.16, 0.83, 0.14, 0.15, 0.30],  # hatchback
    [0.46, 0.61, 0.50, 0.56, 0.28, 0.43, 0.93, 0.98, 0.16, 0.81, 0.13, 0.16, 0.31],  # wagon
    [0.52, 0.66, 0.55, 0.60, 0.26, 0.40, 0.90, 0.98, 0.17, 0.81, 0.11, 0.21, 0.36],  # suv
    [0.45, 0.53, 0.45, 0.50, 0.08, 0.20, 0.96, 0.99, 0.14, 0.82, 0.07, 0.17, 0.33],  # van
    [0.52, 0.65, 0.62, 0.62, 0.24, 0.37, 0.52, 0.53, 0.15, 0.80, 0.10, 0.22, 0.37],  # pickup
])
_PROFILE_STD = np.array([0.02, 0.02, 0.02, 0.02, 0.015, 0.015, 0.015, 0.008, 0.006, 0.006, 0.015, 0.015, 0.012])


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh in its object frame."""
    vertices: np.ndarray   # [V, 3] float64 metres
    triangles: np.ndarray  # [T, 3] int32
    material: np.ndarray   # [T] int8 per-triangle material (cars refine it per hit point)

    @staticmethod
    def merge(parts: list["Mesh"]) -> "Mesh":
        v, t, m, off = [], [], [], 0
        for p in parts:
            v.append(p.vertices)
            t.append(p.triangles + off)
            m.append(p.material)
            off += len(p.vertices)
        return Mesh(np.concatenate(v), np.concatenate(t).astype(np.int32), np.concatenate(m).astype(np.int8))


@dataclass(frozen=True)
class CarShape:
    """Continuous shape parameters of one car (see the module docstring)."""
    body_type: int         # index into BODY_TYPES (the centre this instance was sampled around)
    length: float          # metres, along x
    height: float          # metres, ground to roof
    width: float           # metres, body width (the box's w)
    profile: tuple         # the 13 profile numbers of _PROFILES (perturbed)


@dataclass(frozen=True)
class CarModel:
    """A built car: mesh (object frame, box-centred), its box and the functions its materials need."""
    mesh: Mesh
    dims_hwl: np.ndarray     # [3] tight box h, w, l
    n_body_tris: int         # triangles [0, n_body_tris) are the body, the rest the wheels
    station_x: np.ndarray    # [S] station x (object frame, decreasing from front to back)
    station_top: np.ndarray  # [S] object-frame y of the body top at each station
    station_bot: np.ndarray  # [S] object-frame y of the body bottom
    station_hw: np.ndarray   # [S] half-width at each station
    belt_y: float            # object-frame y of the belt line (glass above)
    roof_y: float            # object-frame y of the roof
    nose_y: float            # object-frame y of the front bumper top
    tail_y: float            # object-frame y of the rear lights' top
    pillars_x: tuple         # object-frame x of the B (and C) pillars
    greenhouse_x: tuple      # (x_front, x_back) of the side windows
    wheel_x: tuple           # (front, rear) wheel centre x
    wheel_y: float           # wheel centre y
    wheel_r: float           # tyre radius
    wheel_z: float           # |z| of the wheels' outer faces

    def scaled(self, dims_hwl) -> "CarModel":
        """The same car scaled per axis so that its tight box is exactly dims_hwl (h, w, l)."""
        d = np.asarray(dims_hwl, np.float64)
        sx, sy, sz = d[2] / self.dims_hwl[2], d[0] / self.dims_hwl[0], d[1] / self.dims_hwl[1]
        m = Mesh(self.mesh.vertices * np.array([sx, sy, sz]), self.mesh.triangles, self.mesh.material)
        return CarModel(m, d.copy(), self.n_body_tris, self.station_x * sx, self.station_top * sy,
                        self.station_bot * sy, self.station_hw * sz, self.belt_y * sy, self.roof_y * sy,
                        self.nose_y * sy, self.tail_y * sy, tuple(p * sx for p in self.pillars_x),
                        tuple(g * sx for g in self.greenhouse_x), tuple(w * sx for w in self.wheel_x),
                        self.wheel_y * sy, self.wheel_r * sy, self.wheel_z * sz)


def sample_car_shape(rng: np.random.Generator) -> CarShape:
    t = int(rng.choice(len(BODY_TYPES), p=BODY_PROBS))
    h, w, l = _BODY_DIMS[t] + _DIM_STD * rng.standard_normal(3)
    h, w, l = float(np.clip(h, 1.25, 2.3)), float(np.clip(w, 1.40, 2.0)), float(np.clip(l, 2.9, 5.6))
    prof = _PROFILES[t] + _PROFILE_STD * rng.standard_normal(len(_PROFILE_STD))
    # keep the profile positions ordered and the wheels within the body
    prof[4:8] = np.maximum.accumulate(np.clip(prof[4:8], 0.05, 0.995))
    prof[5] = max(prof[5], prof[4] + 0.05)
    prof[6] = max(prof[6], prof[5] + 0.08)
    prof[7] = max(prof[7], prof[6] + 0.005)
    prof[12] = float(np.clip(prof[12], 0.26, 0.42))
    return CarShape(t, l, h, w, tuple(float(x) for x in prof))


def _spow(x, p):
    return np.sign(x) * np.abs(x) ** p


def _cylinder(radius, length, n, axis_center, material_side, material_cap, cap_inner=None):
    """Cylinder along z centred at axis_center; optional inner cap ring of another material (rims)."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    cx, cy, cz = axis_center
    ring = np.stack([cx + radius * np.cos(ang), cy + radius * np.sin(ang)], -1)
    z0, z1 = cz - length / 2, cz + length / 2
    v = [np.column_stack([ring, np.full(n, z0)]), np.column_stack([ring, np.full(n, z1)]),
         np.array([[cx, cy, z0], [cx, cy, z1]])]
    i = np.arange(n)
    j = (i + 1) % n
    side = np.concatenate([np.stack([i, j, n + j], -1), np.stack([i, n + j, n + i], -1)])
    c0, c1 = 2 * n, 2 * n + 1
    cap0 = np.stack([np.full(n, c0), j, i], -1)
    cap1 = np.stack([np.full(n, c1), n + i, n + j], -1)
    tris = np.concatenate([side, cap0, cap1]).astype(np.int32)
    mat = np.concatenate([np.full(2 * n, material_side), np.full(2 * n, material_cap)]).astype(np.int8)
    return Mesh(np.concatenate(v), tris, mat)


def box_mesh(lo, hi, material) -> Mesh:
    """Axis-aligned box between corners lo and hi (12 outward-facing triangles)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    c = np.array([[(hi if (k >> a) & 1 else lo)[a] for a in range(3)] for k in range(8)])
    q = [(0, 2, 6, 4), (1, 5, 7, 3), (0, 4, 5, 1), (2, 3, 7, 6), (0, 1, 3, 2), (4, 6, 7, 5)]
    t = []
    for a, b, cc, d in q:
        t += [(a, b, cc), (a, cc, d)]
    return Mesh(c, np.array(t, np.int32)[:, [0, 2, 1]], np.full(12, material, np.int8))


def cylinder_mesh(radius, height, n, material, base_y=0.0) -> Mesh:
    """Vertical cylinder (axis = y, y down), from y = base_y up to base_y - height, centred at x = z = 0."""
    m = _cylinder(radius, height, n, (0.0, 0.0, 0.0), material, material)
    # built along z: rotate z -> -y (up), then shift so the bottom is at base_y
    v = m.vertices[:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])
    v[:, 1] += base_y - height / 2
    return Mesh(v, m.triangles, m.material)  # two reflections: winding unchanged


def icosphere(radius, subdiv, material, rng=None, bump=0.0) -> Mesh:
    """Icosphere with optional radial bumps (tree crowns)."""
    p = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
                  [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                  [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
                  [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdiv):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.reshape(3, -1).T + len(v)
        v = np.concatenate([v, mid])
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        ab, bc, ca = m[:, 0], m[:, 1], m[:, 2]
        f = np.concatenate([np.stack([a, ab, ca], 1), np.stack([b, bc, ab], 1), np.stack([c, ca, bc], 1),
                            np.stack([ab, bc, ca], 1)])
    r = np.full(len(v), radius)
    if rng is not None and bump > 0:
        r = r * (1 + bump * rng.uniform(-1, 1, len(v)))
    return Mesh(v * r[:, None], f.astype(np.int32), np.full(len(f), material, np.int8))


def build_car(shape: CarShape, n_stations: int = 72, n_ring: int = 36) -> CarModel:
    """Build the car mesh of ``shape`` (object frame, box-centred; see the module docstring). n_ring even."""
    L, H, W = shape.length, shape.height, shape.width
    (nose_h, hood_h, deck_h, tail_h, u_ws0, u_roof0, u_roof1, u_deck0, u_wf, u_wr, tumble, clear,
     r) = shape.profile
    # station positions u in [0, 1] (front to back), denser near the ends
    s = np.linspace(0, 1, n_stations)
    u = 0.5 - 0.5 * np.cos(np.pi * s) * 0.35 + (s - 0.5) * 0.65
    u = (u - u[0]) / (u[-1] - u[0])
    x_front = L / 2
    xs = x_front - u * L                                 # object-frame-like x (before re-centring)
    # top profile (height above ground)
    kp_u = [0.0, 0.035, u_ws0, u_roof0, u_roof1, u_deck0, 0.985, 1.0]
    kp_h = [nose_h * H, hood_h * H - 0.04, hood_h * H, H, H - 0.02, deck_h * H, deck_h * H - 0.01, tail_h * H]
    if u_deck0 >= 0.985:
        kp_u, kp_h = kp_u[:6] + [1.0], kp_h[:5] + [deck_h * H, tail_h * H]
        kp_u[5] = min(kp_u[5], 0.99)
    top = np.interp(u, kp_u, kp_h)
    # soften the profile corners with a short moving average over a fine grid
    uf = np.linspace(0, 1, 801)
    tf = np.interp(uf, kp_u, kp_h)
    k = 9
    tf = np.convolve(np.pad(tf, k, mode="edge"), np.ones(2 * k + 1) / (2 * k + 1), mode="same")[k:-k]
    tf = np.maximum(tf, np.interp(uf, kp_u, kp_h) - 0.06)
    top = np.interp(u, uf, tf)
    top[top.argmax()] = H  # the roof height is exactly H
    top = np.minimum(top, H)
    # bottom profile: clearance, raised overhangs, wheel arches
    bot = clear + 0.08 * np.clip((np.abs(u - 0.5) - 0.38) / 0.12, 0, 1)
    ra = r + 0.045
    wheel_x = (x_front - u_wf * L, x_front - u_wr * L)
    for wx in wheel_x:
        dx = xs - wx
        inside = np.abs(dx) < ra
        bot = np.where(inside, np.maximum(bot, r + np.sqrt(np.maximum(ra ** 2 - dx ** 2, 0))), bot)
    bot = np.minimum(bot, top - 0.1)
    # plan-view rounding at both ends
    kk = np.clip((np.abs(u - 0.5) - 0.44) / 0.06, 0, 1)
    hw = W / 2 * (1 - 0.12 * kk ** 2)
    belt = max(hood_h, deck_h) * H + 0.03
    # ring (super-ellipse) around each station; j = 0 at +z side mid-height, counter-clockwise (z, up)
    th = np.linspace(0, 2 * np.pi, n_ring, endpoint=False)
    cz, sz = _spow(np.cos(th), 2 / 5.0), _spow(np.sin(th), 2 / 5.0)
    mirror = (n_ring // 2 - np.arange(n_ring)) % n_ring  # theta -> pi - theta: z -> -z (exact symmetry)
    cz, sz = (cz - cz[mirror]) / 2, (sz + sz[mirror]) / 2
    mid, half = (top + bot) / 2, (top - bot) / 2
    hgt = mid[:, None] + half[:, None] * sz[None, :]                    # [S, R] height above ground
    taper = 1 - tumble * np.clip((hgt - belt) / max(H - belt, 1e-3), 0, 1)
    zz = hw[:, None] * cz[None, :] * taper                              # [S, R]
    # the end stations shrink slightly towards their centre (rounded nose and tail)
    shrink = np.ones(n_stations)
    shrink[0] = shrink[-1] = 0.93
    zz = zz * shrink[:, None]
    hgt = mid[:, None] + (hgt - mid[:, None]) * shrink[:, None]
    verts = np.stack([np.repeat(xs[:, None], n_ring, 1), hgt, zz], -1).reshape(-1, 3)
    S, R = n_stations, n_ring
    si, rj = np.meshgrid(np.arange(S - 1), np.arange(R), indexing="ij")
    a = si * R + rj
    b = si * R + (rj + 1) % R
    c = (si + 1) * R + (rj + 1) % R
    d = (si + 1) * R + rj
    tris = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    cf, cb = len(verts), len(verts) + 1
    verts = np.concatenate([verts, [[xs[0], mid[0], 0.0], [xs[-1], mid[-1], 0.0]]])
    j = np.arange(R)
    capf = np.stack([np.full(R, cf), j, (j + 1) % R], -1)
    capb = np.stack([np.full(R, cb), (S - 1) * R + (j + 1) % R, (S - 1) * R + j], -1)
    tris = np.concatenate([tris, capf, capb]).astype(np.int32)
    body = Mesh(verts, tris[:, [0, 2, 1]], np.full(len(tris), PAINT, np.int8))
    # wheels: tyre width ~0.2 m, outer face 1.5 cm inside the body side
    tw = 0.19 + 0.02 * (W - 1.6)
    wz = W / 2 * 0.985 - 0.015
    wheels = []
    for wx in wheel_x:
        for sgn in (1, -1):
            wheels.append(_cylinder(r, tw, 20, (wx, r, sgn * (wz - tw / 2)), TYRE, TYRE))
    mesh = Mesh.merge([body] + wheels)
    # to object frame: y down, re-centre on the tight box
    v = mesh.vertices * np.array([1.0, -1.0, 1.0])
    lo, hi = v.min(0), v.max(0)
    ctr = (lo + hi) / 2
    v = v - ctr
    ext = hi - lo
    mesh = Mesh(v, mesh.triangles[:, [0, 2, 1]], mesh.material)  # y flip reverses the winding
    dims = np.array([ext[1], ext[2], ext[0]])
    greenhouse = (x_front - (u_ws0 + 0.02) * L - ctr[0], x_front - (u_deck0 - 0.01) * L - ctr[0])
    pill = [(u_roof0 + u_roof1) / 2]
    if u_roof1 - u_roof0 > 0.4:
        pill = [u_roof0 + (u_roof1 - u_roof0) * 0.36, u_roof0 + (u_roof1 - u_roof0) * 0.72]
    return CarModel(
        mesh=mesh, dims_hwl=dims, n_body_tris=len(body.triangles),
        station_x=xs - ctr[0], station_top=-top - ctr[1], station_bot=-bot - ctr[1], station_hw=hw,
        belt_y=-belt - ctr[1], roof_y=-H - ctr[1], nose_y=-nose_h * H - ctr[1], tail_y=-tail_h * H - ctr[1],
        pillars_x=tuple(x_front - p * L - ctr[0] for p in pill), greenhouse_x=greenhouse,
        wheel_x=tuple(wx - ctr[0] for wx in wheel_x), wheel_y=-r - ctr[1], wheel_r=r, wheel_z=wz)


def car_materials(car: CarModel, p_obj: np.ndarray, n_obj: np.ndarray, prim: np.ndarray) -> np.ndarray:
    """Material of each hit on a car from its object-frame point and normal.

    p_obj, n_obj: [N, 3] object frame; prim: [N] triangle index -> [N] int8 material."""
    x, y, z = p_obj[:, 0], p_obj[:, 1], p_obj[:, 2]
    nx, ny, nz = n_obj[:, 0], n_obj[:, 1], n_obj[:, 2]
    out = np.full(len(x), PAINT, np.int8)
    wheel = prim >= car.n_body_tris
    sx = car.station_x[::-1]
    top = np.interp(x, sx, car.station_top[::-1])
    hw = np.interp(x, sx, car.station_hw[::-1])
    az = np.abs(z)
    # glass: above the belt, below the roof skin, inside the greenhouse, away from the pillars
    gx0, gx1 = car.greenhouse_x
    g = (y < car.belt_y - 0.02) & (y > top + 0.045) & (x < gx0) & (x > gx1)
    side = np.abs(nz) > 0.55
    for px in car.pillars_x:
        g &= ~(side & (np.abs(x - px) < 0.055))
    slope = ~side & (ny < 0.2)
    g_slope = slope & (y < car.belt_y - 0.02) & (y > car.roof_y + 0.04) & (az < 0.80 * hw)
    g_slope &= (x < gx0 + 0.35) & (x > gx1 - 0.35)
    out[(g & side) | g_slope] = GLASS
    # lights and grille on the front / back faces
    front, back = nx > 0.55, nx < -0.55
    out[front & (y > car.nose_y + 0.02) & (y < car.nose_y + 0.15) & (az > 0.52 * hw) & (az < 0.9 * hw)] = HEADLIGHT
    out[front & (y > car.nose_y + 0.17) & (y < car.nose_y + 0.32) & (az < 0.45 * hw)] = TRIM
    out[back & (y > car.tail_y + 0.01) & (y < car.tail_y + 0.14) & (az > 0.6 * hw) & (az < 0.93 * hw)] = TAILLIGHT
    # underbody and arch interiors
    out[ny > 0.6] = UNDER
    # wheels: rim disc on the outer faces
    wx = np.where(np.abs(x - car.wheel_x[0]) < np.abs(x - car.wheel_x[1]), car.wheel_x[0], car.wheel_x[1])
    rad = np.hypot(x - wx, y - car.wheel_y)
    out[wheel] = TYRE
    out[wheel & (np.abs(nz) > 0.9) & (rad < 0.62 * car.wheel_r)] = RIM
    return out


@dataclass(frozen=True)
class SimpleModel:
    """A non-car object (pedestrian, pole, box): mesh box-centred in its object frame and its box."""
    mesh: Mesh
    dims_hwl: np.ndarray  # [3]

    def scaled(self, dims_hwl) -> "SimpleModel":
        """The same object scaled per axis so that its tight box is exactly dims_hwl (h, w, l)."""
        d = np.asarray(dims_hwl, np.float64)
        s = np.array([d[2] / self.dims_hwl[2], d[0] / self.dims_hwl[0], d[1] / self.dims_hwl[1]])
        return SimpleModel(Mesh(self.mesh.vertices * s, self.mesh.triangles, self.mesh.material), d.copy())


def _centre_model(mesh: Mesh) -> SimpleModel:
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    ext = hi - lo
    return SimpleModel(Mesh(mesh.vertices - (lo + hi) / 2, mesh.triangles, mesh.material),
                       np.array([ext[1], ext[2], ext[0]]))


def build_pedestrian(rng: np.random.Generator) -> SimpleModel:
    """Boxy pedestrian facing +x: legs, torso, arms, head; about 1.5-1.95 m tall."""
    h = float(np.clip(rng.normal(1.74, 0.09), 1.5, 1.95))
    sw = 0.22 * h / 1.75                      # half shoulder width
    leg = 0.47 * h
    stride = rng.uniform(-0.18, 0.18)
    parts = [box_mesh([-0.08 + stride, -leg, 0.03], [0.08 + stride, 0, 0.15], CLOTH),
             box_mesh([-0.08 - stride, -leg, -0.15], [0.08 - stride, 0, -0.03], CLOTH),
             box_mesh([-0.11, -0.82 * h, -sw], [0.11, -leg, sw], CLOTH),
             box_mesh([-0.05, -0.81 * h, sw], [0.05, -0.45 * h, sw + 0.09], CLOTH),
             box_mesh([-0.05, -0.81 * h, -sw - 0.09], [0.05, -0.45 * h, -sw], CLOTH)]
    head = icosphere(0.1 * h / 1.75, 1, SKIN)
    head = Mesh(head.vertices + np.array([0.0, -0.88 * h, 0.0]), head.triangles, head.material)
    parts.append(head)
    hair = icosphere(0.1 * h / 1.75 + 0.01, 1, HAIR)
    hv = hair.vertices + np.array([-0.015, -0.9 * h, 0.0])
    keep = hair.vertices[:, 1] < 0.0  # upper half only (y down)
    tri_keep = keep[hair.triangles].all(1)
    parts.append(Mesh(hv, hair.triangles[tri_keep], hair.material[tri_keep]))
    m = Mesh.merge(parts)
    # convert "up = -y" construction (already y down: heights negative) -- nothing to flip
    return _centre_model(m)


def build_pole(rng: np.random.Generator) -> SimpleModel:
    r = rng.uniform(0.05, 0.12)
    h = rng.uniform(2.8, 7.0)
    return _centre_model(cylinder_mesh(r, h, 12, POLE))


def build_box(rng: np.random.Generator) -> SimpleModel:
    l, w, h = rng.uniform(0.5, 1.3), rng.uniform(0.5, 1.0), rng.uniform(0.6, 1.3)
    return _centre_model(box_mesh([-l / 2, -h, -w / 2], [l / 2, 0, w / 2], BOXMAT))


def build_tree(rng: np.random.Generator) -> Mesh:
    """Tree with its base at the origin (y down): trunk cylinder and a bumpy crown. Not box-centred."""
    th = rng.uniform(2.0, 4.0)
    trunk = cylinder_mesh(rng.uniform(0.12, 0.25), th + 0.5, 10, TRUNK)
    cr = rng.uniform(1.5, 3.2)
    crown = icosphere(cr, 2, FOLIAGE, rng, 0.12)
    crown = Mesh(crown.vertices * np.array([1.0, rng.uniform(0.8, 1.3), 1.0]) + np.array([0.0, -th - cr * 0.8, 0.0]),
                 crown.triangles, crown.material)
    return Mesh.merge([trunk, crown])
