"""Named posterior samplers: the guidance step of :mod:`.guidance` inside one DDIM loop, optionally with a Langevin
corrector after each DDIM step or a Langevin fine-tune after the last one.

====================  =========================================================================================
sampler               what it does
====================  =========================================================================================
``guided-finetune``   (ours; the default, with the predictive noise: :data:`DEFAULT_SAMPLER`; chosen among the three
                      samplers on the family-stratified collection's 6 validation instances) DDIM
                      with the ``step_rule`` given (``nll`` by default: a tempered step whose size ``scale``
                      sets), then ``finetune_steps`` Adam steps per sample on the exact likelihood plus the
                      diffusion loss (SSDNeRF's ``guide_optim``-style fine-tune). The fine-tune is an optimiser:
                      with dense observations it is a per-sample maximum-likelihood fit, so the spread of its
                      samples is not a posterior spread (the predictive noise is what is calibrated).
``guided``            (ours; second on validation and faster: 0.7 against 6.3 s per sample there) the guidance
                      without the fine-tune.
``tweedie``           DDIM with the ``tweedie`` step rule: the likelihood step that DPS's approximation
                      ``p(y | x_t) ~ p(y | x0_hat(x_t))`` implies for the posterior score at temperature ``T``
                      (``GuidanceConfig.temperature``, 1: the exact posterior under that approximation).
``tweedie-langevin``  ``tweedie`` plus ``corrector_steps`` Langevin corrector steps after each DDIM step, in
                      SSDNeRF's form (``p_sample_langevin`` of its released ``GaussianDiffusion``:
                      ``x <- x - 0.5 delta sigma eps'(x) + sqrt(delta) sigma z`` at the next timestep, with the
                      guided noise ``eps'``): a Langevin step ``x <- x + e score + sqrt(2 e) z``,
                      ``e = delta sigma^2 / 2``, ``score = prior score - grad NLL / T``.
``tweedie-ula``       (ours) ``tweedie``, then ``finetune_steps`` steps of the unadjusted Langevin algorithm at
                      temperature ``T`` (:func:`langevin_finetune`): the fine-tune as an MCMC step with the
                      target's noise instead of an optimiser.
====================  =========================================================================================

The trust region of :class:`~.guidance.GuidanceConfig` (``max_noise_change``) applies to the ``tweedie`` step too
when it is on; then the step is not the Tweedie-consistent one wherever it binds (the guidance history records the
fraction of samples clipped at each step). ``ula_max_drift`` plays the same part in the ULA fine-tune.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Dict, List, Literal, Optional

import torch
from torch import Tensor

from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.triplane.guidance import (
    GuidanceConfig,
    PosteriorGuidance,
    _subsets,
    initial_noise,
    observation_loss,
)
from prob3d_plugins.triplane.latent_prior import LatentPrior
from prob3d_plugins.triplane.model import LatentRenderer
from prob3d_plugins.triplane.observations import Observation

SAMPLERS = ("guided-finetune", "guided", "tweedie", "tweedie-langevin", "tweedie-ula")
"""Names of the samplers (module docstring)."""
SamplerName = Literal["guided-finetune", "guided", "tweedie", "tweedie-langevin", "tweedie-ula"]
"""Type of a sampler name."""
DEFAULT_SAMPLER: SamplerName = "guided-finetune"
DEFAULT_TEMPERATURE = 1.0
DEFAULT_PREDICTIVE_NOISE = 0.2
DEFAULT_PREDICTIVE_DOF: Optional[float] = 3.0
DEFAULT_PREDICTIVE_STD_GAIN = 1.0
"""The default sampler and temperature of ``prob3d-posterior`` and the benchmark, and the predictive RGB noise the
samples are convolved with: per pixel and channel a Student t of 3 dof whose scale is ``sqrt(s^2 + 1^2 Var_k)``
(``Var_k``: the samples' variance there; ``s``: :data:`DEFAULT_PREDICTIVE_RESIDUAL_SCALE` times the observed
residual when RGB is observed, else this 0.2). Chosen on the 6 validation instances (100-105) of the
family-stratified 112-instance collection (``prob3d-make-scene collection --stratify-heldout``: two meshes, two
primitives and two composed shapes, the test instances the same mix) at all ten benchmark levels (N = 16, 25 DDIM
steps), among the three samplers ``guided-finetune``, ``guided`` and ``tweedie-langevin`` (T = 1000) x 13 scales
(0.05-0.5) x 5 kernels (Gaussian, Student t with 2, 3, 5, 10 dof) x 4 spread gains (0-3), with and without the
residual scale (7 factors 0.5-1.2), 1203 candidates, by the object pixels' coverage error of the predictive 50% /
90% intervals (``benchmarks/triplane_benchmark.py choose-default`` then ``rescore``:
``benchmarks/results/triplane_col112s_choose_default_3samplers_2026-12-17.md``): 0.150 +- 0.097 (0 is
calibrated; posterior-mean PSNR 19.29 dB, 6.3 s per sample on one CPU thread); ``guided``'s best 0.163 +- 0.091
(18.80 dB, 0.7 s: pass ``--sampler guided`` for the fast sampler), ``tweedie-langevin``'s best 0.182 +- 0.088
(18.85 dB, 2.0 s). ``guided-finetune`` also ranks first on each half of the validation instances (0.136 on
100-102, 0.142 on 103-105). The noise is a calibrated stand-in for what the auto-decoder cannot render; the
gain widens it where the samples disagree. How these defaults changed: ``CHANGELOG.md``. The library's own :class:`~.guidance.GuidanceConfig` keeps ``temperature = 1``."""
DEFAULT_PREDICTIVE_RESIDUAL_SCALE: Optional[float] = 0.7
"""The default instance-adaptive RGB noise: when RGB is observed, the scale ``0.2`` above becomes ``0.7 r``, with
``r`` the samples' RMS residual on the observed object rays beyond the observations' own noise
(``observed_rgb_object_excess``, :func:`~prob3d_plugins.triplane.posterior_run.observed_residuals`); with depth alone it
stays 0.2 (the fallback, chosen with it on the levels without RGB). The gain and kernel are as above: a t of 3
dof and scale ``sqrt((0.7 r)^2 + Var_k)``. Chosen with the sampler and kernel above (same instances, same
ranking; ``guided``'s own choice was ``0.6 r``). None: one scale for every instance."""
DEFAULT_DEPTH_PREDICTIVE_NOISE: Optional[float] = 0.075
DEFAULT_DEPTH_PREDICTIVE_DOF: Optional[float] = None
DEFAULT_DEPTH_PREDICTIVE_STD_GAIN = 1.0
"""The default predictive z-depth noise: a Gaussian of scale ``sqrt(0.075^2 + Var_k)`` (scene units; the box is 2
wide), chosen the same way on the chosen sampler's validation samples among 9 scales (0.005-0.2) x the same kernels
and gains (``guided-finetune``'s samples: coverage error 0.182 +- 0.193; on ``guided``'s the same choice, 0.179 +-
0.136; a t of 2 dof and scale 0.05: 0.232 on ``guided``'s; the depth likelihood's sigma 0.02: 0.691)."""


