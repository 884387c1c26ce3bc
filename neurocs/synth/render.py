"""Ray-cast sensors of the synthetic world: camera 2 (colour, instances, exact depth and NOCS, amodal
masks), the 64-beam Lidar and the simulated depth completion.

Everything is batched: one ``RaycastingScene.cast_rays`` call per frame for the camera (plus one for
sun shadows), one for the Lidar, and one small per-object scene for each labelled object's amodal mask
(restricted to the 2D box of its projected 3D box). Hit points are recomputed in float64 as
``origin + t * dir`` from open3d's float32 ``t_hit``.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from neurocs import geometry as G
from neurocs.synth import meshes as M
from neurocs.synth.calib import IMAGE_H, IMAGE_W
from neurocs.synth.scene import Layout

_INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID

# base albedo per material (cars, peds and boxes override with their colour)
_ALBEDO = np.zeros((M.N_MATERIALS, 3))
_ALBEDO[M.GLASS] = [0.05, 0.06, 0.07]
_ALBEDO[M.TYRE] = [0.035, 0.035, 0.035]
_ALBEDO[M.RIM] = [0.45, 0.46, 0.48]
_ALBEDO[M.UNDER] = [0.03, 0.03, 0.03]
_ALBEDO[M.HEADLIGHT] = [0.85, 0.85, 0.82]
_ALBEDO[M.TAILLIGHT] = [0.55, 0.04, 0.03]
_ALBEDO[M.TRIM] = [0.07, 0.07, 0.075]
_ALBEDO[M.SIDEWALK] = [0.50, 0.49, 0.47]
_ALBEDO[M.KERB] = [0.62, 0.61, 0.59]
_ALBEDO[M.GROUND] = [0.28, 0.33, 0.18]
_ALBEDO[M.TRUNK] = [0.25, 0.17, 0.10]
_ALBEDO[M.FOLIAGE] = [0.16, 0.30, 0.09]
_ALBEDO[M.POLE] = [0.42, 0.43, 0.44]
_ALBEDO[M.SKIN] = [0.70, 0.52, 0.42]
_ALBEDO[M.HAIR] = [0.10, 0.07, 0.05]
_ALBEDO[M.MARKING] = [0.85, 0.85, 0.82]
_ALBEDO[M.WINDOW] = [0.10, 0.12, 0.15]
_BUILDING_COLOURS = np.array([[0.62, 0.58, 0.52], [0.70, 0.66, 0.58], [0.55, 0.42, 0.35], [0.72, 0.72, 0.70],
                              [0.48, 0.47, 0.45], [0.66, 0.55, 0.40], [0.58, 0.62, 0.60]])
# Lidar reflectance per material (before the incidence term)
_REFLECT = np.full(M.N_MATERIALS, 0.2)
_REFLECT[[M.GLASS, M.TYRE, M.UNDER, M.TRIM]] = [0.05, 0.05, 0.05, 0.1]
_REFLECT[[M.HEADLIGHT, M.TAILLIGHT, M.MARKING]] = [0.9, 0.9, 0.75]
_REFLECT[[M.ROAD, M.SIDEWALK, M.GROUND, M.FOLIAGE]] = [0.12, 0.25, 0.3, 0.35]


@dataclass
class Hits:
    """Result of one cast: per ray hit distance, object index and triangle."""
    t: np.ndarray        # [N] float64 ray parameter (inf = miss)
    obj: np.ndarray      # [N] int64 object index into layout.objects (-1 = miss)
    prim: np.ndarray     # [N] int64 triangle index within that object
    bary: np.ndarray     # [N, 2] float32 barycentric (u, v) of the hit in the triangle
    normal: np.ndarray   # [N, 3] float32 geometric normal (camera frame, either sign)


def build_scene(objects, indices=None) -> tuple[o3d.t.geometry.RaycastingScene, np.ndarray]:
    """RaycastingScene of the given objects; returns (scene, gid -> object index array)."""
    scene = o3d.t.geometry.RaycastingScene(nthreads=1)
    idx = range(len(objects)) if indices is None else indices
    gmap = []
    for i in idx:
        o = objects[i]
        gid = scene.add_triangles(np.ascontiguousarray(o.vertices, np.float32),
                                  np.ascontiguousarray(o.triangles, np.uint32))
        assert gid == len(gmap), "open3d geometry ids are expected to be sequential"
        gmap.append(i)
    return scene, np.asarray(gmap, np.int64)


def cast(scene, gmap: np.ndarray, origin: np.ndarray, dirs: np.ndarray) -> Hits:
    """Cast rays origin [3] or [N, 3], dirs [N, 3] (unit) through the scene."""
    n = len(dirs)
    rays = np.empty((n, 6), np.float32)
    rays[:, :3] = origin
    rays[:, 3:] = dirs
    out = scene.cast_rays(rays)
    gid = out["geometry_ids"].numpy().astype(np.int64)
    hit = gid != _INVALID
    obj = np.where(hit, gmap[np.where(hit, gid, 0)] if len(gmap) else -1, -1)
    t = np.where(hit, out["t_hit"].numpy().astype(np.float64), np.inf)
    return Hits(t, obj, out["primitive_ids"].numpy().astype(np.int64), out["primitive_uvs"].numpy(),
                out["primitive_normals"].numpy())


def apply3(x: np.ndarray, M: np.ndarray, t=None) -> np.ndarray:
    """``x @ M.T (+ t)`` for tall x [N, 3] by columns (OpenBLAS is slow on N x 3 by 3 x 3 products)."""
    out = x[:, :1] * M[:, 0] + x[:, 1:2] * M[:, 1] + x[:, 2:3] * M[:, 2]
    return out if t is None else out + t


def dot3(x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``x @ v`` for x [N, 3], v [3]."""
    return x[:, 0] * v[0] + x[:, 1] * v[1] + x[:, 2] * v[2]


