"""Stage 4 pure functions: correspondences, batching, the batched solve, scale fusion, result rows.

Conventions are those of :mod:`neurocs.geometry` and :mod:`neurocs.geometry.pnp`: the PnP solves the box
*centre* ``t`` (camera frame) and the yaw; object points are ``x = o * [l, h, w]`` from NOCS ``o`` and the
detector's size; image points are normalized with ``K`` of ``P2 = K [I | b]`` and the camera-2 offset
``b`` enters the projection.

Scale fusion (docs/DESIGN.md §1): with the detector's direct depth ``d`` and the PnP depth ``t_z``,
``k = (d + t_z) / (2 t_z)`` and the box is scaled by ``k`` about the *optical centre of camera 2*
(``-b`` in the rect frame): ``s' = k s`` and ``t' + b = k (t + b)``, i.e. ``t' = k t + (k - 1) b``.
Every point ``R x + t`` maps to ``k (R x + t + b) - b``, so its projection through ``P2`` is unchanged
exactly. (``t' = k t`` alone would move the projection by ``(k - 1) b / z``, about 0.1 px for KITTI's
6 cm offset, which is why the camera-2 centre is used.)
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import torch

from neurocs import geometry as geo
from neurocs.data import kitti
from neurocs.geometry.pnp import solve_pnp_4dof

MIN_POINTS = 8          # a detection with fewer correspondences is not solved (keeps the base box)
MIN_DEPTH = 0.5         # metres; a solved centre with t_z below this is "behind the camera" (unsolved)
MAX_DEPTH = 200.0       # metres; a centre beyond this is no pose (KITTI's cars are labelled to ~90 m): unsolved
MATCH_IOU = 0.5         # oracle: 2D IoU needed to match a detection to a GT row


class Status(IntEnum):
    """Outcome of one detection's PnP. Only SOLVED gives a PnP box; every other value is a *true* failure
    (there is no PnP box to use), and the detection keeps the detector's row in every PnP variant. An LM
    that stops at its iteration cap is SOLVED: it only accepts cost-decreasing steps, so it returns its
    best iterate (whether it met its tolerance is kept apart, as ``SolveOutput.converged``)."""
    SOLVED = 0
    NO_MATCH = 1        # oracle source: no GT row of the category overlaps the detection (no exact NOCS)
    FEW_POINTS = 2      # fewer than MIN_POINTS correspondences (e.g. no foreground in the crop)
    NON_FINITE = 4      # the solution is not finite
    BEHIND_CAMERA = 5   # t_z < MIN_DEPTH
    BEYOND_RANGE = 7    # t_z > MAX_DEPTH (e.g. correspondences without geometry: a random student)
    OTHER_CLASS = 6     # a detection of a class we do not localize: passed through untouched, not counted
    NOT_SELECTED = 100  # solved, but a selection variant (hybrid_iou) kept the detector's box: not a failure


SOLVED, NO_MATCH, FEW_POINTS = Status.SOLVED, Status.NO_MATCH, Status.FEW_POINTS
NON_FINITE, BEHIND_CAMERA, OTHER_CLASS = Status.NON_FINITE, Status.BEHIND_CAMERA, Status.OTHER_CLASS
BEYOND_RANGE = Status.BEYOND_RANGE
FAILURES = (NO_MATCH, FEW_POINTS, NON_FINITE, BEHIND_CAMERA, BEYOND_RANGE)


@dataclass
class Correspondences:
    """2D-3D correspondences of one detection (K points)."""
    x_obj: np.ndarray    # [K, 3] object frame metres (NOCS * detector size l h w)
    p_norm: np.ndarray   # [K, 2] normalized image points K^-1 [u, v, 1]
    weight: np.ndarray   # [K] >= 0
    uv: np.ndarray       # [K, 2] pixel coordinates (u, v) of the points (diagnostics, pictures)

    def __len__(self) -> int:
        return len(self.weight)

    @staticmethod
    def empty() -> "Correspondences":
        return Correspondences(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)))


@dataclass
class SolveOutput:
    """Batched PnP over N detections, as numpy (float64)."""
    yaw: np.ndarray      # [N] radians (NaN where not attempted)
    center: np.ndarray   # [N, 3] box centre, camera frame (NaN where not attempted)
    cost: np.ndarray     # [N] robust cost
    status: np.ndarray   # [N] int: a Status value
    num_points: np.ndarray  # [N] correspondences used (after subsampling)
    seconds: float       # wall time of the solver calls
    converged: np.ndarray | None = None   # [N] bool: the LM met its tolerance (diagnostic only)
    covariance: np.ndarray | None = None  # [N, 4, 4] (J^T W J)^-1 of (yaw, tx, ty, tz); NaN where singular

    def __post_init__(self):
        N = len(self.status)
        if self.converged is None:
            self.converged = np.zeros(N, bool)
        if self.covariance is None:
            self.covariance = np.full((N, 4, 4), np.nan)


# ------------------------------------------------------------------------------------------ matching

def match_greedy(det_boxes: np.ndarray, gt_boxes: np.ndarray, min_iou: float = MATCH_IOU) -> np.ndarray:
    """Greedy one-to-one matching by 2D IoU (highest first). det [D, 4], gt [G, 4] -> [D] GT index or -1."""
    return kitti.match_boxes_greedy(det_boxes, gt_boxes, min_iou)


# ------------------------------------------------------------------------------------ correspondences

def box_pixel_mask(shape: tuple[int, int], bbox) -> tuple[slice, slice]:
    """Slices (rows, cols) of the pixels whose centres (u, v) = (j, i) lie inside bbox [x1, y1, x2, y2]."""
    H, W = shape
    x1, y1, x2, y2 = [float(v) for v in bbox]
    j0, j1 = max(int(np.ceil(x1)), 0), min(int(np.floor(x2)) + 1, W)
    i0, i1 = max(int(np.ceil(y1)), 0), min(int(np.floor(y2)) + 1, H)
    return slice(i0, max(i0, i1)), slice(j0, max(j0, j1))


def oracle_correspondences(bbox, dims_hwl, instance: np.ndarray, nocs: np.ndarray, inst_id: int,
                           K: np.ndarray) -> Correspondences:
    """Exact-NOCS correspondences of one detection on the synthetic world.

    bbox [4] the detection's 2D box; dims_hwl [3] the detector's size; instance [H, W] int (exact visible
    instance ids, inst_id = GT label row + 1); nocs [H, W, 3] exact NOCS; K [3, 3]. Points: the pixels of
    that instance whose centres lie inside the detection's box, ``x = nocs * [l, h, w]``, weight 1."""
    if instance.shape != nocs.shape[:2]:
        raise ValueError(f"oracle_correspondences: instance map {instance.shape} and NOCS {nocs.shape} differ")
    rs, cs = box_pixel_mask(instance.shape, bbox)
    sel = instance[rs, cs] == inst_id
    ii, jj = np.nonzero(sel)
    if len(ii) == 0:
        return Correspondences.empty()
    o = nocs[rs, cs][ii, jj].astype(np.float64)
    uv = np.stack([jj + cs.start, ii + rs.start], -1).astype(np.float64)
    return Correspondences(x_obj=o * geo.dims_hwl_to_lhw(dims_hwl), p_norm=geo.image_to_normalized(uv, K),
                           weight=np.ones(len(ii)), uv=uv)


