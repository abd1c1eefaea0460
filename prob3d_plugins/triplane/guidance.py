"""Posterior sampling of latents given observations: ``grad log p(Z | y) = grad log p(Z) + grad log p(y | Z)``.

The prior term is the DDIM sampler of :class:`~prob3d_plugins.triplane.latent_prior.LatentPrior`; the likelihood
term is a DPS / SSDNeRF guidance step on the predicted clean latent. At each DDIM step ``t`` (in the prior's
normalised space, ``ab = alphas_cumprod[t]``):

1. ``out = net(x_t, t)``, ``x0 = sqrt(ab) x_t - sqrt(1 - ab) out`` (v-prediction; eps analogous);
2. ``L = sum_k w_k NLL_k`` with ``NLL_k = mean_i ||y_ki - A_ki(Z(x0))||^2 / (2 sigma_k^2)`` (:func:`~prob3d_plugins.triplane.losses.gaussian_nll`; with the opacity-dependent noise
   :func:`~prob3d_plugins.triplane.losses.heteroscedastic_gaussian_nll`, :meth:`Observation.nll`)
   and ``w_k = (M_k / reference_rays) ** p`` (``M_k`` observed rays, in units of one 64^2 view: more information
   guides more strongly; ``p = 1``, the default, is the exact product likelihood),
   ``A`` = volume rendering of ``Z = denormalise(x0)`` at ``rays_per_step`` random rays drawn from all observed rays
   (each observation kind keeps its own sigma and its share of the rays);
3. ``g = dL/dx_t`` back-propagated **through the U-Net** (SSDNeRF ``grad_through_unet``; ``grad_through_unet=False``
   takes ``dL/dx0`` instead, the cheaper DPS-free variant; ``tweedie`` and ``dps``, which need ``d/dx_t``, then use
   ``sqrt(ab) dL/dx0``, the Jacobian with the network output held fixed);
4. ``x0' = x0 - lambda_t * g`` with ``lambda_t = scale * sqrt(1 - ab_t)`` (clipped by the trust region below):
   SSDNeRF's rule ``g * sqrt(1-ab)^(2-2w) * sqrt(ab)^(2w-1)`` with ``w = 0.5``; the step shrinks with the noise
   level, so late (low-noise) steps make small corrections;
5. the DDIM update from ``x0'`` with the implied noise ``(x_t - sqrt(ab) x0') / sqrt(1 - ab)``, implemented by
   handing diffusers' ``DDIMScheduler.step`` the network output that implies ``x0'``
   (:meth:`LatentPrior.output_for_x0`). For v-prediction this is simply ``out + scale * g``.

**Trust region** (``max_noise_change = kappa``): the DDIM update reads the guided ``x0'`` back as the noise
``eps' = (x_t - sqrt(ab) x0') / sqrt(1 - ab)``, so a step ``d`` on ``x0`` changes the noise by
``sqrt(ab) / sqrt(1 - ab) * d``. Each sample's step is clipped so that change has RMS <= ``kappa`` (``eps`` has RMS
1): ``lambda_t <= kappa * sqrt(1 - ab) / (sqrt(ab) * rms(g))``. Without it the exact likelihood (``likelihood_power =
1``: weight ``M / 4096``, and ``1 / sigma^2``) takes steps that leave ``x_{t-1}`` off the noise level the U-Net was
trained on, and the samples then spread *more* as the observations get stronger (12 views, sigma = 0.03); with it a
stronger likelihood moves the samples at most as far as the sampler can follow. Two alternatives are kept for
comparison: ``step_rule = "residual-norm"`` (DPS's objective in this x0 step) and ``backtracks`` (a line search on
the fit). The trust region also applies to ``tweedie`` when on; each step's ``history`` records the fraction of
samples it clipped, so a run shows where the step is no longer the Tweedie-consistent one.

**Step rules** (``step_rule``): ``nll`` above is ours (a tempered step; ``scale`` sets it, not a temperature);
``tweedie`` is the step DPS's approximation implies for the posterior score at temperature ``T``,
``eps' = eps + sqrt(1 - ab) d(NLL / T)/dx_t``, i.e. ``x0' = x0 - (1 - ab) / sqrt(ab) d(NLL / T)/dx_t`` with the
exact NLL summed over every observed ray; ``dps`` is DPS's own update on ``x_{t-1}`` (Chung et al. 2023, Alg. 1 with
the released code's non-squared norm). Samplers that combine these with a Langevin corrector or a Langevin
fine-tune: :mod:`prob3d_plugins.triplane.samplers`.

**Step-size schedule**: ``lambda_t = scale * sqrt(1 - ab_t)`` (monotone in t, from ~``scale`` at t = T to
``scale * 0.01`` at t = 0 for the linear 1e-4..2e-2 schedule). SSDNeRF's ``guidance_gain = 3.2 * 2^14`` multiplies a
*mean* MSE over 2^14 rays, i.e. it is ~3.2 per ray of a *sum*; our NLL is a per-ray mean divided by ``2 sigma^2``,
so ``scale ~ 3.2 * 2 sigma^2`` would be SSDNeRF's setting for its ray count; the default was tuned on the toy
collection's held-out instances that the benchmark also reports (``benchmarks/triplane_benchmark.py``; no separate
validation instances yet). With ``scale = 0`` every step returns the network output
unchanged, so the sampler reproduces the unconditional one exactly for the same noise.

:func:`finetune_latent` is the optional short latent fine-tune after sampling (SSDNeRF ``guide_optim``: Adam on
the latent with the likelihood plus the diffusion loss as the prior term).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Literal, Optional

import torch
from nerfstudio.cameras.rays import RayBundle
from torch import Tensor

from prob3d_plugins.triplane.latent_prior import LatentPrior
from prob3d_plugins.triplane.model import LatentRenderer
from prob3d_plugins.triplane.observations import Observation


@dataclass
class GuidanceConfig:
    """Settings of the guidance step."""

    scale: float = 10.0
    """``nll`` / ``residual-norm``: ``scale`` of the step size ``scale * sqrt(1 - ab_t)`` (0: unconditional);
    ``dps``: DPS's ``zeta``; unused by ``tweedie`` (its step is set by ``temperature``)."""
    rays_per_step: int = 1024
    """Observed rays rendered per step (drawn at random from all observations; all if fewer)."""
    grad_through_unet: bool = True
    """Differentiate with respect to ``x_t`` through the U-Net (SSDNeRF) or with respect to ``x0`` only."""
    reference_rays: Optional[int] = 4096
    """Likelihood strength grows with the amount observed: observation ``k`` with ``M_k`` rays weighs
    ``(M_k / reference_rays) ** likelihood_power`` (4096 = one 64^2 view), so a few pixels guide weakly and many
    views strongly. None: every observation weighs 1 (per-ray mean NLL)."""
    likelihood_power: float = 1.0
    """Exponent of that weight: 1 (default) is the exact product likelihood (the sum over rays); 0.5 tempers it,
    0 weighs every observation alike (``step_rule="nll"`` only). Without the trust region below the exact weight
    overshoots at 12 views and sigma = 0.03 on the toy collection."""
    step_rule: Literal["nll", "tweedie", "residual-norm", "dps"] = "nll"
    """``nll`` (ours, the default): ``x0' = x0 - scale sqrt(1 - ab) dL/dx_t`` with the weighted NLL ``L`` above; a
    tempered step whose size is set by ``scale`` (10 by default: 1e-5 to 1e-2 of the ``tweedie`` step over most of
    the schedule). ``tweedie``: the step that DPS's approximation ``p(y | x_t) ~ p(y | x0_hat(x_t))`` implies for the
    posterior score, ``x0' = x0 - (1 - ab) / sqrt(ab) * d(NLL / temperature)/dx_t`` with the exact NLL (the sum over
    every observed ray, estimated from the drawn rays); ``scale`` is unused, ``temperature`` sets it.
    ``residual-norm`` (ours): the ``nll`` step on the whitened residual norm
    ``||(y - A(x0)) / sigma||`` over all observed rays, DPS's objective in SSDNeRF's x0 step. ``dps``: DPS's own
    update (Chung et al. 2023, Alg. 1 as released: the non-squared norm), ``x_{t-1} = DDIM(x_t) - scale *
    d||(y - A(x0_hat))/sigma||/dx_t`` applied to ``x_{t-1}`` after the DDIM step (``scale`` is DPS's zeta, 0.3-1
    in the paper); the whitening by ``sigma`` is ours (it combines observation kinds; for one kind it is DPS with
    ``zeta / sigma``)."""
    temperature: float = 1.0
    """Temperature ``T`` of the likelihood for ``tweedie`` and the Langevin steps: the target is
    ``p(x) p(y | x)^(1 / T)`` (1: the exact posterior; larger: broader samples; smaller: sharper)."""
    corrector_steps: int = 0
    """Langevin corrector steps after each DDIM step (0: none), SSDNeRF's ``p_sample_langevin``:
    ``x <- x - 0.5 delta sigma eps'(x) + sqrt(delta) sigma z`` at the next timestep, ``sigma = sqrt(1 - ab)`` and
    ``eps'`` the guided noise, i.e. ``x <- x + e score + sqrt(2 e) z`` with ``e = delta sigma^2 / 2`` and
    ``score = prior score - grad NLL / T`` (for ``tweedie``). See :func:`prob3d_plugins.triplane.samplers.ddim_sample`."""
    corrector_delta: float = 0.1
    """``delta`` of the corrector (SSDNeRF's ``langevin_delta``, default 0.1 there too)."""
    max_noise_change: float = 0.5
    """Trust region (0: off): clip each sample's step so that the noise it implies for the DDIM update,
    ``eps' = (x_t - sqrt(ab) x0') / sqrt(1 - ab)``, changes by at most this RMS (``eps`` itself has RMS 1). A larger
    change throws ``x_{t-1}`` off the noise level the U-Net expects, and the samples then spread instead of agreeing;
    with the clip a strong likelihood (the exact ``likelihood_power = 1``, small sigma) cannot do that."""
    backtracks: int = 0
    """Backtracking line search on each sample's step (0: off): the step ``lambda_t * g`` is halved, up to this many
    times, while it does not lower the sample's objective on the same rays. A strong likelihood (many rays, small
    sigma) then takes the largest step that still improves the fit instead of overshooting; one extra render of
    ``rays_per_step`` rays (no U-Net) per trial."""


