"""Named posterior samplers: the guidance step of :mod:`.guidance` inside one DDIM loop, optionally with a Langevin
corrector after each DDIM step or a Langevin fine-tune after the last one.

========================  =========================================================================================
sampler                   what it does
========================  =========================================================================================
``guided-finetune``       (ours) DDIM with the ``step_rule`` given (``nll`` by default: a tempered step whose size ``scale``
                          sets), then ``finetune_steps`` Adam steps per sample on the exact likelihood plus the
                          diffusion loss (SSDNeRF's ``guide_optim``-style fine-tune). The fine-tune is an optimiser:
                          with dense observations it is a per-sample maximum-likelihood fit, so the spread of its
                          samples is not a posterior spread (the predictive noise is what is calibrated).
``guided``                (ours) the guidance without the fine-tune.
``tweedie``               DDIM with the ``tweedie`` step rule: the likelihood step that DPS's approximation
                          ``p(y | x_t) ~ p(y | x0_hat(x_t))`` implies for the posterior score at temperature ``T``
                          (``GuidanceConfig.temperature``, 1: the exact posterior under that approximation).
``tweedie-langevin``      ``tweedie`` plus ``corrector_steps`` Langevin corrector steps after each DDIM step, in
                          SSDNeRF's form (``p_sample_langevin`` of its released ``GaussianDiffusion``:
                          ``x <- x - 0.5 delta sigma eps'(x) + sqrt(delta) sigma z`` at the next timestep, with the
                          guided noise ``eps'``): a Langevin step ``x <- x + e score + sqrt(2 e) z``,
                          ``e = delta sigma^2 / 2``, ``score = prior score - grad NLL / T``.
``tweedie-ula``           (ours) ``tweedie``, then ``finetune_steps`` steps of the unadjusted Langevin algorithm at
                          temperature ``T`` (:func:`langevin_finetune`): the fine-tune as an MCMC step with the
                          target's noise instead of an optimiser (the prior score from the v-prediction's noise,
                          :meth:`~.latent_prior.LatentPrior.score`).
``dps``                   (the default, :data:`DEFAULT_SAMPLER`) DPS (Chung et al. 2023) with its own ancestral
                          update: the prior's DDPM step, then
                          ``x_{t-1} -= zeta d||(y - A(x0_hat)) / sigma|| / dx_t`` (``zeta``: ``dps_scale`` of the
                          settings), no trust region (:func:`dps_sample`).
``annealed-langevin``     (temperature 1) DDIM with the Tweedie-consistent step as predictor, ``corrector_steps``
                          Metropolis-adjusted Langevin (MALA) steps at each level, ``final_steps`` MALA steps on the
                          clean posterior; the step adapted to an acceptance of 0.574, reported
                          (:func:`annealed_langevin_sample`).
``smc``                   (temperature 1) sequential Monte Carlo over the DDPM steps with the DPS twist, a
                          guidance-shifted proposal, importance weights and systematic resampling (twisted diffusion
                          sampler, Wu et al. 2023; :func:`smc_sample`); its effective sample size is reported.
========================  =========================================================================================

``annealed-langevin`` and ``smc`` condition on one fixed subset of the observed rays (:class:`ChainConfig`), so that
their target is one distribution; all three temperature-1 samplers run without the trust region, and are checked
against the closed-form posterior of a linear-Gaussian problem (``tests/test_posterior_linear_gaussian.py``).

The trust region of :class:`~.guidance.GuidanceConfig` (``max_noise_change``) applies to the ``tweedie`` step too
when it is on; then the step is not the Tweedie-consistent one wherever it binds (the guidance history records the
fraction of samples clipped at each step). ``ula_max_drift`` plays the same part in the ULA fine-tune.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable, Dict, List, Literal, Optional

import torch
from diffusers import DDPMScheduler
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
from prob3d_plugins.triplane.observations import NoiseModelName, Observation

SAMPLERS = (
    "guided-finetune",
    "guided",
    "tweedie",
    "tweedie-langevin",
    "tweedie-ula",
    "dps",
    "annealed-langevin",
    "smc",
)
"""Names of the samplers (module docstring)."""
SamplerName = Literal[
    "guided-finetune", "guided", "tweedie", "tweedie-langevin", "tweedie-ula", "dps", "annealed-langevin", "smc"
]
"""Type of a sampler name."""
TEMPERATURE_ONE_SAMPLERS = ("dps", "annealed-langevin", "smc")
"""The samplers written to target ``p(z | y)`` itself (temperature 1, no trust region, no tempered step): DPS with
its own ancestral update (biased by its approximation), the Metropolis-adjusted predictor-corrector and SMC
(asymptotically exact); ``tweedie-ula`` at ``T = 1`` with enough steps too (the linear-Gaussian test)."""
DEFAULT_SAMPLER: SamplerName = "dps"
DEFAULT_TEMPERATURE = 1.0
DEFAULT_NOISE_MODEL: NoiseModelName = "opacity-plugin"
"""The default sampler, temperature and likelihood noise model of ``prob3d-posterior`` and the benchmark: DPS at
temperature 1 under the auto-decoder's opacity-dependent noise held fixed in the gradient. The predictive of a pixel
is the samples plus that noise (no kernel fitted for coverage). Chosen on the 6 validation instances (100-105) of
the family-stratified 112-instance collection at all ten benchmark levels (N = 16, 25 steps, 512 rays), among
``dps`` under the per-channel and the opacity-dependent noise and ``guided-finetune`` under the latter, by the object pixels' coverage error of the predictive 50% / 90% intervals
(``benchmarks/triplane_choose_default_t1.sh``:
``benchmarks/results/triplane_col112s_choose_default_t1_2026-12-25.md``): coverage error 0.263 +- 0.166 (0 is calibrated;
posterior-mean PSNR 18.62 dB, 0.8 s per sample on one CPU thread), ``guided-finetune`` 0.272 +- 0.171 (18.50 dB,
4.3 s; first on instances 103-105, where ``dps`` is second), ``dps`` under the per-channel noise 0.320 +- 0.288
(18.66 dB). The samples' own intervals are narrower than nominal; the predictive is what is calibrated."""
KERNEL_PREDICTIVE_NOISE = 0.2
KERNEL_PREDICTIVE_DOF: Optional[float] = 3.0
KERNEL_PREDICTIVE_STD_GAIN = 1.0
KERNEL_PREDICTIVE_RESIDUAL_SCALE: Optional[float] = 0.7
KERNEL_DEPTH_PREDICTIVE_NOISE: Optional[float] = 0.075
KERNEL_DEPTH_PREDICTIVE_DOF: Optional[float] = None
KERNEL_DEPTH_PREDICTIVE_STD_GAIN = 1.0
"""A predictive kernel fitted for coverage, an option (``--predictive-noise 0.2 --predictive-dof 3
--predictive-std-gain 1 --predictive-residual-scale 0.7 --depth-predictive-noise 0.075
--depth-predictive-std-gain 1``): per pixel and channel a Student t of 3 dof and scale ``sqrt(s^2 + Var_k)``
(``Var_k``: the samples' variance; ``s``: 0.7 times the samples' RMS residual on the observed object rays when RGB is
observed, else 0.2); z-depth a Gaussian of scale ``sqrt(0.075^2 + Var_k)``. It was chosen for ``guided-finetune``
among 1203 candidates on the validation instances
(``benchmarks/results/triplane_col112s_choose_default_3samplers_2026-12-17.md``). It calibrates by the samples'
misfit, not by their spread."""


