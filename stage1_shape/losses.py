"""Stage-1 losses, each a pure function returning an unweighted scalar (the driver applies weights).

Every loss averages over its valid elements and returns an exact 0 that is still connected to the
graph when there are none, so a batch without, say, Lidar pixels needs no special case.
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["occupancy_loss", "rgb_loss", "nocs_loss", "kl_loss", "dense_prior_loss", "random_cube_points"]


def _masked_mean(per_elem: Tensor, valid: Tensor) -> Tensor:
    valid = valid.to(per_elem.dtype)
    return (per_elem * valid).sum() / valid.sum().clamp(min=1.0)


def occupancy_loss(pred: Tensor, target: Tensor) -> Tensor:
    """L2 between rendered occupancy pred [...] and the three-valued mask target [...]:
    1 foreground, 0 background, -1 unknown (skipped). Mean over known pixels."""
    if pred.shape != target.shape:
        raise ValueError(f"occupancy pred {tuple(pred.shape)} vs target {tuple(target.shape)}")
    known = target >= 0
    return _masked_mean((pred - target.to(pred.dtype).clamp(min=0.0)) ** 2, known)


def rgb_loss(pred: Tensor, target: Tensor, fg: Tensor) -> Tensor:
    """L2 on foreground pixels: mean over fg pixels and the 3 channels of (pred - target)^2
    (an MSE, so PSNR = -10 log10(loss) for colours in [0, 1]). pred, target [..., 3]; fg [...] bool."""
    if pred.shape != target.shape or pred.shape[:-1] != fg.shape:
        raise ValueError(f"rgb pred {tuple(pred.shape)}, target {tuple(target.shape)}, fg {tuple(fg.shape)}")
    return _masked_mean(((pred - target) ** 2).mean(-1), fg)


def nocs_loss(pred: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """L2 on pixels with a 3D point (Lidar or completion) inside the box: mean over valid pixels of the
    squared Euclidean NOCS error. pred, target [I, R, 3] (any leading dims); valid [I, R] bool."""
    if pred.shape != target.shape or pred.shape[:-1] != valid.shape:
        raise ValueError(f"nocs pred {tuple(pred.shape)}, target {tuple(target.shape)}, valid {tuple(valid.shape)}")
    return _masked_mean(((pred - target) ** 2).sum(-1), valid)


def kl_loss(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(N(mu, exp(logvar)) || N(0, I)) summed over the B latent dims, averaged over instances.
    mu, logvar [I, B]: 0.5 * sum_b (mu^2 + exp(logvar) - 1 - logvar)."""
    if mu.shape != logvar.shape:
        raise ValueError(f"mu {tuple(mu.shape)} vs logvar {tuple(logvar.shape)}")
    kl = 0.5 * (mu ** 2 + torch.exp(logvar) - 1.0 - logvar).sum(-1)
    return kl.mean() if kl.numel() else mu.sum() * 0.0


def dense_prior_loss(sigma: Tensor, d: float = 0.05) -> Tensor:
    """Dense prior against the visual-hull ambiguity: mean exp(-sigma * d) over random cube points.
    sigma [...] in 1/metre, d in metres (paper 0.05). Low where the density is high."""
    return torch.exp(-sigma * d).mean()


def random_cube_points(num_instances: int, num_points: int, generator: torch.Generator | None = None,
                       device=None) -> Tensor:
    """Uniform points in the NOCS cube: [I, P, 3] in [-0.5, 0.5)."""
    return torch.rand(num_instances, num_points, 3, generator=generator, device=device) - 0.5