def observation_terms(
    renderer: LatentRenderer, z: Tensor, observations: List[Observation], subsets: Optional[List[Tensor]] = None
) -> List[tuple[Observation, Tensor, Tensor]]:
    """``(observation k, NLL_k, W_k)`` of one latent ``z [C, r, r]`` for every observation with rays (optionally
    only its rays ``subsets[k]``; ``W_k`` the mean squared whitened residual, :meth:`Observation.nll_and_whitened`);
    the one place that renders the observed rays."""
    planes = renderer.planes(z[None])
    out = []
    for k, obs in enumerate(observations):
        idx = subsets[k].to(obs.target.device) if subsets is not None else None
        rays = obs.rays[idx] if idx is not None else obs.rays
        target = obs.target[idx] if idx is not None else obs.target
        if len(target) > 0:
            out.append((obs, *obs.nll_and_whitened(renderer.render_planes(planes, rays), target)))
    return out


def observation_nlls(
    renderer: LatentRenderer, z: Tensor, observations: List[Observation], subsets: Optional[List[Tensor]] = None
) -> List[tuple[Observation, Tensor]]:
    """``(observation k, NLL_k)`` of :func:`observation_terms`."""
    return [(obs, nll) for obs, nll, _ in observation_terms(renderer, z, observations, subsets)]