def sampler_guidance(sampler: str, guidance: GuidanceConfig) -> GuidanceConfig:
    """The guidance settings ``sampler`` runs with: ``tweedie*``, ``annealed-langevin`` and ``smc`` use the ``tweedie``
    step rule (the last two with no trust region), ``dps`` the ``dps`` rule; only ``tweedie-langevin`` and
    ``annealed-langevin`` keep ``corrector_steps``; the other settings are ``guidance``'s."""
    if sampler not in SAMPLERS:
        raise ConfigError(f"unknown sampler {sampler!r}; choose from {', '.join(SAMPLERS)}")
    if sampler == "dps":
        return dataclasses.replace(guidance, step_rule="dps", corrector_steps=0, max_noise_change=0.0)
    if sampler in ("annealed-langevin", "smc"):
        return dataclasses.replace(
            guidance,
            step_rule="tweedie",
            max_noise_change=0.0,
            backtracks=0,
            corrector_steps=guidance.corrector_steps if sampler == "annealed-langevin" else 0,
        )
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


@dataclass
class ChainConfig:
    """Settings of the temperature-1 samplers ``annealed-langevin`` and ``smc`` (their temperature, corrector steps
    and ``delta`` are :class:`~.guidance.GuidanceConfig`'s)."""

    likelihood_rays: Optional[int] = 4096
    """The observed rays they condition on: one fixed random subset of at most this many (None: every observed ray;
    :func:`restrict_observations`). Their target is the exact posterior given these rays."""
    final_steps: int = 60
    """``annealed-langevin``: MALA steps on the clean latents after the last DDIM step (half of them adapt the step)."""
    score_timestep: int = 20
    """``annealed-langevin``: the timestep whose network score stands for the clean prior's in the last steps."""
    metropolis: bool = True
    """``annealed-langevin``: Metropolis-adjust the Langevin steps (MALA); off: unadjusted Langevin (ULA)."""
    target_accept: float = 0.574
    """``annealed-langevin``: the acceptance rate the step size is adapted to (MALA's optimum)."""
    guided_predictor: bool = True
    """``annealed-langevin``: the predictor takes the Tweedie-consistent likelihood step (off: the prior's DDIM
    step; the likelihood acts through the Metropolis-adjusted steps alone)."""
    proposal_scale: float = 0.5
    """``smc``: scale of the guidance shift in the proposal (0: the prior's step alone, a bootstrap filter; 1:
    classifier guidance's shift). The weights correct any value; on the linear-Gaussian test 1 collapses the weights
    on some seeds (the twist ``p(y | x0_hat)`` ignores x0's spread given x_t, so the full shift overshoots), 0.5 does
    not."""
    ess_threshold: float = 0.5
    """``smc``: resample when the effective sample size falls below this fraction of the particles."""


