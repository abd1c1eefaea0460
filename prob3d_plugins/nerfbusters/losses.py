"""Nerfbusters regularisers (thesis sec. 5.6.3-5.6.4 and Table 5.3): DSDS on density cubes, the visibility loss,
and the baselines of Table 5.3 (in the released code's forms and in ours).

Density cubes are tensors ``(N, R, R, R)`` (or ``(N, 1, R, R, R)``) of non-negative densities sigma sampled on a
regular grid inside each cube; the diffusion prior (:class:`~prob3d_plugins.nerfbusters.cube_prior.CubePrior`) works
on occupancy in {-1, 1}.

**DSDS** (Density Score Distillation Sampling, eq 5.10). The binarised cube (``x = 1`` where ``sigma > tau``, else
-1) *is* x_t: the prior denoises it in one step at a fixed small ``t`` and the loss pushes down the densities of the
voxels it calls empty. Three settings of :func:`dsds` (keyword dicts; ``w`` goes to :func:`dsds_loss`, the rest to
:func:`dsds_targets`):

- :data:`RELEASED_DSDS` (the default everywhere): exactly ``ethanweber/nerfbusters``'
  ``apply_singlestep_cube_loss``: ``x = -1 where sigma < tau else 1`` (a density of exactly tau counts as occupied),
  no noise added, ``t = 10``, ``w = 0`` (only the "delete" term acts); the pipeline multiplies it by 0.1;
- :data:`THESIS_DSDS`: the thesis' wording (sec. 5.6.3): the same un-noised binarised cube at ``t = 10`` (the thesis
  picks a small ``t in [10, 50]``), ``x = 1 if sigma > tau``, and ``w = tau = 0.01``;
- :data:`NOISED_DSDS` (ours, not the paper's): the binary cube is first noised to a ``t`` drawn per cube from
  ``[10, 50]``. It was kept for the worry that a prior close to the identity at low ``t`` leaves an un-noised binary
  cube unchanged, making the released form inert. Measured with an earlier 419-step prior
  (``benchmarks/nerfbusters_benchmark.py prior-activity``), that worry does not hold for floaters: on 16 held-out
  prior cubes with 1% of their empty voxels made isolated floaters, the released form deletes 81.0% of the floaters
  (surface kept: 100%) and the noised form 82.4% (99.995%). Where the released form is inert is a field that exceeds
  tau everywhere: in a 300-step toy nerfacto 99.998% of the cube voxels are above tau, and both forms flip 0.002% of
  them.

Only the diffusion model's *prediction* is used: it runs under ``no_grad`` and the gradient reaches the densities
through eq 5.10 alone. The loss weight is the caller's.

**Plain SDS** (Table 5.4's ablation, the released ``use_cube_loss`` path): the densities are mapped to [-1, 1] by a
differentiable activation (:func:`density_to_x`: the released ``sigmoid`` or ``clamp``), noised to t = 9 (the released
``cube_loss_trange=(9, 10)`` with an exclusive ``randint``), and the gradient ``(1 - alphabar_t^2) (eps_theta(x_t, t)
- eps)`` is pushed into x (:func:`sds_gradient`; the released weight ``1 - alphabar_t ** 2`` squares alphabar, kept as
released); :func:`sds_surrogate` is the scalar whose gradient w.r.t. x is that gradient (the release calls
``x.backward(gradient=grad * 0.1)``: a sum over voxels, not a mean).

**Visibility loss** (eq 5.11): :func:`visibility_loss`.

**Baselines** of Table 5.3 on the same cubes:

- :func:`released_sparsity`: the released "sparsity" option, ``mean((x + 1)^2)`` on the binarised, detached cube
  (weight 1e-2). It has **no gradient**, which is why the paper's +Vis+Sparsity row equals +Vis;
- :func:`released_tv`: the released TV, ``mean(dx^2 + dy^2 + dz^2)`` of forward differences of the raw densities
  (weight 1e-7);
- :func:`density_sparsity` and :func:`density_tv_3d`: our stronger forms (a saturating PlenOctrees-style sparsity
  with a gradient; the Plenoxels TV norm);
- :func:`regnerf_depth_smoothness`: RegNeRF's depth smoothness on rendered patches of unseen views.
"""

