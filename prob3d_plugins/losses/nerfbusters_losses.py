"""Nerfbusters 3D regularisers on cubes of NeRF densities (thesis sec. 5.6.3 and Table 5.3).

Density cubes are tensors ``(N, R, R, R)`` (or ``(N, 1, R, R, R)``) of non-negative densities sigma sampled on a
regular grid inside each cube; the diffusion prior (:class:`~prob3d_plugins.diffusion.cube_prior.CubePrior`) works
on occupancy in {-1, 1}.

**DSDS** (Density Score Distillation Sampling, eq 5.10). Two settings:

- *paper* (our default, thesis sec. 5.6.3): binarise at tau = 0.01, noise the binary cube to a random
  ``t in [10, 50]``, one reverse step to x0, ``w = tau = 0.01``;
- *released* (``ethanweber/nerfbusters``): the binary cube is used directly as x_t at a fixed ``t = 10`` (no
  noise is added), ``w = 0`` (so only the "delete" term acts), and the loss is multiplied by 0.1 in the pipeline.

:data:`PAPER_DSDS` and :data:`RELEASED_DSDS` hold these as keyword arguments of :func:`dsds` (``w`` goes to
:func:`dsds_loss`, the rest to :func:`dsds_targets`). The loss weight is the caller's. Only the diffusion model's *prediction* is used: it runs
under ``no_grad`` and the gradient reaches the densities through eq 5.10 alone.

**Visibility loss** (eq 5.11): :func:`visibility_loss`.

**Baselines** of Table 5.3 on the same cubes: 3D total variation (Plenoxels [Fri+22]) and a sparsity prior
(PlenOctrees [Yu+21b]).
"""

from __future__ import annotations

import math
from typing import Literal, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

PAPER_DSDS = {"tau": 0.01, "w": 0.01, "t_range": (10, 50), "noise": True}
"""DSDS as the thesis states it (sec. 5.6.3)."""
RELEASED_DSDS = {"tau": 0.01, "w": 0.0, "t_range": (10, 10), "noise": False}
"""DSDS as the released code runs it (fixed t = 10 on the un-noised binary cube, w = 0; pipeline weight 0.1)."""


def density_to_cube(density: Tensor, tau: float = 0.01) -> Tensor:
    """Binarise densities (sec. 5.6.3): ``x = 1 if sigma > tau else -1``, float, detached, same shape."""
    density = density.detach()
    return torch.where(density > tau, 1.0, -1.0).to(density.dtype if density.is_floating_point() else torch.float32)


def dsds_loss(density: Tensor, denoised_x0: Tensor, w: float = 0.01) -> Tensor:
    """DSDS loss (eq 5.10) as a mean over voxels: ``mean(m * sigma + (1 - m) * max(w - sigma, 0))``.

    ``m = 1{x0 < 0}`` marks voxels the prior predicts empty: their density is pushed down (gradient +1 per voxel,
    divided by the voxel count). Elsewhere densities below ``w`` are pushed up to ``w``; ``w = 0`` turns that term
    off. ``denoised_x0`` must have ``density``'s number of elements (a channel axis may differ) and is not
    differentiated.
    """
    x0 = denoised_x0.detach().reshape(density.shape)
    m = (x0 < 0).to(density.dtype)
    return (m * density + (1 - m) * F.relu(w - density)).mean()


def dsds_targets(
    prior: torch.nn.Module,
    density: Tensor,
    tau: float = 0.01,
    t_range: Tuple[int, int] = (10, 50),
    noise: bool = True,
    generator: Optional[torch.Generator] = None,
    scale: Optional[Tensor] = None,
) -> Tensor:
    """The prior's denoised cube x0 for each density cube (same shape as ``density``), without gradients.

    Binarise at ``tau`` (:func:`density_to_cube`); draw ``t`` per cube uniformly from the integers in ``t_range``;
    with ``noise`` (the paper's form) noise the binary cube to ``t`` with the scheduler's ``add_noise``, otherwise
    (the released form) take the binary cube itself as x_t; one reverse step ``prior.single_step_denoise(x_t, t)``.
    ``scale`` (N,) is the cube side as a fraction of the scene, for priors conditioned on it. Noise and ``t`` are
    drawn on the CPU from ``generator`` (reproducible on every device).
    """
    squeeze = density.dim() == 4
    x = density_to_cube(density, tau)
    x = x.unsqueeze(1) if squeeze else x
    x = x.to(prior.alphas_cumprod.device, torch.float32)
    n = x.shape[0]
    lo, hi = int(t_range[0]), int(t_range[1])
    if not 0 <= lo <= hi < prior.num_timesteps:
        raise ValueError(f"t_range {t_range} must satisfy 0 <= lo <= hi < {prior.num_timesteps}")
    t = torch.randint(lo, hi + 1, (n,), generator=generator).to(x.device)
    with torch.no_grad():
        if noise:
            eps = torch.randn(x.shape, generator=generator).to(x.device)
            x = prior.add_noise(x, eps, t)
        x0 = prior.single_step_denoise(x, t, scale)
    x0 = x0.squeeze(1) if squeeze else x0
    return x0.to(density.device)