def sample_posterior(
    prior: LatentPrior,
    renderer: LatentRenderer,
    observations: List[Observation],
    n: int,
    steps: int,
    config: GuidanceConfig,
    generator: torch.Generator,
    callback: Optional[Callable[[int], None]] = None,
    sampler: str = "guided",
    chain: Optional[ChainConfig] = None,
) -> tuple[Tensor, list]:
    """``n`` posterior latents ``[n, C, r, r]`` from the noise of :func:`~.guidance.initial_noise` by ``sampler``'s
    loop (``callback(i)`` after each diffusion step): :func:`dps_sample` (``dps``), :func:`annealed_langevin_sample`,
    :func:`smc_sample` (with ``chain``, default :class:`ChainConfig`) or :func:`ddim_sample` (the others; their
    fine-tunes follow in :func:`~.posterior_run.run_posterior`); ``config`` is :func:`sampler_guidance`'s. Returns
    (latents, per-step history)."""
    seed, noise = initial_noise(prior, n, generator)
    chain = chain or ChainConfig()
    ray_gen, step_gen = torch.Generator().manual_seed(seed), torch.Generator().manual_seed(seed + 1)
    history: List[Dict[str, float]] = []
    if sampler == "dps":
        guidance = PosteriorGuidance(renderer, observations, config, ray_gen)
        return dps_sample(prior, noise, steps, guidance, step_gen, callback), guidance.history
    if sampler in ("annealed-langevin", "smc"):
        fixed = restrict_observations(observations, chain.likelihood_rays, ray_gen)
        if sampler == "smc":
            z = smc_sample(
                prior, renderer, fixed, noise, steps, step_gen, config.temperature, chain.proposal_scale,
                chain.ess_threshold, history, callback,
            )  # fmt: skip
        else:
            z = annealed_langevin_sample(
                prior, renderer, fixed, noise, steps, step_gen, config.temperature, config.corrector_steps,
                chain.final_steps, chain.score_timestep, config.corrector_delta, chain.metropolis,
                chain.target_accept, history, callback, chain.guided_predictor,
            )  # fmt: skip
        return z, history
    guidance = PosteriorGuidance(renderer, observations, config, ray_gen)
    return ddim_sample(prior, noise, steps, guidance, step_gen, callback), guidance.history