def sampler_guidance(sampler: str, guidance: GuidanceConfig) -> GuidanceConfig:
    """The guidance settings ``sampler`` runs with: ``tweedie*`` use the ``tweedie`` step rule, only
    ``tweedie-langevin`` keeps ``corrector_steps``; the other settings are ``guidance``'s."""
    if sampler not in SAMPLERS:
        raise ConfigError(f"unknown sampler {sampler!r}; choose from {', '.join(SAMPLERS)}")
    if sampler.startswith("tweedie"):
        return dataclasses.replace(
            guidance,
            step_rule="tweedie",
            corrector_steps=guidance.corrector_steps if sampler == "tweedie-langevin" else 0,
        )
    return dataclasses.replace(guidance, corrector_steps=0)


def finetune_kind(sampler: str) -> Optional[Literal["adam", "ula"]]:
    """What follows the DDIM loop of ``sampler``: the Adam fine-tune, the ULA fine-tune, or nothing."""
    return {"guided-finetune": "adam", "tweedie-ula": "ula"}.get(sampler)


def langevin_step(x: Tensor, score: Tensor, step: float, noise: Tensor) -> Tensor:
    """One unadjusted Langevin step ``x + e score + sqrt(2 e) z`` (stationary law ``exp(log p)`` as ``e -> 0``)."""
    return x + step * score + math.sqrt(2.0 * step) * noise