def _hash01(*ints) -> np.ndarray:
    """Deterministic pseudo-random numbers in [0, 1) from integer lattice coordinates."""
    h = np.zeros(np.broadcast(*ints).shape, np.uint64)
    for k, a in enumerate(ints):
        h ^= (np.asarray(a).astype(np.int64).astype(np.uint64) + np.uint64(0x9E3779B9 * (k + 1))) * np.uint64(0x85EBCA6B)
        h ^= h >> np.uint64(13)
        h *= np.uint64(0xC2B2AE35)
        h ^= h >> np.uint64(16)
    return (h & np.uint64(0xFFFFFF)).astype(np.float64) / float(0x1000000)


@functools.lru_cache(maxsize=1)
def _noise_texture() -> np.ndarray:
    """A fixed, tileable 256 x 256 smooth noise texture in [0, 1] (float32, read-only)."""
    t = np.random.default_rng(20230617).random((256, 256)).astype(np.float32)
    t = cv2.GaussianBlur(np.tile(t, (3, 3)), (0, 0), 2.0)[256:512, 256:512]
    t = (t - t.min()) / (t.max() - t.min())
    t.setflags(write=False)
    return t


def value_noise(x, y) -> np.ndarray:
    """Smooth 2D noise in [0, 1], about one feature per unit of x and y (bilinear texture lookup)."""
    tex = _noise_texture()
    x = np.asarray(x, np.float32) * 4.0
    y = np.asarray(y, np.float32) * 4.0
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    ix = ix.astype(np.int64) & 255
    iy = iy.astype(np.int64) & 255
    ix1, iy1 = (ix + 1) & 255, (iy + 1) & 255
    a, b, c, d = tex[iy, ix], tex[iy, ix1], tex[iy1, ix], tex[iy1, ix1]
    return (a + (b - a) * fx) * (1 - fy) + (c + (d - c) * fx) * fy


@dataclass
class Surface:
    """Surface properties at hit points."""
    material: np.ndarray  # [N] int8
    albedo: np.ndarray    # [N, 3]
    normal: np.ndarray    # [N, 3] unit, facing the ray origin
    nocs: np.ndarray      # [N, 3] float64 NOCS for car hits, 0 elsewhere


