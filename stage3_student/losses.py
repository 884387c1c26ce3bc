"""Losses of the student and the PnP inside the training loop (targets of the IoU score head).

* mask: L2 between ``fg_prob`` and the soft GT mask, or (``mask_loss: bce``, the synthetic default's) the
  binary cross-entropy of the mask logit with it; mean over all crop pixels.
* NOCS (``kind``): ``l2`` squared error summed over the 3 channels; ``l1`` absolute error summed over the
  channels (its minimizer is the median, so it regresses less toward the mean NOCS than L2 does: a shrunk
  NOCS map puts the car too close through PnP); ``smooth_l1`` Huber with beta = SMOOTH_L1_BETA NOCS units
  (L2 below, L1 above); each a mean over the pixels where the GT mask > 0.5. A binned head
  (``stage3.nocs_bins``, :func:`nocs_bins_loss`): the cross-entropy of each axis's bin logits with the
  two-hot target (the NOCS value split between its two nearest bin centres in proportion to its distance
  from them, so that the decoded mean of a distribution on those two bins is the value itself: the loss of Distribution Focal
  Loss, Li et al. 2020), summed over the axes, mean over the same pixels. ``metric`` channel weights
  (``nocs_weighting: metric``) multiply each axis's error by the car's size along it over the mean of its
  three sizes: the loss then weighs a centimetre alike on every axis, as the PnP's residuals do (on NOCS
  units a centimetre along a 4 m length weighs 2.5x less than along a 1.6 m width).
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

__all__ = ["mask_loss", "nocs_loss", "nocs_bins_loss", "two_hot", "pooled_two_hot", "nocs_channel_weights",
           "uncertainty_nll", "score_loss", "PnPOptions", "ScoreTargets", "pnp_on_batch", "crop_correspondences",
           "box_iou_pairs", "LossTerms"]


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


def nocs_channel_weights(size_lhw: Tensor, weighting: str = "nocs") -> Tensor | None:
    """Per-instance weights [B, 3] of the NOCS axes (see the module docstring): None for ``nocs`` (all 1),
    ``size / mean(size)`` for ``metric``. size_lhw [B, 3] metres (l, h, w)."""
    if weighting == "nocs":
        return None
    if weighting == "metric":
        s = size_lhw.float()
        return s / s.mean(1, keepdim=True).clamp(min=1e-6)
    raise ValueError(f"nocs_channel_weights: unknown weighting {weighting!r} (nocs, metric)")


def nocs_loss(nocs: Tensor, target: Tensor, valid: Tensor, kind: str = "l2", weights: Tensor | None = None) -> Tensor:
    """nocs, target [B, S, S, 3]; valid [B, S, S] bool -> per-pixel error summed over the channels, mean over
    valid pixels. kind: "l2" (squared), "l1" (absolute) or "smooth_l1" (Huber, SMOOTH_L1_BETA). weights
    [B, 3] (:func:`nocs_channel_weights`) multiply each instance's channel errors; None = 1."""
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
    if weights is not None:
        e = e * weights.to(e)[:, None, None, :]
    return (e.sum(-1) * v).sum() / v.sum().clamp(min=1.0)


def _two_hot_parts(target: Tensor, num_bins: int) -> tuple[Tensor, Tensor]:
    """(lower bin index i [...] long, weight f [...] of bin i + 1) of the two-hot encoding (:func:`two_hot`)."""
    K = int(num_bins)
    u = ((target.float() + 0.5) * K - 0.5).clamp(0.0, K - 1.0)       # position in bin-centre units
    i = u.floor().clamp(max=K - 2).long()
    return i, u - i


def two_hot(target: Tensor, num_bins: int) -> Tensor:
    """NOCS values [...] in (-0.5, 0.5) -> [..., K] two-hot weights over the bins of
    :func:`stage3_student.model.bin_centres`: ``1 - f`` on bin ``i`` and ``f`` on bin ``i + 1`` where the value
    is ``c_i + f / K`` (values beyond the outer centres go wholly to the outer bin). Sums to 1; the mean of
    the centres under it is the value (clipped to the outer centres)."""
    i, f = _two_hot_parts(target, num_bins)
    out = torch.zeros(*target.shape, int(num_bins), device=target.device)
    out.scatter_(-1, i.unsqueeze(-1), (1.0 - f).unsqueeze(-1))
    out.scatter_add_(-1, (i + 1).unsqueeze(-1), f.unsqueeze(-1))
    return out


def pooled_two_hot(target: Tensor, valid: Tensor, cell: int, num_bins: int) -> Tensor:
    """target [B, S, S, 3], valid [B, S, S] -> [B, S/cell, S/cell, 3, K]: per cell of ``cell x cell`` crop
    pixels the sum of its valid pixels' two-hot targets (built by one scatter-add, never at full
    resolution: ``two_hot(target) * valid`` summed over each cell is its slow reference)."""
    B, S, S2, A = target.shape
    r, K = int(cell), int(num_bins)
    h, w = S // r, S2 // r
    v = valid.bool()
    i, f = _two_hot_parts(torch.where(v[..., None], target.float(), torch.zeros((), device=target.device)), K)
    ys = torch.arange(S, device=target.device) // r
    xs = torch.arange(S2, device=target.device) // r
    c = (torch.arange(B, device=target.device)[:, None, None] * h + ys[None, :, None]) * w + xs[None, None, :]
    base = ((c[..., None] * A + torch.arange(A, device=target.device)) * K + i)[v]          # [N, 3]
    f = f[v]
    out = torch.zeros(B * h * w * A * K, device=target.device)
    out.index_add_(0, base.reshape(-1), (1.0 - f).reshape(-1))
    out.index_add_(0, (base + 1).reshape(-1), f.reshape(-1))
    return out.view(B, h, w, A, K)


def nocs_bins_loss(logits: Tensor, target: Tensor, valid: Tensor, weights: Tensor | None = None) -> Tensor:
    """logits [B, h, w, 3, K] at the decoder's resolution (h = S / r); target [B, S, S, 3]; valid [B, S, S]
    bool -> the two-hot cross-entropy of every valid crop pixel with the logits of the cell it lies in
    (the cross-entropy of the nearest-upsampled logits: per cell, that with the sum of its r x r pixels'
    two-hot targets, :func:`pooled_two_hot`), summed over the axes (each times its weight [B, 3] if
    given), mean over valid pixels."""
    B, h, w, A, K = logits.shape
    S = target.shape[1]
    r = S // h
    if A != 3 or r * h != S or r * w != target.shape[2]:
        raise ValueError(f"nocs_bins_loss: logits {tuple(logits.shape)} do not tile the target {tuple(target.shape)}")
    t = pooled_two_hot(target, valid, r, K)
    ce = -(t * torch.log_softmax(logits.float(), -1)).sum(-1)                # [B, h, w, 3]
    if weights is not None:
        ce = ce * weights.to(ce)[:, None, None, :]
    return ce.sum() / valid.sum().clamp(min=1).to(ce)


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