def langevin_corrector(
    x: Tensor,
    t: int,
    eps_fn: Callable[[Tensor, int], Tensor],
    alphas_cumprod: Tensor,
    delta: float,
    steps: int,
    generator: torch.Generator,
) -> Tensor:
    """``steps`` corrector steps at timestep ``t`` in SSDNeRF's form, ``x <- x - 0.5 delta sigma eps(x) + sqrt(delta)
    sigma z`` with ``sigma = sqrt(1 - ab_t)``: :func:`langevin_step` with ``score = -eps / sigma`` and
    ``e = delta sigma^2 / 2``. ``eps_fn(x, t)`` is the (guided) noise prediction; ``z`` is drawn from ``generator``
    (CPU) and moved to ``x``'s device."""
    sigma = float((1 - alphas_cumprod[int(t)]).sqrt())
    step = 0.5 * delta * sigma**2
    for _ in range(steps):
        noise = torch.randn(x.shape, generator=generator).to(x.device)
        x = langevin_step(x, -eps_fn(x, t) / sigma, step, noise)
    return x


def ddim_sample(
    prior: LatentPrior,
    noise: Tensor,
    steps: int,
    guidance: PosteriorGuidance,
    generator: torch.Generator,
    callback: Optional[Callable[[int], None]] = None,
) -> Tensor:
    """Guided DDIM (eta 0, diffusers' ``DDIMScheduler`` of :meth:`LatentPrior.ddim`) from ``noise``; the ``dps``
    step rule's correction is added to ``x_{t-1}``, and ``guidance.config.corrector_steps`` Langevin steps follow
    each DDIM step (not the last, whose target is the clean latent). Returns the latents (denormalised)."""
    cfg = guidance.config
    if cfg.corrector_steps and cfg.step_rule == "dps":
        raise ConfigError("the Langevin corrector needs a step rule that guides the noise (not dps)")
    sched = prior.ddim(steps)
    timesteps = [int(t) for t in sched.timesteps]
    x = noise.to(prior.alphas_cumprod.device)

    def guided_eps(x_t: Tensor, t: int) -> Tensor:
        x0 = prior.predict_x0(x_t, t, guidance(prior, x_t, t, -1))
        ab = prior.alphas_cumprod[t]
        return (x_t - ab.sqrt() * x0) / (1 - ab).sqrt()

    for i, t in enumerate(timesteps):
        out = guidance(prior, x, t, i)
        x = sched.step(out.detach(), t, x, eta=0.0).prev_sample
        if guidance.pending is not None:
            x, guidance.pending = x + guidance.pending, None
        if cfg.corrector_steps and i + 1 < len(timesteps):
            x = langevin_corrector(
                x,
                timesteps[i + 1],
                guided_eps,
                prior.alphas_cumprod,
                cfg.corrector_delta,
                cfg.corrector_steps,
                generator,
            ).detach()
        if callback is not None:
            callback(i)
    return prior.denormalise(x)


