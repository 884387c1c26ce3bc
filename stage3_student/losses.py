"""Losses of the student and the PnP inside the training loop (targets of the IoU score head).

* mask: L2 between ``fg_prob`` and the soft GT mask, mean over all crop pixels.
* NOCS (``kind``): ``l2`` squared error summed over the 3 channels; ``l1`` absolute error summed over the
  channels (its minimizer is the median, so it regresses less toward the mean NOCS than L2 does: a shrunk
  NOCS map puts the car too close through PnP); ``smooth_l1`` Huber with beta = SMOOTH_L1_BETA NOCS units
  (L2 below, L1 above); each a mean over the pixels where the GT mask > 0.5.
* uncertainty: Laplace negative log-likelihood of the NOCS error with one scale per pixel,
  ``mean_c( |o_c - ô_c| / sigma + log sigma )`` (+ const) with ``sigma = exp(log_sigma)`` in NOCS units, on the
  same pixels, with the predicted NOCS *detached* (the uncertainty explains the error; it cannot shrink
  it by moving the NOCS). Its minimizer is ``sigma = mean_c |error|``, so ``1 / sigma`` is a proper
  inverse-noise weight for the PnP.
* score: L2 between the predicted IoU and the 3D IoU of the PnP box with the GT box. The PnP runs on the
  detached predictions of the batch (numba, CPU) with the object size perturbed like a detector's:
  ``dims * exp(size_noise * N(0, 1))`` independently per dimension.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from neurocs import geometry as geo
from neurocs.data.dataset import crop_pixel_centres
from neurocs.geometry.iou import iou_3d
from neurocs.geometry.pnp import solve_pnp_4dof

from .data import Batch
from .model import StudentPrediction, jacobian_map

__all__ = ["mask_loss", "nocs_loss", "uncertainty_nll", "score_loss", "PnPOptions", "ScoreTargets",
           "pnp_on_batch", "crop_correspondences", "box_iou_pairs", "LossTerms"]


def mask_loss(fg_prob: Tensor, mask: Tensor, kind: str = "l2", logit: Tensor | None = None) -> Tensor:
    """fg_prob, mask [B, S, S] -> scalar mean over pixels. kind: "l2" (squared error of the probability) or
    "bce" (binary cross-entropy of the pre-sigmoid ``logit`` [B, S, S]: its gradient does not vanish where the
    probability saturates on the wrong side, e.g. glass the net calls background)."""
    if kind == "l2":
        return ((fg_prob - mask) ** 2).mean()
    if kind == "bce":
        if logit is None:
            raise ValueError("mask_loss: kind 'bce' needs the mask logit")
        return F.binary_cross_entropy_with_logits(logit, mask.to(logit.dtype))
    raise ValueError(f"mask_loss: unknown kind {kind!r} (l2, bce)")


SMOOTH_L1_BETA = 0.05   # NOCS units (5 % of the box size) where smooth_l1 turns from quadratic to linear


def nocs_loss(nocs: Tensor, target: Tensor, valid: Tensor, kind: str = "l2") -> Tensor:
    """nocs, target [B, S, S, 3]; valid [B, S, S] bool -> per-pixel error summed over the channels, mean over
    valid pixels. kind: "l2" (squared), "l1" (absolute) or "smooth_l1" (Huber, SMOOTH_L1_BETA)."""
    v = valid.to(nocs.dtype)
    d = nocs - target
    if kind == "l2":
        e = d ** 2
    elif kind == "l1":
        e = d.abs()
    elif kind == "smooth_l1":
        a = d.abs()
        e = torch.where(a < SMOOTH_L1_BETA, 0.5 * d ** 2 / SMOOTH_L1_BETA, a - 0.5 * SMOOTH_L1_BETA)
    else:
        raise ValueError(f"nocs_loss: unknown kind {kind!r} (l2, l1, smooth_l1)")
    return (e.sum(-1) * v).sum() / v.sum().clamp(min=1.0)


def uncertainty_nll(log_sigma: Tensor, nocs: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Laplace NLL (see module docstring); nocs is detached here. log_sigma [B, S, S] -> scalar."""
    err = (nocs.detach() - target).abs().mean(-1)
    nll = err * torch.exp(-log_sigma) + log_sigma
    v = valid.to(log_sigma.dtype)
    return (nll * v).sum() / v.sum().clamp(min=1.0)


def score_loss(pred_iou: Tensor, true_iou: Tensor) -> Tensor:
    return ((pred_iou - true_iou.to(pred_iou)) ** 2).mean()


class LossTerms(NamedTuple):
    total: Tensor
    mask: Tensor
    nocs: Tensor
    unc: Tensor
    score: Tensor


# ---------------------------------------------------------------------------------------------- PnP