def surface(layout: Layout, hits: Hits, sel: np.ndarray, p: np.ndarray, dirs: np.ndarray) -> Surface:
    """Materials, albedo, shading normals and NOCS of the hits ``sel`` (indices) at points p [len(sel), 3]
    with ray directions dirs [len(sel), 3]. Hits are grouped by object (one sort) so each object works on
    contiguous slices."""
    n = len(sel)
    obj_all = hits.obj[sel]
    order = np.argsort(obj_all, kind="stable")
    sel, p, dirs = sel[order], p[order], dirs[order]
    obj, prim = obj_all[order], hits.prim[sel]
    mat = np.zeros(n, np.int8)
    alb = np.zeros((n, 3))
    nrm = hits.normal[sel].astype(np.float64)
    nocs = np.zeros((n, 3))
    bounds = np.searchsorted(obj, np.arange(len(layout.objects) + 1))
    for i, o in enumerate(layout.objects):
        k = slice(bounds[i], bounds[i + 1])
        if bounds[i] == bounds[i + 1]:
            continue
        pr, pk, dk = prim[k], p[k], dirs[k]
        if o.vertex_normals is not None:  # smooth shading: interpolate vertex normals
            tri = o.triangles[pr]
            uv = hits.bary[sel[k]].astype(np.float64)
            w0 = 1 - uv[:, 0] - uv[:, 1]
            vn = o.vertex_normals
            nrm[k] = w0[:, None] * vn[tri[:, 0]] + uv[:, :1] * vn[tri[:, 1]] + uv[:, 1:] * vn[tri[:, 2]]
        nk = nrm[k]
        nk /= np.sqrt(np.maximum(np.einsum("ij,ij->i", nk, nk), 1e-24))[:, None]
        nk *= np.where(np.einsum("ij,ij->i", nk, dk) > 0, -1.0, 1.0)[:, None]  # face the ray origin
        m = o.material[pr]
        if o.kind == "car":
            po = G.cam_to_obj(pk, o.center, o.ry)
            no = apply3(nk, G.yaw_to_rotation(o.ry).T)  # R^T n
            nocs[k] = G.obj_to_nocs(po, o.dims_hwl)
            m = M.car_materials(o.car, po, no, pr)
            a = _ALBEDO[m]
            a[m == M.PAINT] = o.colour
        elif o.kind in ("ped", "misc"):
            a = _ALBEDO[m]
            if o.colour is not None:
                po = G.cam_to_obj(pk, o.center, o.ry)
                cl = (m == M.CLOTH) | (m == M.BOXMAT)
                h = o.dims_hwl[0]
                legs = po[:, 1] > 0.5 * h - 0.47 * h if o.kind == "ped" else np.zeros(len(pr), bool)
                a[cl] = o.colour
                a[cl & legs] = o.colour * 0.5 + 0.04
            else:
                a[m == M.BOXMAT] = [0.3, 0.3, 0.3]
        else:
            m = m.copy()
            a = _ALBEDO[m]
            lat, lon = layout.road_coords(pk)
            part = o.part[pr] if o.part is not None else np.zeros(len(pr), np.int64)
            parts = np.arange(int(part.max()) + 1)
            road = m == M.ROAD
            if road.any():
                m, a = _road_albedo(layout, lat, lon, m, a, road)
            sw = np.flatnonzero(m == M.SIDEWALK)
            if len(sw):
                la, lo = lat[sw], lon[sw]
                kerb = np.abs(nk[sw, 1]) < 0.5
                tile = (np.abs(np.mod(lo, 0.6) - 0.3) > 0.28) | (np.abs(np.mod(la, 0.6) - 0.3) > 0.28)
                f = (0.9 + 0.15 * value_noise(la * 3, lo * 3)) * np.where(tile, 0.82, 1.0)
                a[sw] = np.where(kerb[:, None], _ALBEDO[M.KERB], a[sw] * f[:, None])
                m[sw[kerb]] = M.KERB
            bl = np.flatnonzero((m == M.BUILDING) | (m == M.WALL))
            if len(bl):
                pcol = _BUILDING_COLOURS[(_hash01(parts, 7) * len(_BUILDING_COLOURS)).astype(int)]
                pcol = pcol * (0.8 + 0.35 * _hash01(parts, 11))[:, None]
                pb = part[bl]
                yb = pk[bl, 1]
                a[bl] = pcol[pb] * (0.92 + 0.12 * value_noise(lon[bl] * 2, yb * 2))[:, None]
                hgt = layout.ground_y - yb  # height above the ground
                nb = nk[bl]
                facade = np.abs(nb[:, 1]) < 0.5
                along = np.abs(np.cos(layout.psi) * nb[:, 0] - np.sin(layout.psi) * nb[:, 2]) > 0.7
                fl = np.mod(hgt, 3.0)
                win = (m[bl] == M.BUILDING) & facade & (fl > 1.0) & (fl < 2.3) & (hgt > 0.8)
                win &= np.where(along, np.mod(lon[bl] + 3 * _hash01(parts, 3)[pb], 2.6) < 1.3, np.mod(lat[bl], 2.6) < 1.3)
                wi = bl[win]
                m[wi] = M.WINDOW
                a[wi] = _ALBEDO[M.WINDOW] * (0.7 + 0.6 * _hash01(pb[win], np.floor(hgt[win] / 3)))[:, None]
            fo = np.flatnonzero(m == M.FOLIAGE)
            if len(fo):
                q = pk[fo]
                f = (0.7 + 0.6 * value_noise(q[:, 0] * 3 + q[:, 1] * 2, q[:, 2] * 3)) * (0.85 + 0.3 * _hash01(parts, 5)[part[fo]])
                a[fo] *= f[:, None]
        mat[k] = m
        alb[k] = a
    inv = np.empty(n, np.int64)
    inv[order] = np.arange(n)
    return Surface(mat[inv], alb[inv], nrm[inv], nocs[inv])