def crop_correspondences(nocs: np.ndarray, fg_prob: np.ndarray, weight: np.ndarray, window, dims_hwl,
                         K: np.ndarray, fg_threshold: float) -> Correspondences:
    """Correspondences from a crop prediction (the student path).

    nocs [S, S, 3], fg_prob [S, S], weight [S, S] over crop ``window`` (x0, y0, x1, y1) resampled to S x S
    (:func:`neurocs.data.dataset.crop_resize` pixel-centre convention); points where fg_prob > fg_threshold."""
    from neurocs.data.dataset import crop_pixel_centres
    S0, S1 = fg_prob.shape
    uv_all = crop_pixel_centres(window, (S0, S1))
    sel = (fg_prob > fg_threshold) & np.isfinite(nocs).all(-1) & np.isfinite(weight) & (weight > 0)
    if not sel.any():
        return Correspondences.empty()
    uv = uv_all[sel]
    return Correspondences(x_obj=nocs[sel].astype(np.float64) * geo.dims_hwl_to_lhw(dims_hwl),
                           p_norm=geo.image_to_normalized(uv, K), weight=weight[sel].astype(np.float64), uv=uv)


def subsample_indices(weight: np.ndarray, max_points: int) -> np.ndarray:
    """Deterministic choice of at most ``max_points`` points: the largest weights; ties (e.g. all weights
    equal) are broken by a golden-ratio sequence over the point index, which spreads the kept points evenly
    over the (raster-ordered) pixels instead of keeping the first rows. Returns sorted indices."""
    n = len(weight)
    if n <= max_points:
        return np.arange(n)
    tie = np.mod(np.arange(n) * 0.6180339887498949, 1.0)
    order = np.lexsort((tie, -np.asarray(weight, np.float64)))
    return np.sort(order[:max_points])