@dataclass(frozen=True)
class PnPOptions:
    stride: int = 2             # use every stride-th crop pixel along each axis
    num_proposals: int = 32
    points_per_proposal: int = 16
    num_iter: int = 10
    huber_delta: float = 0.01   # normalized units with weights of mean 1 (see neurocs.geometry.pnp)
    fg_threshold: float = 0.5   # points with fg_prob above this take part (all, if fewer than min_points)
    min_points: int = 8


@dataclass
class ScoreTargets:
    iou: Tensor          # [B] 3D IoU of the PnP box (perturbed size) with the GT box
    jac_map: Tensor      # [B, 4, S, S] Jacobian map at the PnP solution
    yaw: Tensor          # [B]
    t: Tensor            # [B, 3] box centre
    size_lhw: Tensor     # [B, 3] perturbed size used in the PnP
    converged: Tensor    # [B] bool


def crop_correspondences(window: np.ndarray, P2: np.ndarray, crop_size: int):
    """Normalized image points of the crop's pixel centres and b. window [B, 4], P2 [B, 3, 4] ->
    (p_norm [B, S, S, 2] float64, b [B, 3])."""
    B = len(window)
    S = int(crop_size)
    p = np.zeros((B, S, S, 2))
    bs = np.zeros((B, 3))
    for i in range(B):
        K, b = geo.split_p2(P2[i])
        p[i] = geo.image_to_normalized(crop_pixel_centres(window[i], (S, S)), K)
        bs[i] = b
    return p, bs


def box_iou_pairs(loc_a, dims_a, ry_a, loc_b, dims_b, ry_b) -> np.ndarray:
    """3D IoU of box a[i] with box b[i] -> [B] (non-finite boxes give 0)."""
    B = len(loc_a)
    out = np.zeros(B)
    for i in range(B):
        a = (loc_a[i], dims_a[i], ry_a[i])
        if not all(np.isfinite(np.asarray(x)).all() for x in a):
            continue
        out[i] = iou_3d(loc_a[i][None], dims_a[i][None], [ry_a[i]], loc_b[i][None], dims_b[i][None], [ry_b[i]])[0, 0]
    return out


def pnp_on_batch(pred: StudentPrediction, batch: Batch, size_noise: float, rng: np.random.Generator | None,
                 opts: PnPOptions = PnPOptions(), generator: torch.Generator | None = None,
                 normals: np.ndarray | None = None) -> ScoreTargets:
    """Solve the 4-DoF PnP of every crop from the (detached) prediction, with the GT size perturbed by
    ``exp(size_noise * N(0, 1))`` per dimension; IoU with the GT box; Jacobian map at the solution.
    normals [B, 3]: the N(0, 1) draws to use (a DDP rank's rows of the global batch's draws); None = draw
    them from rng."""
    B, S = pred.nocs.shape[:2]
    nocs = pred.nocs.detach().float().cpu()
    w = pred.weight.detach().float().cpu()
    fg = pred.fg_prob.detach().float().cpu()
    box = batch.box.cpu().numpy()
    dims_gt = box[:, :3]
    if normals is None:
        normals = rng.standard_normal((B, 3))
    dims = dims_gt * np.exp(size_noise * np.asarray(normals, np.float64).reshape(B, 3))
    lhw = geo.dims_hwl_to_lhw(dims)
    p_norm, b = crop_correspondences(batch.window.cpu().numpy(), batch.P2.cpu().numpy(), S)
    st = max(int(opts.stride), 1)
    x = (nocs[:, ::st, ::st].reshape(B, -1, 3).double() * torch.from_numpy(lhw)[:, None])
    p = torch.from_numpy(np.ascontiguousarray(p_norm[:, ::st, ::st].reshape(B, -1, 2)))
    ww = w[:, ::st, ::st].reshape(B, -1).double()
    m = fg[:, ::st, ::st].reshape(B, -1) > opts.fg_threshold
    few = m.sum(1) < opts.min_points
    m[few] = True
    res = solve_pnp_4dof(x, p, ww, torch.from_numpy(b), m, num_proposals=opts.num_proposals,
                         points_per_proposal=opts.points_per_proposal, num_iter=opts.num_iter,
                         huber_delta=opts.huber_delta, generator=generator)
    yaw = res.yaw.numpy()
    t = res.t.numpy()
    loc = geo.center_to_bottom_center(t, dims)
    iou = box_iou_pairs(loc, dims, yaw, box[:, 3:6], dims_gt, box[:, 6])
    dev = pred.nocs.device
    jac = jacobian_map(nocs, torch.from_numpy(lhw).float(), res.yaw.float(), res.t.float(), torch.from_numpy(b).float())
    jac = torch.nan_to_num(jac, nan=0.0, posinf=0.0, neginf=0.0).clamp(-10.0, 10.0)
    return ScoreTargets(iou=torch.from_numpy(iou).float().to(dev), jac_map=jac.to(dev), yaw=res.yaw, t=res.t,
                        size_lhw=torch.from_numpy(lhw), converged=res.converged)