def chain_diagnostics(sampler: str, history: List[Dict[str, float]], n: int, latents: Tensor) -> Dict[str, float]:
    """The diagnostics a run reports for ``sampler``: ``annealed-langevin``: the MALA acceptance and step of the
    last level's kept steps (``langevin_acceptance``, ``langevin_step_size``) and the corrector's mean acceptance on
    the way (``corrector_acceptance``); ``smc``: the smallest ESS over the steps as a fraction of ``n``
    (``smc_min_ess``), how often it resampled (``smc_resamples``), the last ESS before the final resampling
    (``smc_final_ess``) and the fraction of distinct latents among the ``latents`` returned (``smc_distinct``)."""
    out: Dict[str, float] = {}
    if sampler == "annealed-langevin" and history:
        final = [h for h in history if h.get("t") == -1]
        kept = final[len(final) // 2 :] or final
        if kept:
            out["langevin_acceptance"] = float(sum(h["acceptance"] for h in kept) / len(kept))
            out["langevin_step_size"] = float(kept[-1]["step_size"])
        corrector = [h["acceptance"] for h in history if h.get("t", -1) >= 0]
        if corrector:
            out["corrector_acceptance"] = float(sum(corrector) / len(corrector))
    if sampler == "smc" and history:
        out["smc_min_ess"] = float(min(h["ess"] for h in history))
        out["smc_resamples"] = float(sum(h["resampled"] for h in history[:-1]))
        out["smc_final_ess"] = float(history[-1]["ess"])
        out["smc_distinct"] = float(len(torch.unique(latents.flatten(1), dim=0)) / n)
    return out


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


# ---- samplers that target p(z | y) at temperature 1 (issue 32) ------------------------------------------------------


def restrict_observations(
    observations: List[Observation], max_rays: Optional[int], generator: torch.Generator
) -> List[Observation]:
    """The observations on one fixed random subset of at most ``max_rays`` rays in all (shares proportional to each
    observation's rays; None or fewer rays: all of them). The temperature-1 samplers condition on these rays alone,
    so that their target, ``p(z | the chosen rays)``, stays one fixed distribution (a ray subset drawn anew at each
    step would change it from step to step, and the Metropolis test and the SMC weights compare one target)."""
    total = sum(o.num_rays for o in observations)
    if max_rays is None or total <= max_rays:
        return observations
    out = []
    for obs, idx in zip(observations, _subsets(observations, max_rays, generator), strict=True):
        idx = idx.to(obs.target.device)
        out.append(dataclasses.replace(obs, rays=obs.rays[idx], target=obs.target[idx]))
    return out


def exact_nlls(renderer: LatentRenderer, z: Tensor, observations: List[Observation]) -> Tensor:
    """``[N]`` the exact negative log-likelihood ``sum_k sum_i ||y_ki - A_ki(z_n)||^2 / (2 sigma_k^2)`` of each latent
    ``z [N, C, r, r]`` over every ray of ``observations`` (no weights, no subsets: the likelihood of the model)."""
    return torch.stack([observation_loss(renderer, zi, observations, None, reference_rays=1, power=1.0) for zi in z])


def denoised_likelihood(
    prior: LatentPrior,
    renderer: LatentRenderer,
    observations: List[Observation],
    x: Tensor,
    t: int,
    temperature: float = 1.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """At noise level ``t``: (network output at ``x``, ``log p~_t(y | x) = -NLL(x0_hat(x)) / T`` ``[N]``, its gradient
    in ``x`` through the network). ``p~_t`` is DPS's approximation ``p(y | x_t) ~ p(y | x0_hat(x_t))``; at the last
    level it is the likelihood itself."""
    x = x.detach().requires_grad_(True)
    with torch.enable_grad():
        out = prior(x, t)
        loglik = -exact_nlls(renderer, prior.denormalise(prior.predict_x0(x, t, out)), observations) / temperature
        grad = torch.autograd.grad(loglik.sum(), x)[0]
    return out.detach(), loglik.detach(), grad.detach()


def clean_likelihood(
    prior: LatentPrior, renderer: LatentRenderer, observations: List[Observation], x: Tensor, temperature: float = 1.0
) -> tuple[Tensor, Tensor]:
    """``log p(y | z(x)) / T`` ``[N]`` of clean latents in the prior's space and its gradient in ``x``."""
    x = x.detach().requires_grad_(True)
    with torch.enable_grad():
        loglik = -exact_nlls(renderer, prior.denormalise(x), observations) / temperature
        grad = torch.autograd.grad(loglik.sum(), x)[0]
    return loglik.detach(), grad.detach()


def _sum(v: Tensor) -> Tensor:
    return v.flatten(1).sum(1)


Terms = Callable[[Tensor], tuple[Tensor, Tensor, Tensor]]
"""``terms(x) -> (prior score [N, ...], log-likelihood [N], its gradient [N, ...])`` of a Langevin target."""


def mala_steps(
    x: Tensor,
    terms: Terms,
    steps: int,
    step_size: float,
    generator: torch.Generator,
    metropolis: bool = True,
    adapt: int = 0,
    target_accept: float = 0.574,
    history: Optional[List[Dict[str, float]]] = None,
    label: Optional[Dict[str, float]] = None,
) -> tuple[Tensor, float]:
    """``steps`` Langevin steps ``x' = x + e g(x) + sqrt(2 e) xi`` (``g``: prior score + likelihood gradient) on the
    target ``p(x) p(y | x)``; with ``metropolis`` each proposal is accepted with MALA's probability
    ``min(1, pi(x') q(x | x') / (pi(x) q(x' | x)))`` (Roberts & Tweedie 1996), where the prior's log-density ratio is
    the trapezoid line integral of its score, ``0.5 (s(x) + s(x')) . (x' - x)`` (exact when the score is linear, as
    for a Gaussian; the network gives a score, not a density) and the likelihood's is exact. The first ``adapt``
    steps tune ``e`` towards the acceptance ``target_accept`` (0.574, MALA's optimum: ``log e += acc - target``), the
    others keep it (so they leave the target invariant). ``history`` gets per step the acceptance (the fraction of
    chains that moved), ``e`` and the mean negative log-likelihood, with ``label``'s keys. Returns (x, last e)."""
    score, loglik, grad = terms(x)
    for i in range(steps):
        drift = score + grad
        noise = torch.randn(x.shape, generator=generator).to(x.device)
        proposal = x + step_size * drift + math.sqrt(2.0 * step_size) * noise
        p_score, p_loglik, p_grad = terms(proposal)
        if metropolis:
            p_drift = p_score + p_grad
            log_prior = _sum(0.5 * (score + p_score) * (proposal - x))
            forward = _sum((proposal - x - step_size * drift).square()) / (4 * step_size)
            backward = _sum((x - proposal - step_size * p_drift).square()) / (4 * step_size)
            log_alpha = log_prior + p_loglik - loglik + forward - backward
            u = torch.rand(len(x), generator=generator).to(x.device)
            accept = torch.log(u) < log_alpha
        else:
            accept = torch.ones(len(x), dtype=torch.bool, device=x.device)
        mask = accept.view(-1, *([1] * (x.dim() - 1)))
        x = torch.where(mask, proposal, x)
        score, grad = torch.where(mask, p_score, score), torch.where(mask, p_grad, grad)
        loglik = torch.where(accept, p_loglik, loglik)
        rate = float(accept.float().mean())
        if history is not None:
            history.append({**(label or {}), "acceptance": rate, "step_size": step_size, "nll": -float(loglik.mean())})
        if metropolis and i < adapt:
            step_size *= math.exp(rate - target_accept)
    return x, step_size


def annealed_langevin_sample(
    prior: LatentPrior,
    renderer: LatentRenderer,
    observations: List[Observation],
    noise: Tensor,
    steps: int,
    generator: torch.Generator,
    temperature: float = 1.0,
    corrector_steps: int = 2,
    final_steps: int = 60,
    score_timestep: int = 20,
    delta: float = 0.1,
    metropolis: bool = True,
    target_accept: float = 0.574,
    history: Optional[List[Dict[str, float]]] = None,
    callback: Optional[Callable[[int], None]] = None,
    guided_predictor: bool = True,
) -> Tensor:
    """Predictor-corrector sampling of ``p(x) p(y | x)^(1 / T)`` (ours, after Song et al. 2021's predictor-corrector
    and annealed Langevin dynamics), with no trust region and no tempering:

    - predictor: DDIM (eta 0) with the Tweedie-consistent likelihood step (the ``tweedie`` step rule, DPS's
      approximation ``p(y | x_t) ~ p(y | x0_hat(x_t))``), or with the prior alone (``guided_predictor`` off: the
      likelihood then acts only through the Metropolis-adjusted steps, which reject what a stiff likelihood's
      unclipped step would throw away);
    - corrector: ``corrector_steps`` MALA steps (:func:`mala_steps`) at each next level on ``p_t(x) p~_t(y | x)``,
      the step ``e = f delta (1 - ab_t) / 2`` with one factor ``f`` adapted towards ``target_accept`` over all levels;
    - the last level: ``final_steps`` MALA steps on the clean latents, the target ``p(x) p(y | x)^(1 / T)`` itself
      (exact likelihood; prior score: the network's at the small timestep ``score_timestep``, where ``p_t ~ p``);
      the first half adapts ``e``, the second keeps it.

    The intermediate levels only bring the chains near the posterior; the last level's Metropolis-adjusted chain is
    what makes the samples the posterior's (up to the score's error). ``history`` gets the acceptance and step of
    every corrector step (``t``: the level; ``t = -1``: the last). Returns the latents (denormalised)."""
    sched = prior.ddim(steps)
    timesteps = [int(t) for t in sched.timesteps]
    x = noise.to(prior.alphas_cumprod.device)
    factor = 1.0
    for i, t in enumerate(timesteps):
        if guided_predictor:
            out, _, grad = denoised_likelihood(prior, renderer, observations, x, t, temperature)
        else:
            with torch.no_grad():
                out = prior(x, t)
            grad = torch.zeros_like(x)
        ab = prior.alphas_cumprod[t]
        # guided noise eps' = eps - sqrt(1 - ab) grad log p~(y | x_t): the posterior score's noise
        eps = prior.predict_eps(x, t, out) - (1 - ab).sqrt() * grad
        x0 = (x - (1 - ab).sqrt() * eps) / ab.sqrt()
        x = sched.step(prior.output_for_x0(x, t, x0), t, x, eta=0.0).prev_sample.detach()
        if corrector_steps and i + 1 < len(timesteps):
            level = timesteps[i + 1]

            def terms(v: Tensor, level: int = level) -> tuple[Tensor, Tensor, Tensor]:
                out, loglik, grad = denoised_likelihood(prior, renderer, observations, v, level, temperature)
                return prior.score(v, level, out), loglik, grad

            base = 0.5 * delta * float(1 - prior.alphas_cumprod[level])
            x, step = mala_steps(
                x, terms, corrector_steps, factor * base, generator, metropolis, corrector_steps, target_accept,
                history, {"t": level},
            )  # fmt: skip
            factor = step / base
        if callback is not None:
            callback(i)

    def clean_terms(v: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        with torch.no_grad():
            score = prior.score(v, score_timestep)
        return (score, *clean_likelihood(prior, renderer, observations, v, temperature))

    base = 0.5 * delta * float(1 - prior.alphas_cumprod[score_timestep])
    x, _ = mala_steps(
        x, clean_terms, final_steps, factor * base, generator, metropolis, final_steps // 2, target_accept, history,
        {"t": -1},
    )  # fmt: skip
    return prior.denormalise(x)


def ancestral_moments(
    prior: LatentPrior, sched: DDPMScheduler, x: Tensor, t: int, output: Tensor
) -> tuple[Tensor, float]:
    """Mean and variance of DDPM's ancestral step ``p(x_prev | x_t)`` on ``sched``'s timesteps (diffusers'
    ``DDPMScheduler.step``, ``fixed_small`` variance): ``mean = sqrt(ab_prev) beta / (1 - ab) x0_hat + sqrt(alpha)
    (1 - ab_prev) / (1 - ab) x_t``, ``var = (1 - ab_prev) / (1 - ab) beta`` with ``alpha = ab / ab_prev``,
    ``beta = 1 - alpha`` (Ho et al. 2020 eqs. 6-7 for the step from ``t`` to the previous timestep; variance 0 at the
    last step)."""
    prev = int(sched.previous_timestep(t))
    ab = prior.alphas_cumprod[t]
    ab_prev = prior.alphas_cumprod[prev] if prev >= 0 else torch.ones_like(ab)
    alpha = ab / ab_prev
    beta = 1 - alpha
    x0 = prior.predict_x0(x, t, output)
    mean = (ab_prev.sqrt() * beta / (1 - ab)) * x0 + (alpha.sqrt() * (1 - ab_prev) / (1 - ab)) * x
    var = float((1 - ab_prev) / (1 - ab) * beta) if t > 0 else 0.0
    return mean, var


def ddpm(prior: LatentPrior, steps: int) -> DDPMScheduler:
    """The prior's own DDPM scheduler (ancestral sampling) with ``steps`` timesteps."""
    sched = DDPMScheduler.from_config(prior.scheduler.config)
    sched.set_timesteps(steps)
    return sched


def systematic_resample(weights: Tensor, generator: torch.Generator) -> Tensor:
    """Indices ``[N]`` drawn by systematic resampling from normalised ``weights [N]`` (one uniform draw)."""
    n = len(weights)
    positions = (torch.arange(n, dtype=torch.float64) + float(torch.rand((), generator=generator))) / n
    cumulative = torch.cumsum(weights.double().cpu(), 0)
    cumulative[-1] = 1.0
    return torch.searchsorted(cumulative, positions).clamp(max=n - 1).to(weights.device)


def effective_sample_size(log_weights: Tensor) -> float:
    """``(sum w)^2 / sum w^2`` of unnormalised log-weights."""
    return float(torch.exp(2 * torch.logsumexp(log_weights, 0) - torch.logsumexp(2 * log_weights, 0)))


def smc_sample(
    prior: LatentPrior,
    renderer: LatentRenderer,
    observations: List[Observation],
    noise: Tensor,
    steps: int,
    generator: torch.Generator,
    temperature: float = 1.0,
    proposal_scale: float = 1.0,
    ess_threshold: float = 0.5,
    history: Optional[List[Dict[str, float]]] = None,
    callback: Optional[Callable[[int], None]] = None,
) -> Tensor:
    """Sequential Monte Carlo over the diffusion steps with the twisting ``p~_t(y | x_t) = p(y | x0_hat(x_t))^(1 / T)``
    (the twisted diffusion sampler of Wu et al. 2023 with DPS's approximation as the twist):

    - proposal: the prior's ancestral step (:func:`ancestral_moments`) shifted by the guidance,
      ``x_prev ~ N(mean + s var grad log p~_t(y | x_t), var)`` (``s``: ``proposal_scale``; 1: classifier guidance's
      shift, Dhariwal & Nichol 2021);
    - weights: ``w *= p(x_prev | x_t) p~_prev(y | x_prev) / (q(x_prev | x_t) p~_t(y | x_t))``; at the last step
      the twist is the exact likelihood of the clean latent, so the weighted particles target
      ``p(x_0) p(y | x_0)^(1 / T)`` under the sampler's own prior chain whatever the proposal;
    - systematic resampling whenever the effective sample size falls below ``ess_threshold`` N, and once at the end
      (the N latents returned are equally weighted; some may repeat).

    ``history`` gets the ESS (before resampling) and whether it resampled, per step. Returns the latents."""
    sched = ddpm(prior, steps)
    timesteps = [int(t) for t in sched.timesteps]
    x = noise.to(prior.alphas_cumprod.device)
    n = len(x)
    log_w = torch.zeros(n, device=x.device)
    out, loglik, grad = denoised_likelihood(prior, renderer, observations, x, timesteps[0], temperature)
    for i, t in enumerate(timesteps):
        mean, var = ancestral_moments(prior, sched, x, t, out)
        last = i + 1 == len(timesteps)
        if var > 0:
            shifted = mean + proposal_scale * var * grad
            x_new = shifted + math.sqrt(var) * torch.randn(x.shape, generator=generator).to(x.device)
            log_ratio = (_sum((x_new - shifted).square()) - _sum((x_new - mean).square())) / (2 * var)
        else:  # the last step is deterministic (x_0 = x0_hat), and so is its proposal
            x_new, log_ratio = mean, torch.zeros_like(log_w)
        if last:
            new_loglik, new_grad, new_out = (
                clean_likelihood(prior, renderer, observations, x_new, temperature)[0],
                None,
                None,
            )
        else:
            new_out, new_loglik, new_grad = denoised_likelihood(
                prior, renderer, observations, x_new, timesteps[i + 1], temperature
            )
        log_w = log_w + log_ratio + new_loglik - loglik
        ess = effective_sample_size(log_w)
        resample = last or ess < ess_threshold * n
        if resample:
            idx = systematic_resample(torch.softmax(log_w, 0), generator)
            x_new, new_loglik = x_new[idx], new_loglik[idx]
            if not last:
                new_out, new_grad = new_out[idx], new_grad[idx]
            log_w = torch.zeros_like(log_w)
        if history is not None:
            history.append({"t": t, "ess": ess / n, "resampled": float(resample), "nll": -float(new_loglik.mean())})
        x, out, loglik, grad = x_new.detach(), new_out, new_loglik, new_grad
        if callback is not None:
            callback(i)
    return prior.denormalise(x)


def dps_sample(
    prior: LatentPrior,
    noise: Tensor,
    steps: int,
    guidance: PosteriorGuidance,
    generator: torch.Generator,
    callback: Optional[Callable[[int], None]] = None,
) -> Tensor:
    """DPS (Chung et al. 2023, Alg. 1): the prior's ancestral DDPM step (diffusers' ``DDPMScheduler``, the prior's
    own, on ``steps`` timesteps) and then ``x_prev -= zeta d||(y - A(x0_hat(x_t))) / sigma|| / dx_t`` (the ``dps``
    step rule of ``guidance``, non-squared norm). DPS targets the posterior only as far as its approximation
    ``p(y | x_t) ~ p(y | x0_hat(x_t))`` and its step size allow: it is biased by construction (its test checks that
    ``zeta = 0`` gives the prior and that the samples move towards the data). Returns the latents (denormalised)."""
    if guidance.config.step_rule != "dps":
        raise ConfigError("dps_sample needs the dps step rule")
    sched = ddpm(prior, steps)
    x = noise.to(prior.alphas_cumprod.device)
    for i, t in enumerate(sched.timesteps):
        out = guidance(prior, x, int(t), i)
        x = sched.step(out, int(t), x, generator=generator).prev_sample
        if guidance.pending is not None:
            x, guidance.pending = (x + guidance.pending).detach(), None
        if callback is not None:
            callback(i)
    return prior.denormalise(x)