def sample_posterior(
    prior: LatentPrior,
    renderer: LatentRenderer,
    observations: List[Observation],
    n: int,
    steps: int,
    config: GuidanceConfig,
    generator: torch.Generator,
    callback: Optional[Callable[[int], None]] = None,
) -> tuple[Tensor, list]:
    """``n`` posterior latents ``[n, C, r, r]`` by :func:`ddim_sample` (``callback(i)`` after each DDIM step) from the
    noise of :func:`~.guidance.initial_noise`; returns (latents, per-step history)."""
    seed, noise = initial_noise(prior, n, generator)
    guidance = PosteriorGuidance(renderer, observations, config, torch.Generator().manual_seed(seed))
    corrector_gen = torch.Generator().manual_seed(seed + 1)
    z = ddim_sample(prior, noise, steps, guidance, corrector_gen, callback)
    return z, guidance.history


def langevin_finetune(
    prior: LatentPrior,
    renderer: LatentRenderer,
    z: Tensor,
    observations: List[Observation],
    steps: int,
    generator: torch.Generator,
    temperature: float = 1.0,
    delta: float = 0.1,
    timestep: int = 20,
    rays_per_step: int = 2048,
    max_drift: float = 1.0,
    history: Optional[List[Dict[str, float]]] = None,
    callback: Optional[Callable[[int], None]] = None,
) -> Tensor:
    """The fine-tune as an MCMC step (ours): ``steps`` unadjusted Langevin steps on the latents ``z [N, C, r, r]`` in
    the prior's space ``x = normalise(z)``, targeting ``p_t(x) p(y | x)^(1 / T)``:

    ``x <- x + e (s_t(x) - grad NLL(x) / T) + sqrt(2 e) xi``, ``s_t(x) = -eps_theta(x, t) / sqrt(1 - ab_t)``
    (:meth:`~.latent_prior.LatentPrior.score`: the noise implied by the network's v-prediction),
    ``e = delta (1 - ab_t) / 2`` (the step of SSDNeRF's corrector held at the small timestep ``t``, where the
    network's score is that of the barely smoothed prior ``p_t ~ p``); NLL is the exact likelihood (the sum over every
    observed ray, estimated from ``rays_per_step`` drawn rays). ``max_drift > 0`` clips each sample's drift
    ``e (s - grad NLL / T)`` to an RMS of ``max_drift * sqrt(2 e)`` (the noise's RMS): a stabiliser for stiff
    likelihoods, not part of ULA (0: plain ULA); ``history`` gets the fraction clipped per step."""
    if not 0 <= int(timestep) < len(prior.alphas_cumprod):
        raise ConfigError(f"timestep {timestep} outside the prior's schedule [0, {len(prior.alphas_cumprod)})")
    sigma2 = float(1 - prior.alphas_cumprod[int(timestep)])
    step = 0.5 * delta * sigma2
    x = prior.normalise(z.detach())
    for i in range(steps):
        subsets = _subsets(observations, rays_per_step, generator)
        x = x.detach().requires_grad_(True)
        with torch.enable_grad():
            zs = prior.denormalise(x)
            nll = sum(observation_loss(renderer, zs[j], observations, subsets, 1, 1.0) for j in range(len(zs)))
            grad = torch.autograd.grad(nll, x)[0]
        with torch.no_grad():
            drift = step * (prior.score(x.detach(), int(timestep)) - grad / temperature)
            clipped = 0.0
            if max_drift > 0:
                rms = drift.flatten(1).square().mean(1).sqrt().clamp_min(1e-20)
                factor = (max_drift * math.sqrt(2 * step) / rms).clamp(max=1.0)
                clipped = float((factor < 1).float().mean())
                drift = drift * factor.view(-1, *([1] * (drift.dim() - 1)))
            noise = torch.randn(x.shape, generator=generator).to(x.device)
            x = x.detach() + drift + math.sqrt(2 * step) * noise
        if history is not None:
            history.append({"step": i, "nll": float(nll.detach()) / len(zs), "clipped": clipped})
        if callback is not None:
            callback(i)
    return prior.denormalise(x.detach())