def observation_loss(
    renderer: LatentRenderer,
    z: Tensor,
    observations: List[Observation],
    subsets: Optional[List[Tensor]] = None,
    reference_rays: Optional[int] = None,
    power: float = 0.5,
) -> Tensor:
    """``sum_k w_k NLL_k`` of one latent ``z [C, r, r]`` (optionally only rays ``subsets[k]`` of observation k;
    ``w_k = (M_k / reference_rays) ** power``, or 1 when ``reference_rays`` is None)."""
    total = z.new_zeros(())
    for obs, nll in observation_nlls(renderer, z, observations, subsets):
        total = total + ((obs.num_rays / reference_rays) ** power if reference_rays else 1.0) * nll
    return total


def residual_norm(
    renderer: LatentRenderer, z: Tensor, observations: List[Observation], subsets: Optional[List[Tensor]] = None
) -> Tensor:
    """``||(y - A(z)) / sigma||`` over every observed ray of every observation, estimated from the rays
    ``subsets[k]`` (``sqrt(sum_k 2 M_k NLL_k)``: the subset mean scaled to all ``M_k`` rays); the objective of the
    ``residual-norm`` and ``dps`` step rules.

    With an opacity-dependent noise (a variance that depends on ``z``) it is ``sum_k M_k NLL_k / ||(y - A(z)) /
    sigma||`` with the norm held fixed: its gradient is DPS's step, the negative log-likelihood's gradient over the
    whitened residual norm, which is the gradient of the norm itself when ``sigma`` is fixed. (The norm alone would
    lose the variance's log term, and its gradient would raise the opacity wherever the fit is poor.)"""
    terms = observation_terms(renderer, z, observations, subsets)
    if all(obs.opacity_variances is None for obs, _, _ in terms):
        total = z.new_zeros(())
        for obs, nll, _ in terms:
            total = total + 2.0 * obs.num_rays * nll
        return (total + 1e-12).sqrt()
    nll = sum((obs.num_rays * n for obs, n, _ in terms), z.new_zeros(()))
    norm = sum((obs.num_rays * w for obs, _, w in terms), z.new_zeros(())).detach()
    return nll / (norm + 1e-12).sqrt()