from __future__ import annotations

from typing import Literal, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from prob3d_plugins.common.errors import ConfigError

RELEASED_DSDS = {"tau": 0.01, "w": 0.0, "t_range": (10, 10), "noise": False, "occupied_at_tau": True}
"""DSDS exactly as the released code runs it (un-noised binary cube as x_t at t = 10, w = 0; pipeline weight 0.1)."""
THESIS_DSDS = {"tau": 0.01, "w": 0.01, "t_range": (10, 10), "noise": False, "occupied_at_tau": False}
"""DSDS as the thesis words it (sec. 5.6.3): un-noised binary cube as x_t at a small fixed t (10), w = tau = 0.01."""
NOISED_DSDS = {"tau": 0.01, "w": 0.01, "t_range": (10, 50), "noise": True, "occupied_at_tau": False}
"""Our variant (not the paper's): the binary cube noised to a random t in [10, 50] per cube before the reverse step."""
DSDS_FORMS = {"released": RELEASED_DSDS, "thesis": THESIS_DSDS, "noised": NOISED_DSDS}
"""The DSDS settings by name (``--pipeline.model.dsds-form``)."""


SDS_ACTIVATIONS = ("sigmoid", "clamp")
"""The released ``density_to_x_activation`` options compared with DSDS in Table 5.4."""


def density_to_x(density: Tensor, activation: Literal["sigmoid", "clamp"], crossing: float = 0.01) -> Tensor:
    """The released ``density_to_x``, differentiable: ``sigmoid``: ``2 sigmoid(1000 (sigma - crossing)) - 1``;
    ``clamp``: ``clamp(crossing * sigma - 1, -1, 1)`` (as released: x reaches 1 at sigma = 2 / crossing)."""
    if activation == "sigmoid":
        return 2.0 * torch.sigmoid(1000.0 * (density - crossing)) - 1.0
    if activation == "clamp":
        return torch.clamp(crossing * density - 1.0, -1.0, 1.0)
    raise ConfigError(f"unknown SDS activation {activation!r}; choose from {SDS_ACTIVATIONS}")


def sds_gradient(
    prior: torch.nn.Module,
    x: Tensor,
    t: int = 9,
    generator: Optional[torch.Generator] = None,
    scale: Optional[Tensor] = None,
) -> Tensor:
    """The released ``grad_sds_unconditional``: ``(1 - alphabar_t^2) (eps_theta(x_t, t) - eps)`` with
    ``x_t = sqrt(alphabar_t) x + sqrt(1 - alphabar_t) eps`` (x: (N, R, R, R) or (N, 1, R, R, R) in [-1, 1]); no
    gradient flows through the prior. Noise is drawn on the CPU from ``generator``."""
    squeeze = x.dim() == 4
    xc = (x.detach().unsqueeze(1) if squeeze else x.detach()).to(prior.alphas_cumprod.device, torch.float32)
    tt = torch.full((xc.shape[0],), int(t), dtype=torch.long, device=xc.device)
    noise = torch.randn(xc.shape, generator=generator).to(xc.device)
    with torch.no_grad():
        eps = prior(prior.add_noise(xc, noise, tt), tt, scale)
    ab = prior.alphas_cumprod.to(xc.device)[int(t)]
    grad = (1.0 - ab**2) * (eps - noise)
    grad = grad.squeeze(1) if squeeze else grad
    return grad.to(x.device, x.dtype)


def sds_surrogate(x: Tensor, grad: Tensor) -> Tensor:
    """``sum(grad * x)`` with ``grad`` detached: its gradient w.r.t. ``x`` is ``grad`` (the released
    ``x.backward(gradient=grad)``), so its *value* means nothing."""
    return (grad.detach() * x).sum()