def _road_albedo(layout: Layout, lat, lon, m, a, road):
    """Asphalt (with lane markings and a zebra crossing before an intersection) or ground on the road
    plane; works on the subset ``road`` (bool) of the hits."""
    m = m.copy()
    a = a.copy()
    idx = np.flatnonzero(road)
    la, lo = lat[idx], lon[idx]
    lw, nl = layout.lane_width, layout.lanes
    inter = layout.intersection
    in_x = np.zeros(len(la), bool) if inter is None else (lo > inter[0]) & (lo < inter[1])
    ala = np.abs(la)
    asphalt = (ala <= layout.road_half + 0.01) | in_x
    noise = value_noise(la * 1.3, lo * 0.7) * 0.6 + value_noise(la * 7, lo * 7) * 0.4
    ra = np.where(asphalt[:, None], layout.asphalt[None], _ALBEDO[M.GROUND][None]) * np.where(
        asphalt, 0.85 + 0.3 * noise, 0.7 + 0.6 * noise)[:, None]
    rm = np.where(asphalt, M.ROAD, M.GROUND).astype(np.int8)
    mark = ala < 0.07
    dash = np.mod(lo, 9.0) < 3.0
    for kk in range(1, nl):
        mark |= (np.abs(ala - kk * lw) < 0.06) & dash
    if layout.road_half > nl * lw + 0.5:
        mark |= np.abs(ala - nl * lw) < 0.075
    mark &= ~in_x
    if inter is not None:  # zebra crossing before the intersection
        mark |= (lo > inter[0] - 4.0) & (lo < inter[0] - 1.0) & (np.mod(la, 1.0) < 0.5) & (ala < nl * lw)
    mark &= asphalt
    rm[mark] = M.MARKING
    ra[mark] = _ALBEDO[M.MARKING] * (0.85 + 0.15 * noise[mark])[:, None]
    m[idx] = rm
    a[idx] = ra
    return m, a


def sky_colour(layout: Layout, dirs: np.ndarray) -> np.ndarray:
    """Sky gradient by ray elevation (dirs [N, 3], y down)."""
    el = np.clip(-dirs[:, 1], 0, 1) ** 0.6
    c = layout.sky_horizon[None] * (1 - el[:, None]) + layout.sky_top[None] * el[:, None]
    sun = np.clip(dirs @ layout.sun, 0, 1) ** 200
    return c + sun[:, None] * 0.8


@dataclass
class CameraFrame:
    """Camera-2 rendering of one frame."""
    image: np.ndarray     # [H, W, 3] uint8 RGB
    obj: np.ndarray       # [H, W] int64 object index (-1 = sky)
    depth: np.ndarray     # [H, W] float32 camera-frame z of the hit, 0 = sky
    nocs: np.ndarray      # [H, W, 3] float32 exact NOCS on car pixels, 0 elsewhere
    material: np.ndarray  # [H, W] int8