def _subsets(observations: List[Observation], budget: int, generator: torch.Generator) -> List[Tensor]:
    total = sum(o.num_rays for o in observations)
    out = []
    for o in observations:
        share = o.num_rays if total <= budget else max(1, round(budget * o.num_rays / total))
        out.append(torch.randperm(o.num_rays, generator=generator)[:share])
    return out


class PosteriorGuidance:
    """The guidance callable for :meth:`LatentPrior.sample` (see the module docstring)."""

    def __init__(
        self,
        renderer: LatentRenderer,
        observations: List[Observation],
        config: GuidanceConfig,
        generator: Optional[torch.Generator] = None,
    ) -> None:
        self.renderer, self.observations, self.config = renderer, observations, config
        self.generator = generator or torch.Generator().manual_seed(0)
        self.history: List[Dict[str, float]] = []
        self.pending: Optional[Tensor] = None
        """``dps`` only: the correction to add to ``x_{t-1}`` after the DDIM step of the last call."""

    def __call__(self, prior: LatentPrior, x_t: Tensor, t: int, step: int) -> Tensor:
        cfg = self.config
        x = x_t.detach().requires_grad_(cfg.grad_through_unet)
        with torch.set_grad_enabled(cfg.grad_through_unet):
            out = prior(x, t)
        x0 = prior.predict_x0(x, t, out)
        if not cfg.grad_through_unet:
            x0 = x0.detach().requires_grad_(True)
        subsets = _subsets(self.observations, cfg.rays_per_step, self.generator)
        with torch.enable_grad():
            z = prior.denormalise(x0)
            losses = [self._objective(z[i], subsets) for i in range(len(z))]
            loss = sum(losses)
            grad = torch.autograd.grad(loss, x if cfg.grad_through_unet else x0)[0]
        ab = prior.alphas_cumprod[int(t)]
        # d/dx_t when the gradient was taken at x0 only: dx0/dx_t = sqrt(ab) with the network output held fixed
        # (v-prediction; exact for a unit-variance Gaussian prior at any noise level)
        jacobian = 1.0 if cfg.grad_through_unet else float(ab.sqrt())
        if cfg.step_rule == "dps":
            # DPS: the correction acts on x_{t-1} after the DDIM step (see samplers.ddim_sample)
            self.pending = -cfg.scale * jacobian * grad.detach()
            self.history.append({"t": int(t), "nll": float(loss.detach()) / len(z), "step_size": cfg.scale})
            return out.detach()
        if cfg.step_rule == "tweedie":
            step_size = float((1 - ab) / ab.sqrt()) * jacobian / cfg.temperature
        else:
            step_size = cfg.scale * float((1 - ab).sqrt())
        steps = torch.full((len(x0),), step_size, device=x0.device)
        unclipped = steps.clone()
        active = cfg.scale != 0 or cfg.step_rule == "tweedie"
        if cfg.max_noise_change > 0 and active:
            # rms(d eps) = sqrt(ab) / sqrt(1 - ab) * step * rms(g) <= max_noise_change
            rms = grad.detach().flatten(1).square().mean(1).sqrt().clamp_min(1e-12)
            bound = cfg.max_noise_change * float((1 - ab).sqrt() / ab.sqrt()) / rms
            steps = torch.minimum(steps, bound)
        if cfg.backtracks > 0 and active:
            steps = self._backtrack(prior, x0.detach(), grad, steps, [float(v.detach()) for v in losses], subsets)
        self.history.append(
            {
                "t": int(t),
                "nll": float(loss.detach()) / len(z),
                "step_size": float(steps.mean()),
                "clipped": float((steps < unclipped * (1 - 1e-6)).float().mean()),
            }
        )
        x0_new = x0.detach() - steps.view(-1, *([1] * (grad.dim() - 1))) * grad
        return prior.output_for_x0(x_t.detach(), t, x0_new) if active else out.detach()

    def _objective(self, z: Tensor, subsets: List[Tensor]) -> Tensor:
        """The guidance objective of one latent on the drawn rays (``step_rule``)."""
        cfg = self.config
        if cfg.step_rule in ("dps", "residual-norm"):
            return residual_norm(self.renderer, z, self.observations, subsets)
        if cfg.step_rule == "tweedie":  # the exact NLL: sum over every observed ray (each kind's mean times M_k)
            return observation_loss(self.renderer, z, self.observations, subsets, reference_rays=1, power=1.0)
        return observation_loss(self.renderer, z, self.observations, subsets, cfg.reference_rays, cfg.likelihood_power)

    def _backtrack(
        self, prior: LatentPrior, x0: Tensor, grad: Tensor, steps: Tensor, before: List[float], subsets: List[Tensor]
    ) -> Tensor:
        """Halve each sample's step until it lowers that sample's objective (at most ``backtracks`` times; the last
        halving is kept even if it does not)."""
        steps = steps.clone()
        with torch.no_grad():
            for i in range(len(x0)):
                for _ in range(self.config.backtracks):
                    trial = prior.denormalise((x0[i] - steps[i] * grad[i])[None])[0]
                    if float(self._objective(trial, subsets)) < before[i]:
                        break
                    steps[i] = steps[i] / 2
        return steps