def dsds(
    prior: torch.nn.Module,
    density: Tensor,
    tau: float = 0.01,
    w: float = 0.01,
    t_range: Tuple[int, int] = (10, 50),
    noise: bool = True,
    generator: Optional[torch.Generator] = None,
    scale: Optional[Tensor] = None,
) -> Tensor:
    """DSDS in one call: :func:`dsds_targets` then :func:`dsds_loss` (unweighted).

    ``dsds(prior, density)`` is the paper form; ``dsds(prior, density, **RELEASED_DSDS)`` the released one.
    """
    x0 = dsds_targets(prior, density, tau=tau, t_range=t_range, noise=noise, generator=generator, scale=scale)
    return dsds_loss(density, x0, w)


def density_tv_3d(density_cubes: Tensor, eps: float = 1e-8) -> Tensor:
    """3D total variation of density cubes, Plenoxels [Fri+22] eq 5 form.

    ``mean_v sqrt(dx(v)^2 + dy(v)^2 + dz(v)^2)`` with forward differences along the three grid axes, over the
    voxels of each cube that have all three forward neighbours (``(R-1)^3`` per cube). We compute
    ``sqrt(s + eps) - sqrt(eps)``: exactly 0 on constant cubes, with a finite gradient there.
    """
    d = density_cubes.reshape(-1, *density_cubes.shape[-3:])
    dx = d[:, 1:, :-1, :-1] - d[:, :-1, :-1, :-1]
    dy = d[:, :-1, 1:, :-1] - d[:, :-1, :-1, :-1]
    dz = d[:, :-1, :-1, 1:] - d[:, :-1, :-1, :-1]
    return (torch.sqrt(dx.square() + dy.square() + dz.square() + eps) - math.sqrt(eps)).mean()


def density_sparsity(
    density_cubes: Tensor, kind: Literal["plenoctrees", "cauchy"] = "plenoctrees", lam: float = 0.01
) -> Tensor:
    """Sparsity prior on densities.

    ``plenoctrees`` (default; the thesis cites PlenOctrees [Yu+21b], sec. 4.1, as we read it):
    ``mean |1 - exp(-lam * sigma)|``, which saturates for large densities (``lam`` sets the density scale; it is a
    per-scene hyperparameter, and the default here is ours). ``cauchy`` (Plenoxels, SNeRG):
    ``mean log(1 + sigma^2 / 0.5)``; ``lam`` is unused there. (The released code's "sparsity" option is another
    loss again, ``mean((x + 1)^2)`` on its activated cube.)
    """
    if kind == "plenoctrees":
        return (1 - torch.exp(-lam * density_cubes)).abs().mean()
    if kind == "cauchy":
        return torch.log1p(density_cubes.square() / 0.5).mean()
    raise ValueError(f"unknown sparsity kind {kind!r}; choose 'plenoctrees' or 'cauchy'")


def visibility_loss(density: Tensor, counts: Tensor, min_views: int = 1) -> Tensor:
    """Visibility loss (eq 5.11): mean density of the samples that fewer than ``min_views`` training cameras see.

    ``V(q) = 1{sum_j v_j(q) < 1}`` with ``v_j`` the frustum test of camera j (no occlusion test, as in the paper;
    ``counts`` from :func:`prob3d_plugins.geometry.visibility.frustum_visibility_counts`). The mean is over the
    unseen samples (the released code's ``mean(density[n < 1])``); zero when every sample is seen.
    """
    unseen = counts.reshape(density.shape) < min_views
    if not bool(unseen.any()):
        return density.sum() * 0.0
    return density[unseen].mean()