def density_to_cube(density: Tensor, tau: float = 0.01, occupied_at_tau: bool = False) -> Tensor:
    """Binarise densities (sec. 5.6.3): ``x = 1 if sigma > tau else -1``, float, detached, same shape.

    ``occupied_at_tau`` counts ``sigma == tau`` as occupied (the released ``where(sigma < tau, -1, 1)``).
    """
    density = density.detach()
    occupied = density >= tau if occupied_at_tau else density > tau
    return torch.where(occupied, 1.0, -1.0).to(density.dtype if density.is_floating_point() else torch.float32)


def dsds_loss(density: Tensor, denoised_x0: Tensor, w: float = 0.0) -> Tensor:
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
    t_range: Tuple[int, int] = (10, 10),
    noise: bool = False,
    generator: Optional[torch.Generator] = None,
    scale: Optional[Tensor] = None,
    occupied_at_tau: bool = True,
) -> Tensor:
    """The prior's denoised cube x0 for each density cube (same shape as ``density``), without gradients.

    Binarise at ``tau`` (:func:`density_to_cube`); draw ``t`` per cube uniformly from the integers in ``t_range``
    (the default ``(10, 10)`` is the released fixed t = 10); take the binary cube itself as x_t (the thesis and the
    released code), or with ``noise`` (our :data:`NOISED_DSDS`) first noise it to ``t`` with the scheduler's
    ``add_noise``; one reverse step ``prior.single_step_denoise(x_t, t)``. The defaults are :data:`RELEASED_DSDS`.
    ``scale`` (N,) is the cube side as a fraction of the scene, for priors conditioned on it. Noise and ``t`` are
    drawn on the CPU from ``generator`` (reproducible on every device).
    """
    squeeze = density.dim() == 4
    x = density_to_cube(density, tau, occupied_at_tau)
    x = x.unsqueeze(1) if squeeze else x
    x = x.to(prior.alphas_cumprod.device, torch.float32)
    n = x.shape[0]
    lo, hi = int(t_range[0]), int(t_range[1])
    if not 0 <= lo <= hi < prior.num_timesteps:
        raise ConfigError(f"t_range {t_range} must satisfy 0 <= lo <= hi < {prior.num_timesteps}")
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
    w: float = 0.0,
    t_range: Tuple[int, int] = (10, 10),
    noise: bool = False,
    generator: Optional[torch.Generator] = None,
    scale: Optional[Tensor] = None,
    occupied_at_tau: bool = True,
) -> Tensor:
    """DSDS in one call: :func:`dsds_targets` then :func:`dsds_loss` (unweighted).

    ``dsds(prior, density)`` is the released form; ``dsds(prior, density, **THESIS_DSDS)`` the thesis' wording and
    ``dsds(prior, density, **NOISED_DSDS)`` our noised variant.
    """
    x0 = dsds_targets(
        prior, density, tau, t_range, noise, generator=generator, scale=scale, occupied_at_tau=occupied_at_tau
    )
    return dsds_loss(density, x0, w)


def density_tv_3d(density_cubes: Tensor, eps: float = 1e-8) -> Tensor:
    """3D total variation of density cubes, Plenoxels [Fri+22] eq 5 form (ours; the released TV is :func:`released_tv`).

    ``mean_v sqrt(dx(v)^2 + dy(v)^2 + dz(v)^2)`` with forward differences along the three grid axes, over the
    voxels of each cube that have all three forward neighbours (``(R-1)^3`` per cube). We compute
    ``sqrt(s + eps) - sqrt(eps)``: exactly 0 on constant cubes, with a finite gradient there (``sqrt(eps)`` in the
    cubes' own dtype: the double ``math.sqrt(eps)`` is one float32 ulp off).
    """
    d = density_cubes.reshape(-1, *density_cubes.shape[-3:])
    dx = d[:, 1:, :-1, :-1] - d[:, :-1, :-1, :-1]
    dy = d[:, :-1, 1:, :-1] - d[:, :-1, :-1, :-1]
    dz = d[:, :-1, :-1, 1:] - d[:, :-1, :-1, :-1]
    s = dx.square() + dy.square() + dz.square()
    return (torch.sqrt(s + eps) - s.new_tensor(eps).sqrt()).mean()