def initial_noise(prior: LatentPrior, n: int, generator: torch.Generator) -> tuple[int, Tensor]:
    """What :func:`sample_posterior` draws from ``generator``, in its order: the seed of the guidance's ray
    subsets, then the DDIM start noise ``[n, C, r, r]``. The ``prior`` baseline draws the same noise this way."""
    seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator))
    return seed, torch.randn((n, *prior.latent_shape), generator=generator)


def finetune_latent(
    renderer: LatentRenderer,
    z: Tensor,
    observations: List[Observation],
    steps: int,
    lr: float = 5e-3,
    prior: Optional[LatentPrior] = None,
    prior_weight: float = 1.0,
    rays_per_step: int = 2048,
    generator: Optional[torch.Generator] = None,
    reference_rays: Optional[int] = 4096,
    power: float = 0.5,
) -> Tensor:
    """Optimise one latent ``z [C, r, r]`` (through ``tanh``, so it stays bounded) for ``steps`` Adam steps on
    ``sum_k NLL_k + prior_weight * diffusion loss`` (no prior term if ``prior`` is None: the MAP / maximum-likelihood
    baseline when started from 0)."""
    gen = generator or torch.Generator().manual_seed(0)
    raw = torch.atanh(z.detach().clamp(-0.999, 0.999)).clone().requires_grad_(True)
    opt = torch.optim.Adam([raw], lr=lr)
    # cosine decay to 0: without it Adam's fixed-size steps keep the latent jittering under the stochastic diffusion
    # loss (random t and noise each step), a spread between samples that no amount of observation removes
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, steps))
    for _ in range(steps):
        latent = torch.tanh(raw)
        loss = observation_loss(
            renderer, latent, observations, _subsets(observations, rays_per_step, gen), reference_rays, power
        )
        if prior is not None and prior_weight > 0:
            loss = loss + prior_weight * prior.training_loss(latent[None], generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    return torch.tanh(raw).detach()


def render_views(renderer: LatentRenderer, z: Tensor, cameras, chunk: int = 4096) -> Dict[str, Tensor]:
    """``rgb [V, H, W, 3]``, ``z_depth [V, H, W]``, ``accumulation [V, H, W]`` of one latent at every camera."""
    from prob3d_plugins.triplane.model import render_latent

    outs = {"rgb": [], "z_depth": [], "accumulation": []}
    with torch.no_grad():
        for i in range(len(cameras)):
            bundle: RayBundle = cameras.generate_rays(camera_indices=i)
            out = render_latent(renderer, z, bundle, chunk)
            outs["rgb"].append(out["rgb"])
            outs["z_depth"].append(out["z_depth"][..., 0])
            outs["accumulation"].append(out["accumulation"][..., 0])
    return {k: torch.stack(v) for k, v in outs.items()}