def subsample(c: Correspondences, max_points: int) -> Correspondences:
    idx = subsample_indices(c.weight, max_points)
    if len(idx) == len(c):
        return c
    return Correspondences(c.x_obj[idx], c.p_norm[idx], c.weight[idx], c.uv[idx])


def pack(corrs: list[Correspondences]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pad a list of correspondence sets to one batch: x [N, K, 3], p [N, K, 2], w [N, K], mask [N, K]."""
    N = len(corrs)
    Kmax = max([len(c) for c in corrs], default=0)
    Kmax = max(Kmax, 1)
    x = np.zeros((N, Kmax, 3))
    p = np.zeros((N, Kmax, 2))
    w = np.zeros((N, Kmax))
    m = np.zeros((N, Kmax), bool)
    for i, c in enumerate(corrs):
        k = len(c)
        x[i, :k], p[i, :k], w[i, :k], m[i, :k] = c.x_obj, c.p_norm, c.weight, True
    return x, p, w, m


# ------------------------------------------------------------------------------------------ solving

def solve_batched(corrs: list[Correspondences], b: np.ndarray, *, max_points: int, num_proposals: int,
                  points_per_proposal: int, num_iter: int, huber_delta: float, seed: int, device: str = "cpu",
                  batch_size: int = 1024) -> SolveOutput:
    """Solve every detection's PnP in batches (padding + mask), in a fixed order with one seeded generator.

    corrs: N correspondence sets (already gathered); b [N, 3] camera-2 offsets. Detections with fewer than
    MIN_POINTS points are not attempted (status FEW_POINTS); a solution that is not finite or lies behind
    the camera (t_z < MIN_DEPTH) or beyond MAX_DEPTH gets that status; every other one is SOLVED, whether or not the LM met
    its tolerance (``converged``). Sets larger than ``max_points`` are subsampled with :func:`subsample`."""
    N = len(corrs)
    b = np.asarray(b, np.float64).reshape(N, 3)
    yaw = np.full(N, np.nan)
    center = np.full((N, 3), np.nan)
    cost = np.full(N, np.nan)
    status = np.full(N, int(FEW_POINTS), np.int64)
    converged = np.zeros(N, bool)
    covariance = np.full((N, 4, 4), np.nan)
    npts = np.array([min(len(c), max_points) for c in corrs], np.int64)
    todo = np.flatnonzero(npts >= MIN_POINTS)
    dev = torch.device(device)
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    seconds = 0.0
    for s in range(0, len(todo), batch_size):
        idx = todo[s:s + batch_size]
        x, p, w, m = pack([subsample(corrs[i], max_points) for i in idx])
        t0 = time.perf_counter()
        res = solve_pnp_4dof(torch.from_numpy(x).to(dev), torch.from_numpy(p).to(dev),
                             torch.from_numpy(w).to(dev), torch.from_numpy(b[idx]).to(dev),
                             torch.from_numpy(m).to(dev), num_proposals=num_proposals,
                             points_per_proposal=points_per_proposal, num_iter=num_iter,
                             huber_delta=huber_delta, generator=gen)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        seconds += time.perf_counter() - t0
        y = res.yaw.double().cpu().numpy()
        t = res.t.double().cpu().numpy()
        converged[idx] = res.converged.cpu().numpy()
        covariance[idx] = res.covariance.double().cpu().numpy()
        yaw[idx], center[idx], cost[idx] = y, t, res.cost.double().cpu().numpy()
        finite = np.isfinite(y) & np.isfinite(t).all(1)
        with np.errstate(invalid="ignore"):
            st = np.where(~finite, int(NON_FINITE), np.where(t[:, 2] < MIN_DEPTH, int(BEHIND_CAMERA),
                          np.where(t[:, 2] > MAX_DEPTH, int(BEYOND_RANGE), int(SOLVED))))
        status[idx] = st
    return SolveOutput(yaw=yaw, center=center, cost=cost, status=status, num_points=npts, seconds=seconds,
                       converged=converged, covariance=covariance)


# ------------------------------------------------------------------------------------------ fusion

def scale_fusion(center: np.ndarray, dims_hwl: np.ndarray, depth: np.ndarray, b: np.ndarray):
    """Fuse the PnP depth with the detector's direct depth by scaling the box about camera 2's centre.

    center [..., 3] PnP box centre (camera frame), dims_hwl [..., 3] detector size, depth [...] the
    detector's direct depth d, b [..., 3] camera-2 offset. ``k = (d + t_z) / (2 t_z)``;
    returns (center' = k (t + b) - b, dims' = k dims, k [...]). The projection of every box point through
    P2 is unchanged (module docstring)."""
    center = np.asarray(center, np.float64)
    dims = np.asarray(dims_hwl, np.float64)
    d = np.asarray(depth, np.float64)
    b = np.broadcast_to(np.asarray(b, np.float64), center.shape)
    k = (d + center[..., 2]) / (2.0 * center[..., 2])
    return k[..., None] * (center + b) - b, k[..., None] * dims, k


# ------------------------------------------------------------------------------------------ results

def result_labels(det: kitti.Labels, own: np.ndarray, yaw: np.ndarray, center: np.ndarray,
                  dims_hwl: np.ndarray, score: np.ndarray) -> kitti.Labels:
    """Result rows of one frame: rows with ``own`` get the given box (h w l, bottom-centre location from
    the centre, ry = yaw, alpha from ry and the location); the others keep the detector's box unchanged.
    Every row gets ``score`` (pass the detector's score to keep it). The 2D box, type, truncation and
    occlusion are always the detector's.

    det: the detector's D rows; own [D] bool (or a Status array: SOLVED = own); yaw [D]; center [D, 3];
    dims_hwl [D, 3]; score [D]."""
    out = det.subset(np.arange(len(det)))
    own = np.asarray(own)
    ok = own if own.dtype == bool else own == SOLVED
    if ok.any():
        dims = np.asarray(dims_hwl, np.float64)[ok]
        loc = geo.center_to_bottom_center(np.asarray(center, np.float64)[ok], dims)
        ry = geo.wrap_angle(np.asarray(yaw, np.float64)[ok])
        out.dims[ok] = dims
        out.loc[ok] = loc
        out.ry[ok] = ry
        out.alpha[ok] = geo.alpha_from_ry(ry, loc[:, 0], loc[:, 2])
    if len(det):
        out.score[:] = np.asarray(score, np.float64)
    return out


def status_counts(status: np.ndarray) -> dict:
    """{"solved": n, "unsolved": n, "no_match": n, ...} of a status array (OTHER_CLASS rows excluded)."""
    status = np.asarray(status)
    status = status[status != OTHER_CLASS]
    out = {"solved": int((status == SOLVED).sum()), "unsolved": int((status != SOLVED).sum())}
    for k in FAILURES:
        out[k.name.lower()] = int((status == k).sum())
    return out