def render_camera(layout: Layout, scene, gmap, origin, dirs, rng, noise_std, blur_sigma) -> CameraFrame:
    """Render camera 2. dirs: [H*W, 3] unit pixel rays (row-major), origin [3] = camera 2's centre."""
    H, W = IMAGE_H, IMAGE_W
    hits = cast(scene, gmap, origin, dirs)
    sel = np.flatnonzero(hits.obj >= 0)
    p = origin + hits.t[sel, None] * dirs[sel]
    surf = surface(layout, hits, sel, p, dirs[sel])
    # sun shadows: one more cast from the hit points towards the sun
    ndl = np.clip(dot3(surf.normal, layout.sun), 0, None)
    lit = np.zeros(len(sel))
    front = np.flatnonzero(ndl > 0)  # only surfaces facing the sun can be lit: cast shadow rays for those
    sh = cast(scene, gmap, p[front] + surf.normal[front] * 0.02, np.broadcast_to(layout.sun, (len(front), 3)))
    lit[front] = sh.obj < 0
    ndl *= lit
    f32 = np.float32
    nrm = surf.normal.astype(f32)
    up = -nrm[:, 1]
    sky_avg = (0.5 * (layout.sky_top + layout.sky_horizon)).astype(f32)
    sun_col = np.array([1.0, 0.96, 0.88], f32) * f32(0.95)
    light = f32(0.18) + (f32(0.55) * sky_avg)[None] * (f32(0.6) + f32(0.4) * up)[:, None]
    light += sun_col[None] * ndl.astype(f32)[:, None]
    col = surf.albedo.astype(f32) * light
    # specular highlights on lit shiny surfaces; sky reflections on glass and (Fresnel-weighted) paint
    shiny = np.flatnonzero(np.isin(surf.material, [M.PAINT, M.GLASS, M.WINDOW, M.RIM]) & (lit > 0))
    if len(shiny):
        half = layout.sun[None] - dirs[sel[shiny]]
        half /= np.sqrt(np.einsum("ij,ij->i", half, half))[:, None]
        spec = np.clip(np.einsum("ij,ij->i", surf.normal[shiny], half), 0, 1)
        col[shiny] += (0.6 * spec ** 60)[:, None].astype(f32)
    for mats, kind in (([M.GLASS, M.WINDOW], "glass"), ([M.PAINT], "paint")):
        idx = np.flatnonzero(np.isin(surf.material, mats))
        if not len(idx):
            continue
        d, n = dirs[sel[idx]], surf.normal[idx]
        dn = np.einsum("ij,ij->i", d, n)
        r = d - 2 * dn[:, None] * n
        w = np.full(len(idx), 0.3) if kind == "glass" else 0.04 + 0.2 * (1 - np.clip(-dn, 0, 1)) ** 5
        col[idx] += (w[:, None] * sky_colour(layout, r)).astype(f32)
    # haze with distance
    fog = (1 - np.exp(-hits.t[sel] / 400.0)).astype(f32)
    col += (layout.sky_horizon.astype(f32)[None] - col) * fog[:, None]
    img = np.empty((len(dirs), 3), np.float32)
    sky = np.flatnonzero(hits.obj < 0)
    img[sky] = sky_colour(layout, dirs[sky])
    img[sel] = col
    img = img.reshape(H, W, 3)
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
    img = img * 255.0 + (rng.standard_normal(img.shape, np.float32) * np.float32(noise_std))
    image = np.clip(np.round(img), 0, 255).astype(np.uint8)
    obj = hits.obj.reshape(H, W)
    depth = np.zeros(H * W, np.float32)
    depth[sel] = p[:, 2]
    nocs = np.zeros((H * W, 3), np.float32)
    nocs[sel] = surf.nocs
    mat = np.full(H * W, -1, np.int8)
    mat[sel] = surf.material
    return CameraFrame(image, obj, depth.reshape(H, W), nocs.reshape(H, W, 3), mat.reshape(H, W))