def density_sparsity(
    density_cubes: Tensor, kind: Literal["plenoctrees", "cauchy"] = "plenoctrees", lam: float = 0.01
) -> Tensor:
    """Sparsity prior on densities.

    ``plenoctrees`` (default; the thesis cites PlenOctrees [Yu+21b], sec. 4.1, as we read it):
    ``mean |1 - exp(-lam * sigma)|``, which saturates for large densities (``lam`` sets the density scale; it is a
    per-scene hyperparameter, and the default here is ours). ``cauchy`` (Plenoxels, SNeRG):
    ``mean log(1 + sigma^2 / 0.5)``; ``lam`` is unused there. Ours, with a gradient; the released code's "sparsity"
    option is :func:`released_sparsity`, which has none.
    """
    if kind == "plenoctrees":
        return (1 - torch.exp(-lam * density_cubes)).abs().mean()
    if kind == "cauchy":
        return torch.log1p(density_cubes.square() / 0.5).mean()
    raise ConfigError(f"unknown sparsity kind {kind!r}; choose 'plenoctrees' or 'cauchy'")


def released_sparsity(density_cubes: Tensor, tau: float = 0.01) -> Tensor:
    """The released code's "sparsity" loss: ``mean((x + 1)^2)`` on the binarised, detached cube ``x`` (weight 1e-2).

    ``x`` comes from ``where(sigma.detach() < tau, -1, 1)``, so the value counts occupied voxels (4 each) and the loss
    has **no gradient**: a fine-tune with it is the same as one without (Table 5.3: +Vis+Sparsity = +Vis). The
    returned tensor is a constant (``requires_grad`` False).
    """
    x = density_to_cube(density_cubes, tau, occupied_at_tau=True)
    return ((x + 1.0) ** 2).mean()


def released_tv(density_cubes: Tensor) -> Tensor:
    """The released code's TV loss: ``mean(dx^2 + dy^2 + dz^2)`` of forward differences of the raw densities.

    Differences along the three grid axes over the ``(R-1)^3`` voxels with all three forward neighbours, as
    ``apply_total_variation_loss``; the released weight is 1e-7.
    """
    d = density_cubes.reshape(-1, *density_cubes.shape[-3:])
    dx = d[:, 1:, :-1, :-1] - d[:, :-1, :-1, :-1]
    dy = d[:, :-1, 1:, :-1] - d[:, :-1, :-1, :-1]
    dz = d[:, :-1, :-1, 1:] - d[:, :-1, :-1, :-1]
    return (dx.square() + dy.square() + dz.square()).mean()


def regnerf_depth_smoothness(depth_patches: Tensor) -> Tensor:
    """RegNeRF [Nie+22] depth smoothness on rendered (P, S, S) depth patches: ``mean(dx^2 + dy^2)``.

    Forward differences over the ``(S-1)^2`` pixels with both neighbours (the released ``apply_regnerf_loss``; its
    weight is 1e-7).
    """
    d = depth_patches.reshape(-1, *depth_patches.shape[-2:])
    dx = d[:, :-1, 1:] - d[:, :-1, :-1]
    dy = d[:, 1:, :-1] - d[:, :-1, :-1]
    return (dx.square() + dy.square()).mean()


def visibility_loss(density: Tensor, counts: Tensor, min_views: int = 1) -> Tensor:
    """Visibility loss (eq 5.11): mean density of the samples that fewer than ``min_views`` training cameras see.

    ``V(q) = 1{sum_j v_j(q) < 1}`` with ``v_j`` the frustum test of camera j (no occlusion test, as in the paper;
    ``counts`` from :func:`prob3d_plugins.protocol.visibility.frustum_visibility_counts`). The mean is over the
    unseen samples (the released code's ``mean(density[n < 1])``); zero when every sample is seen.
    """
    unseen = counts.reshape(density.shape) < min_views
    if not bool(unseen.any()):
        return density.sum() * 0.0
    return density[unseen].mean()