def amodal_mask(obj, origin, dirs_img: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Unoccluded mask [H, W] bool of one object: its mesh alone, cast in the pixel box [x1, y1, x2, y2]."""
    H, W = IMAGE_H, IMAGE_W
    x1, y1 = int(np.floor(max(box[0], 0))), int(np.floor(max(box[1], 0)))
    x2, y2 = int(np.ceil(min(box[2], W - 1))), int(np.ceil(min(box[3], H - 1)))
    out = np.zeros((H, W), bool)
    if x2 < x1 or y2 < y1:
        return out
    scene = o3d.t.geometry.RaycastingScene(nthreads=1)
    scene.add_triangles(np.ascontiguousarray(obj.vertices, np.float32), np.ascontiguousarray(obj.triangles, np.uint32))
    d = dirs_img[y1:y2 + 1, x1:x2 + 1].reshape(-1, 3)
    rays = np.empty((len(d), 6), np.float32)
    rays[:, :3] = origin
    rays[:, 3:] = d
    gid = scene.cast_rays(rays)["geometry_ids"].numpy()
    out[y1:y2 + 1, x1:x2 + 1] = (gid != _INVALID).reshape(y2 - y1 + 1, x2 - x1 + 1)
    return out


def lidar_dirs(beams, elev_min, elev_max, az_step, az_half) -> np.ndarray:
    """Lidar-frame unit directions [beams * n_az, 3] (x forward, y left, z up), beam-major, top beam first."""
    el = np.deg2rad(np.linspace(elev_max, elev_min, beams))
    az = np.deg2rad(np.arange(az_half, -az_half - 1e-9, -az_step))
    e, a = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)


def render_lidar(layout: Layout, scene, gmap, pose, dirs_velo, cfg, rng) -> np.ndarray:
    """Lidar scan [N, 4] float32 (x, y, z, reflectance) in the Lidar frame. pose: calib.LidarPose;
    dirs_velo [M, 3] Lidar-frame unit directions (lidar_dirs); cfg: SynthConfig (lidar_* fields)."""
    d = apply3(dirs_velo, pose.R_velo_to_rect)
    hits = cast(scene, gmap, pose.origin_rect, d)
    sel = np.flatnonzero((hits.obj >= 0) & (hits.t < cfg.lidar_max_range))
    t = hits.t[sel]
    p = pose.origin_rect + t[:, None] * d[sel]
    surf = surface(layout, hits, sel, p, d[sel])
    lum = surf.albedo @ np.array([0.3, 0.59, 0.11])
    drop = np.full(len(sel), cfg.lidar_base_dropout)
    drop += (surf.material == M.GLASS) * cfg.lidar_glass_dropout + (surf.material == M.WINDOW) * cfg.lidar_glass_dropout
    drop += (surf.material == M.PAINT) * cfg.lidar_dark_dropout * np.clip(1 - lum / 0.15, 0, 1)
    drop += (surf.material == M.TYRE) * 0.2
    cosi = np.abs(np.einsum("ij,ij->i", surf.normal, d[sel]))
    drop += 0.3 * np.clip(0.15 - cosi, 0, None) / 0.15  # grazing incidence
    keep = rng.random(len(sel)) >= drop
    tn = t + rng.normal(0, cfg.lidar_range_std, len(sel))
    refl = _REFLECT[surf.material] * (0.6 + 0.8 * lum) * np.sqrt(cosi) + rng.normal(0, 0.02, len(sel))
    pts = pose.origin_rect + tn[:, None] * d[sel]
    # rect -> velo (geometry.rect_to_velo, by columns): x_velo = R^T (x_rect - o), R = R0 Tr[:, :3]
    velo = apply3(pts[keep] - pose.origin_rect, pose.R_velo_to_rect.T)
    return np.column_stack([velo, np.clip(refl[keep], 0, 1)]).astype(np.float32)


def depth_completion(depth: np.ndarray, cfg, rng) -> np.ndarray:
    """PENet-like dense depth from exact depth [H, W] (0 = sky): depth-growing correlated noise plus edge
    bleeding (pixels whose 5x5 window spans a depth ratio > completion_edge_ratio get the window's
    mean), 0 on sky."""
    H, W = depth.shape
    valid = depth > 0
    z = depth.astype(np.float64)
    std = cfg.completion_abs_std + cfg.completion_rel_std * z + cfg.completion_quad_std * z ** 2
    low = rng.standard_normal((H // 8 + 2, W // 8 + 2))
    corr = cv2.resize(low, (W, H), interpolation=cv2.INTER_CUBIC)
    noisy = z + std * (0.8 * corr + 0.35 * rng.standard_normal((H, W)))
    k = 2 * cfg.completion_edge_px + 1
    ker = np.ones((k, k), np.uint8)
    big = np.where(valid, z, 1e4).astype(np.float32)
    dmin = cv2.erode(big, ker)
    dmax = cv2.dilate(np.where(valid, z, 0).astype(np.float32), ker)
    edge = valid & (dmax > cfg.completion_edge_ratio * dmin)
    s = cv2.blur(np.where(valid, noisy, 0), (k, k))
    c = cv2.blur(valid.astype(np.float64), (k, k))
    mean = s / np.maximum(c, 1e-9)
    out = np.where(edge, mean, noisy)
    return np.where(valid, np.clip(out, 0.5, 255.0), 0).astype(np.float32)
