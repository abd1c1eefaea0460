"""One posterior-sampling experiment on a held-out instance: samples, their renders and scores, and the baselines.

Baselines (same observations, same query cameras):

- ``max-likelihood`` (``map`` is accepted as an alias; results are filed under ``max-likelihood``): maximum
  likelihood over Z with no prior term (Adam on ``tanh``-bounded Z from 0, :func:`finetune_latent` without prior
  term): what auto-decoding alone gives. It is not a MAP estimate;
- ``nerf``: a single-scene NeRF of ours fitted to the observation alone: free triplanes of D1's output size plus a
  freshly initialised D2 MLP, same renderer and likelihood, no shared decoder and no prior (cheaper than training
  ``kplanes-small`` through ns-train per experiment, and it accepts every observation kind, sparse pixels and depth
  included);
- ``prior``: unconditional samples of the prior (guidance scale 0, same noise as the posterior samples).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Literal, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from prob3d_plugins.common import uncertainty_metrics as U
from prob3d_plugins.common.device import DeviceError, resolve_device  # noqa: F401  (DeviceError: re-exported)
from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.common.files import save_png
from prob3d_plugins.common.progress import progress_bar
from prob3d_plugins.triplane.autodecoder import AutoDecoder, load_autodecoder
from prob3d_plugins.triplane.dataparser import InstanceViews, load_instance_views, resolve_scene
from prob3d_plugins.triplane.decoder_noise import DecoderNoise, decoder_noise
from prob3d_plugins.triplane.field import TriplaneDecoder
from prob3d_plugins.triplane.guidance import (
    GuidanceConfig,
    finetune_latent,
    initial_noise,
    observation_loss,
    render_views,
)
from prob3d_plugins.triplane.latent_prior import LatentPrior
from prob3d_plugins.triplane.model import LatentRenderer
from prob3d_plugins.triplane.observations import (
    NOISE_MODELS,
    NoiseModelName,
    Observation,
    ObservationSpec,
    build_observation,
    observed_fraction,
)
from prob3d_plugins.triplane.samplers import (
    DEFAULT_NOISE_MODEL,
    DEFAULT_SAMPLER,
    DEFAULT_TEMPERATURE,
    KERNEL_PREDICTIVE_NOISE,
    SAMPLERS,
    ChainConfig,
    SamplerName,
    chain_diagnostics,
    finetune_kind,
    langevin_finetune,
    sample_posterior,
    sampler_guidance,
)

BASELINES = ("max-likelihood", "nerf", "prior")
"""Baseline names (module docstring)."""
BASELINE_ALIASES = {"map": "max-likelihood"}
"""Older names still accepted."""


def canonical_baseline(name: str) -> str:
    """The baseline's name in results (``map`` -> ``max-likelihood``); ValueError if unknown."""
    name = BASELINE_ALIASES.get(name, name)
    if name not in BASELINES:
        raise ConfigError(f"unknown baseline {name!r}; choose from {', '.join(BASELINES)} (or map)")
    return name


@dataclass(kw_only=True)
class PosteriorSettings:
    """The sampling and scoring options of one experiment, declared once. ``prob3d-posterior``
    (:class:`prob3d_plugins.scripts.posterior.Posterior`) nests them under ``posterior`` with unprefixed flags (its
    ``--help`` lists them in their own group); the benchmark (:class:`prob3d_plugins.triplane.benchmarking.Benchmark`)
    extends the class, so that its runs are built with flat keywords (the fields are keyword-only, so that a
    subclass's own required fields stay positional; it declares none of these again), and :meth:`of` takes the
    settings back out of it. The defaults are the setting the benchmark runs (N = 16, 25 steps, 512 rays per guidance
    step). The guidance options make :attr:`guidance`, the temperature-1 samplers' :attr:`chain`."""

    num_samples: int = 16
    """Posterior samples N."""
    steps: int = 25
    """Diffusion steps (DDIM, or DDPM for ``dps`` and ``smc``)."""
    guidance_scale: float = 10.0
    """Guidance step scale (step size = scale * sqrt(1 - alpha_bar_t)); 0 gives unconditional samples
    (:attr:`GuidanceConfig.scale`)."""
    rays_per_step: int = 512
    """Observed rays rendered per guidance step (drawn anew at each step; the temperature-1 samplers
    ``annealed-langevin`` and ``smc`` use ``likelihood_rays`` instead)."""
    grad_through_unet: bool = True
    """Differentiate the likelihood with respect to x_t through the U-Net (SSDNeRF) instead of x0 only."""
    likelihood_power: float = 1.0
    """Guidance: an observation of M rays weighs (M / 4096) ** p (0: every observation alike; 1: exact)."""
    step_rule: Literal["nll", "residual-norm", "dps"] = "nll"
    """Guidance step of the ``guided*`` samplers: ``nll`` (ours: the weighted NLL's gradient, step set by
    ``guidance_scale``), ``residual-norm`` (ours: the same step on the whitened residual norm) or ``dps`` (DPS's own
    update on x_{t-1}, zeta = ``guidance_scale``). The ``tweedie*`` samplers always use the Tweedie-consistent step
    (:attr:`GuidanceConfig.step_rule`)."""
    backtracks: int = 0
    """Backtracking line search: halve each guidance step up to this many times until it lowers the fit (0: off)."""
    max_noise_change: float = 0.5
    """Trust region: clip each guidance step so the implied DDIM noise changes by at most this RMS (0: off)."""
    sampler: SamplerName = DEFAULT_SAMPLER
    """Sampler (:mod:`prob3d_plugins.triplane.samplers`). Three target the posterior at temperature 1 with no trust
    region: ``dps`` (DPS with its ancestral update; the default,
    :data:`~prob3d_plugins.triplane.samplers.DEFAULT_SAMPLER`), ``annealed-langevin`` (predictor-corrector with MALA
    steps) and ``smc`` (sequential Monte Carlo with the DPS twist). The others: ``guided-finetune`` (ours: guidance
    then an Adam fine-tune of each sample), ``guided`` (the guidance step alone), ``tweedie`` (the
    Tweedie-consistent step at ``temperature``), ``tweedie-langevin`` (plus SSDNeRF's Langevin corrector) and
    ``tweedie-ula`` (plus a Langevin fine-tune)."""
    temperature: float = DEFAULT_TEMPERATURE
    """Likelihood temperature T of the ``tweedie*``, ``annealed-langevin`` and ``smc`` samplers: target
    p(Z) p(y | Z)^(1/T) (1: the posterior)."""
    corrector_steps: int = 2
    """``tweedie-langevin`` and ``annealed-langevin``: Langevin corrector steps after each DDIM step."""
    corrector_delta: float = 0.1
    """``tweedie-langevin`` and ``annealed-langevin``: the corrector's delta (step delta (1 - alpha_bar) / 2;
    SSDNeRF's langevin_delta; ``annealed-langevin`` adapts a factor on it)."""
    finetune_steps: int = 40
    """Fine-tune steps after sampling for the samplers that have one (``guided-finetune``: Adam steps per sample on
    the exact likelihood plus the diffusion loss; ``tweedie-ula``: Langevin steps; 0: none)."""
    finetune_lr: float = 1e-2
    """Learning rate of the latent fine-tune (cosine-decayed to 0)."""
    finetune_likelihood_power: float = 1.0
    """Exponent of the fine-tune's likelihood weight ``(M / 4096) ** p``: 1 is the exact product likelihood, so the
    more is observed, the more the samples are pulled to agree with it."""
    ula_delta: float = 0.1
    """``tweedie-ula``: ``delta`` of the Langevin step ``e = delta (1 - ab_t) / 2`` (:func:`langevin_finetune`)."""
    ula_timestep: int = 20
    """``tweedie-ula``: the diffusion timestep whose network score stands for the prior's."""
    ula_max_drift: float = 1.0
    """``tweedie-ula``: clip each drift to this many times the noise's RMS (0: plain ULA)."""
    dps_scale: float = 1.0
    """``dps``: DPS's ``zeta``, the step on the whitened residual norm (Chung et al. use 0.3-1)."""
    likelihood_rays: Optional[int] = 4096
    """``annealed-langevin`` and ``smc``: condition on one fixed random subset of at most this many observed rays (the
    target is the exact posterior given them; None: every observed ray) (:attr:`ChainConfig.likelihood_rays`)."""
    final_steps: int = 60
    """``annealed-langevin``: Metropolis-adjusted Langevin steps on the clean latents after the last DDIM step."""
    score_timestep: int = 20
    """``annealed-langevin``: the timestep whose network score stands for the clean prior's in those steps."""
    metropolis: bool = True
    """``annealed-langevin``: Metropolis-adjust its Langevin steps (MALA; ``--no-metropolis``: unadjusted)."""
    target_accept: float = 0.574
    """``annealed-langevin``: the acceptance rate its step size adapts to."""
    guided_predictor: bool = True
    """``annealed-langevin``: its DDIM predictor takes the Tweedie-consistent likelihood step
    (``--no-guided-predictor``: the prior's step; the likelihood acts through the Metropolis-adjusted steps alone)."""
    smc_proposal_scale: float = 0.5
    """``smc``: scale of the guidance shift in its proposal (0: the prior's step alone; the weights correct any)."""
    ess_threshold: float = 0.5
    """``smc``: resample when the effective sample size falls below this fraction of the particles."""
    baselines: Tuple[str, ...] = ("max-likelihood", "nerf", "prior")
    """Baselines to run (any of max-likelihood, nerf, prior; ``map`` is an alias of ``max-likelihood``; none:
    ``--baselines`` alone)."""
    map_steps: int = 200
    """Adam steps of the maximum-likelihood baseline."""
    nerf_steps: int = 200
    """Adam steps of the single-scene NeRF baseline."""
    device: Optional[str] = None
    """Torch device of the sampling and the baselines (None: CUDA when available, else the CPU)."""
    seed: int = 0
    """Seed of the observation's random choices, the noise and the baselines."""
    decoder_noise: bool = True
    """Use the auto-decoder's own noise (:mod:`~prob3d_plugins.triplane.decoder_noise`: the per-channel RMS of its
    residuals on its training instances, saved as ``decoder_noise.json`` beside the run's config) as the likelihood
    std of every observation spec that gives no ``sigma=`` and as the predictive noise (``--no-decoder-noise``: the
    specs' fixed defaults, 0.05 RGB and 0.02 depth)."""
    noise_model: NoiseModelName = DEFAULT_NOISE_MODEL
    """Which of the auto-decoder's RGB noises (with ``decoder_noise``) is the likelihood's and the predictive's:
    ``channel``, one std per channel for every pixel; ``opacity``, a variance per pixel that grows with the opacity
    the latent renders there, ``(1 - a) v0 + a v1`` (:mod:`~prob3d_plugins.triplane.decoder_noise`), in the
    likelihood of every RGB observation that gives no ``sigma=`` and, per sample and pixel, in the predictive
    (when ``predictive_noise`` and ``predictive_residual_scale`` are None); ``opacity-plugin``, the same variance held
    fixed in the likelihood's gradient (the default,
    :data:`~prob3d_plugins.triplane.samplers.DEFAULT_NOISE_MODEL`;
    :data:`~prob3d_plugins.triplane.observations.NOISE_MODELS`). Not used with ``--no-decoder-noise``."""
    progress: bool = True
    """Show progress bars over the DDIM steps, the fine-tunes and the baselines (``--no-progress`` for logs)."""
    predictive_noise: Optional[float] = None
    """Std of the RGB noise of the predictive distribution ``p(y | obs) = int N(y; render(z), s^2) p(z | obs) dz``
    whose intervals the ``pred_*`` scores use (the samples convolved with this noise). None (default): the
    likelihood's own noise, the auto-decoder's (RMS over the channels; without ``decoder_noise``, the RGB
    observations' ``sigma``, 0.05 when only depth is observed)."""
    predictive_dof: Optional[float] = None
    """Degrees of freedom of the predictive RGB noise: None (default) for the likelihood's Gaussian, a number for
    Student's t of scale ``predictive_noise`` (a kernel fitted for coverage, as
    :data:`~prob3d_plugins.triplane.samplers.KERNEL_PREDICTIVE_DOF`)."""
    depth_predictive_noise: Optional[float] = None
    """The same for z-depth (``depth_pred_*``). None (default): the auto-decoder's depth noise (without
    ``decoder_noise``, the depth observations' ``sigma``, 0.02 when none)."""
    depth_predictive_dof: Optional[float] = None
    """Degrees of freedom of the predictive depth noise (None: Gaussian)."""
    predictive_std_gain: float = 0.0
    """Growth of the predictive RGB noise with the samples' spread: each pixel and channel's scale is
    ``sqrt(predictive_noise^2 + gain^2 Var_k(sample_k))`` (0, the default: the likelihood's noise alone, the
    samples carry their own spread)."""
    depth_predictive_std_gain: float = 0.0
    """The same for the depth noise."""
    predictive_residual_scale: Optional[float] = None
    """Instance-adaptive RGB noise: when RGB is observed, the scale is this times the samples' RMS residual on the
    observed object rays beyond the observations' noise (``observed_rgb_object_excess``, :func:`observed_residuals`)
    instead of ``predictive_noise`` (which stays the scale when only depth is observed). None (default): off. The
    kernel fitted for coverage on validation instances is ``--predictive-noise 0.2 --predictive-dof 3
    --predictive-std-gain 1 --predictive-residual-scale 0.7`` (:data:`~prob3d_plugins.triplane.samplers.KERNEL_PREDICTIVE_NOISE`)."""
    residual_rays: int = 4096
    """Observed rays per observation (a seeded random subset) that :func:`observed_residuals` renders for every
    sample."""
    predictive_noise_grid: Tuple[float, ...] = ()
    """More RGB noise levels to score the object's predictive intervals at (``fg_pred_coverage50_s<level>``,
    ``fg_pred_coverage90_s<level>``): the grid ``choose-default`` calibrates the noise on."""
    predictive_dof_grid: Tuple[float, ...] = ()
    """Student-t degrees of freedom scored at every level of both noise grids besides the Gaussian
    (``..._s<level>_t<dof>``, :func:`grid_suffix`)."""
    predictive_gain_grid: Tuple[float, ...] = ()
    """Spread gains scored at every level and kernel of both noise grids besides 0 (``..._g<gain>``)."""
    depth_noise_grid: Tuple[float, ...] = ()
    """Depth noise levels to score the object's predictive depth intervals at (``depth_pred_coverage50_s<level>``)."""
    predictive_residual_grid: Tuple[float, ...] = ()
    """Residual factors ``a`` scored like the noise grid (``fg_pred_coverage50_r<a>...``, the RGB scale ``a`` times
    the observed residual; rows without RGB observations score ``predictive_noise``, or
    :data:`~prob3d_plugins.triplane.samplers.KERNEL_PREDICTIVE_NOISE` when that is None)."""
    std_vmax: float = 0.25
    """Top of the std maps' colour scale (``std_<view>.png``): one fixed scale, so that maps of different runs and
    observation levels compare by eye."""

    @classmethod
    def of(cls, options: PosteriorSettings) -> PosteriorSettings:
        """The settings alone of ``options`` (a :class:`PosteriorSettings` or one that extends it)."""
        return cls(**{f.name: getattr(options, f.name) for f in dataclasses.fields(cls)})

    @property
    def guidance(self) -> GuidanceConfig:
        """The guidance step these options make (a new :class:`GuidanceConfig`; set the fields here, not on it)."""
        return GuidanceConfig(
            self.dps_scale if self.sampler == "dps" else self.guidance_scale,
            self.rays_per_step,
            self.grad_through_unet,
            likelihood_power=self.likelihood_power,
            step_rule=self.step_rule,
            backtracks=self.backtracks,
            max_noise_change=self.max_noise_change,
            temperature=self.temperature,
            corrector_steps=self.corrector_steps,
            corrector_delta=self.corrector_delta,
        )

    @property
    def chain(self) -> ChainConfig:
        """The settings of the temperature-1 samplers these options make (a new :class:`ChainConfig`)."""
        return ChainConfig(
            likelihood_rays=self.likelihood_rays,
            final_steps=self.final_steps,
            score_timestep=self.score_timestep,
            metropolis=self.metropolis,
            target_accept=self.target_accept,
            guided_predictor=self.guided_predictor,
            proposal_scale=self.smc_proposal_scale,
            ess_threshold=self.ess_threshold,
        )

    def check(self) -> None:
        """Range checks of the options, each a one-line :class:`ConfigError` naming the flag."""
        if self.num_samples < 1 or self.steps < 1 or self.rays_per_step < 1:
            raise ConfigError("--num-samples, --steps and --rays-per-step must be at least 1")
        if self.guidance_scale < 0:
            raise ConfigError("--guidance-scale must be >= 0")
        unknown = set(self.baselines) - set(BASELINES) - set(BASELINE_ALIASES)
        if unknown:
            raise ConfigError(f"unknown baselines {sorted(unknown)}; choose from {', '.join(BASELINES)} (alias map)")
        if self.sampler not in SAMPLERS:
            raise ConfigError(f"unknown sampler {self.sampler!r}; choose from {', '.join(SAMPLERS)}")
        if not (self.temperature > 0 and self.corrector_delta > 0 and self.ula_delta > 0):
            raise ConfigError("--temperature, --corrector-delta and --ula-delta must be > 0")
        if self.corrector_steps < 0 or self.ula_max_drift < 0 or not 0 <= self.ula_timestep < 1000:
            raise ConfigError("--corrector-steps and --ula-max-drift must be >= 0 and --ula-timestep in [0, 1000)")
        if self.final_steps < 0 or not 0 < self.target_accept < 1 or not 0 <= self.ess_threshold <= 1:
            raise ConfigError("--final-steps must be >= 0, --target-accept in (0, 1) and --ess-threshold in [0, 1]")
        if self.dps_scale < 0 or self.smc_proposal_scale < 0 or not 0 <= self.score_timestep < 1000:
            raise ConfigError("--dps-scale and --smc-proposal-scale must be >= 0 and --score-timestep in [0, 1000)")
        if self.likelihood_rays is not None and self.likelihood_rays < 1:
            raise ConfigError("--likelihood-rays must be at least 1")
        if self.noise_model not in NOISE_MODELS:
            raise ConfigError(f"unknown --noise-model {self.noise_model!r}; choose from {', '.join(NOISE_MODELS)}")
        resolve_device(self.device)


@dataclass
class PosteriorResult:
    """Everything an experiment produced."""

    scene: str
    """Held-out instance."""
    observations: List[Observation]
    """The observations."""
    query: InstanceViews
    """Query (evaluation-capture) views with ground truth."""
    latents: Tensor
    """``[N, C, r, r]`` posterior samples."""
    renders: Dict[str, Tensor]
    """``rgb [N, V, H, W, 3]``, ``z_depth [N, V, H, W]``, ``accumulation``."""
    metrics: Dict
    """Scores (see :func:`score_samples`)."""
    baselines: Dict[str, Dict]
    """Baseline name -> {"metrics": ..., "rgb": ...}."""
    seconds_per_sample: float
    """Wall time of guided sampling (and fine-tune) per sample."""


def predictive_noises(
    observations: List[Observation],
    settings: PosteriorSettings,
    residuals: Optional[Dict[str, float]] = None,
    noise: Optional[DecoderNoise] = None,
) -> tuple[float, float]:
    """(RGB, depth) noise scale of the predictive distribution (:attr:`PosteriorSettings.predictive_noise`; None:
    the auto-decoder's ``noise`` when given, else the observations' ``sigma``; with
    :attr:`PosteriorSettings.predictive_residual_scale` and an RGB residual in ``residuals``
    (:func:`observed_residuals`), that factor times the residual)."""
    rgb = [o.sigma for o in observations if o.channel == "rgb"]
    depth = [o.sigma for o in observations if o.channel == "z_depth"]
    if noise is not None:
        rgb, depth = [noise.rgb_rms], [noise.depth] if noise.depth > 0 else depth
    rgb_noise = settings.predictive_noise if settings.predictive_noise is not None else float(np.mean(rgb or [0.05]))
    scale, residual = settings.predictive_residual_scale, (residuals or {}).get(RESIDUAL_KEY)
    if scale is not None and residual is not None:
        rgb_noise = residual_noise(scale, residual)
    depth_noise = settings.depth_predictive_noise
    return rgb_noise, depth_noise if depth_noise is not None else float(np.mean(depth or [0.02]))


def opacity_noise_map(
    settings: PosteriorSettings, noise: Optional[DecoderNoise], accumulation: Tensor
) -> Optional[Tensor]:
    """``[N, V, H, W, 3]`` the predictive RGB std of every sample, pixel and channel under the opacity-dependent
    noise (``sqrt((1 - a_k) v0 + a_k v1)`` at sample ``k``'s rendered opacity ``accumulation [N, V, H, W]``) when
    ``settings`` asks for it (``noise_model = "opacity"``, no fixed ``predictive_noise`` and no residual scale) and
    ``noise`` has it; else None (the one std of :func:`predictive_noises`)."""
    if settings.noise_model == "channel" or noise is None or not noise.has_opacity_noise:
        return None
    if settings.predictive_noise is not None or settings.predictive_residual_scale is not None:
        return None
    return noise.rgb_variance(accumulation.float()).sqrt()


MIN_RESIDUAL_NOISE = 1e-3
"""The smallest residual-scaled RGB noise: a kernel needs a positive scale, and the excess residual is 0 when the
observations' noise explains all of it."""


def residual_noise(scale: float, residual: float) -> float:
    """The instance-adaptive RGB noise scale ``scale x residual``, at least :data:`MIN_RESIDUAL_NOISE`."""
    return max(scale * residual, MIN_RESIDUAL_NOISE)


RESIDUAL_KEY = "observed_rgb_object_excess"
"""The residual an instance-adaptive RGB noise scales with (:func:`observed_residuals`): on the observed object rays,
beyond the observations' own noise (so that a noisy view does not widen the intervals twice: the samples' spread
already grows with it)."""
RESIDUAL_NAMES = (
    "observed_rgb_rmse",
    "observed_rgb_object_rmse",
    "observed_rgb_object_excess",
    "observed_rgb_sigma",
    "observed_depth_rmse",
    "observed_depth_sigma",
)
"""Every score :func:`observed_residuals` may return."""


def predictive_arguments(
    observations: List[Observation],
    settings: PosteriorSettings,
    residuals: Optional[Dict[str, float]] = None,
    noise: Optional[DecoderNoise] = None,
) -> dict:
    """The predictive-noise keyword arguments of :func:`score_samples` that ``settings`` asks for (``residuals``:
    :func:`observed_residuals` of the samples, for the instance-adaptive noise and its grid; ``noise``: the
    auto-decoder's, :func:`predictive_noises`)."""
    residual = (residuals or {}).get(RESIDUAL_KEY)
    fallback = settings.predictive_noise if settings.predictive_noise is not None else KERNEL_PREDICTIVE_NOISE
    return {
        "noise": predictive_noises(observations, settings, residuals, noise),
        "rgb_grid": settings.predictive_noise_grid,
        "residual_grid": {
            a: (residual_noise(a, residual) if residual is not None else fallback)
            for a in settings.predictive_residual_grid
        },
        "dof": (settings.predictive_dof, settings.depth_predictive_dof),
        "gain": (settings.predictive_std_gain, settings.depth_predictive_std_gain),
        "dof_grid": settings.predictive_dof_grid,
        "gain_grid": settings.predictive_gain_grid,
        "depth_noise_grid": settings.depth_noise_grid,
    }


def grid_suffix(noise: float, dof: Optional[float] = None, gain: float = 0.0, residual: bool = False) -> str:
    """Key suffix of one predictive noise of a grid: ``_s<noise>`` for a Gaussian of one scale (``_r<noise>`` with
    ``residual``: the scale is ``noise`` times the observed residual), ``_t<dof>`` added for Student's t, ``_g<gain>``
    for a scale that grows with the samples' spread."""
    return (
        ("_r" if residual else "_s")
        + f"{noise:g}"
        + (f"_t{dof:g}" if dof is not None else "")
        + (f"_g{gain:g}" if gain else "")
    )


def noise_grid(
    noises: Sequence[float], dofs: Sequence[float] = (), gains: Sequence[float] = ()
) -> List[tuple[float, Optional[float], float]]:
    """Every (scale, dof, gain) of a grid: each scale as a Gaussian and with each dof, each with gain 0 and each
    gain."""
    return [(s, d, g) for s in noises for d in (None, *dofs) for g in (0.0, *[g for g in gains if g])]


def score_samples(
    rgb: Tensor,
    truth: Tensor,
    depth: Optional[Tensor] = None,
    truth_depth: Optional[Tensor] = None,
    noise: Optional[tuple[float, float]] = None,
    rgb_grid: Sequence[float] = (),
    residual_grid: Optional[Dict[float, float]] = None,
    dof: tuple[Optional[float], Optional[float]] = (None, None),
    dof_grid: Sequence[float] = (),
    depth_noise_grid: Sequence[float] = (),
    gain: tuple[float, float] = (0.0, 0.0),
    gain_grid: Sequence[float] = (),
) -> Dict[str, float]:
    """Scores of samples ``rgb [N, V, H, W, 3]`` against ``truth [V, H, W, 3]``.

    - PSNR/SSIM of the mean (SSIM: :func:`prob3d_plugins.common.image_metrics.ssim`, ns-eval's definition), mean
      and best-of-N sample PSNR;
    - with N > 1, the uncertainty of the per-pixel std (mean over RGB of the std over samples) against the per-pixel
      RMSE of the mean: AUSE (RMSE; ``ause_rmse_norm`` normalised as Ilg et al.), Spearman, NLL of the truth under
      ``N(mean, std^2)`` per channel (no floor: :func:`~prob3d_plugins.common.uncertainty_metrics.gaussian_nll`), and
      calibration: ``coverage50`` / ``coverage90``, the fraction of true values (per pixel and channel) inside the
      samples' central 50% / 90% intervals (empirical quantiles; nominal 0.5 / 0.9, but calibrated samples score
      only about ``level (N - 1) / (N + 1)`` of it);
    - ``fg_*``: the same on the object's pixels alone (true depth > 0), where the background (white and certain in
      every sample) cannot dominate; ``fg_rank_coverage50/90``: the randomised rank's coverage
      (:func:`~prob3d_plugins.common.uncertainty_metrics.sample_rank_coverage`), nominal for calibrated samples at any
      N;
    - ``depth_*``: the z-depth of the samples on the object's pixels (RMSE of the mean, std, AUSE, NLL, Spearman,
      50% / 90% coverage);
    - with ``noise = (rgb_std, depth_std)``, ``pred_coverage50/90``, ``fg_pred_coverage50/90``,
      ``depth_pred_coverage50/90`` and ``fg_pred_nll``: the same calibration for the predictive distribution of a
      pixel, the samples convolved with the likelihood noise (``(1 / N) sum_k N(y; sample_k, s^2)``,
      :func:`~prob3d_plugins.common.uncertainty_metrics.mixture_interval_coverage`): the samples alone describe
      ``render(z)``, not the pixel, and miss what the decoder cannot represent. ``dof = (rgb_dof, depth_dof)``: a
      Student-t kernel of that many degrees of freedom instead of the Gaussian (None); ``gain = (rgb, depth)``: the
      kernel's scale grows with the samples' spread, ``sqrt(s^2 + gain^2 Var_k)`` per element. ``fg_pred_mixture_nll`` and
      ``depth_pred_mixture_nll``: the predictive mixture's own NLL
      (:func:`~prob3d_plugins.common.uncertainty_metrics.mixture_nll`);
    - ``fg_pred_coverage50<suffix>`` (and ``90``) for each RGB noise level of ``rgb_grid`` and
      ``depth_pred_coverage50<suffix>`` for each of ``depth_noise_grid``, each as a Gaussian and as Student's t at
      every ``dof_grid`` value, each with a gain of 0 and of every ``gain_grid`` value (:func:`noise_grid`,
      :func:`grid_suffix`): the grids ``choose-default`` calibrates on; ``residual_grid`` maps residual factors
      ``a`` to this row's RGB scale (``a`` times its observed residual, :func:`predictive_arguments`), scored the same
      way under ``_r<a>`` suffixes.
    """
    mean = rgb.mean(0)
    out: Dict[str, float] = {"psnr_mean": U.psnr(mean, truth), "ssim_mean": U.ssim(mean, truth)}
    per = [U.psnr(s, truth) for s in rgb]
    out["psnr_samples_mean"] = float(np.mean(per))
    out["psnr_best_of_n"] = float(np.max(per))
    out["ssim_best_of_n"] = U.ssim(rgb[int(np.argmax(per))], truth)
    fg = truth_depth > 0 if truth_depth is not None else None
    has_fg = fg is not None and bool(fg.any())
    if rgb.shape[0] > 1:
        std_rgb = rgb.std(0, unbiased=False)
        std = std_rgb.mean(-1)
        err = (mean - truth).square().mean(-1).sqrt()
        out.update(
            mean_std=float(std.mean()),
            ause_rmse=U.ause(err, std),
            ause_rmse_norm=U.ause_normalised(err, std),
            nll=U.gaussian_nll(truth, mean, std_rgb),
            spearman=U.spearman(std, err),
            coverage50=U.sample_interval_coverage(rgb, truth, 0.5),
            coverage90=U.sample_interval_coverage(rgb, truth, 0.9),
        )
        if has_fg:
            # on the object alone: the background is white and certain in every sample, so the all-pixel scores
            # mostly separate object from background
            out.update(
                fg_mean_std=float(std[fg].mean()),
                fg_ause_rmse=U.ause(err[fg], std[fg]),
                fg_ause_rmse_norm=U.ause_normalised(err[fg], std[fg]),
                fg_nll=U.gaussian_nll(truth[fg], mean[fg], std_rgb[fg]),
                fg_spearman=U.spearman(std[fg], err[fg]),
                fg_coverage50=U.sample_interval_coverage(rgb, truth, 0.5, fg[..., None]),
                fg_coverage90=U.sample_interval_coverage(rgb, truth, 0.9, fg[..., None]),
                fg_rank_coverage50=U.sample_rank_coverage(rgb, truth, 0.5, fg[..., None]),
                fg_rank_coverage90=U.sample_rank_coverage(rgb, truth, 0.9, fg[..., None]),
                fg_width90=sample_interval_width(rgb[:, fg], 0.9),
            )
    if noise is not None:
        kernel = {"dof": dof[0], "std_gain": gain[0]}
        out["pred_coverage50"], out["pred_coverage90"] = U.mixture_interval_coverage(rgb, truth, noise[0], **kernel)
    if has_fg:
        fg_rgb, fg_truth = rgb[:, fg], truth[fg]  # [N, P, 3], [P, 3]: the object's pixels, selected once
        if noise is not None:
            per_sample = isinstance(noise[0], Tensor)  # one std per sample, pixel and channel
            fg_noise = noise[0][:, fg] if per_sample else noise[0]
            noise_var = noise[0].square().mean(0) if per_sample else noise[0] ** 2
            var = rgb.var(0, unbiased=False) + noise_var
            c50, c90 = U.mixture_interval_coverage(fg_rgb, fg_truth, fg_noise, **kernel)
            out.update(fg_pred_coverage50=c50, fg_pred_coverage90=c90)
            out["fg_pred_nll"] = U.gaussian_nll(fg_truth, mean[fg], var[fg].sqrt())
            out["fg_pred_mixture_nll"] = U.mixture_nll(fg_rgb, fg_truth, fg_noise, **kernel)
            if per_sample:
                out["fg_pred_noise_mean"] = float(fg_noise.square().mean().sqrt())
            if dof[0] is None and not gain[0]:
                out["fg_pred_width90"] = predictive_interval_width(fg_rgb, fg_noise, 0.9)
        for level, k, g in noise_grid(rgb_grid, dof_grid, gain_grid):
            sfx = grid_suffix(level, k, g)
            c50, c90 = U.mixture_interval_coverage(fg_rgb, fg_truth, level, dof=k, std_gain=g)
            out[f"fg_pred_coverage50{sfx}"], out[f"fg_pred_coverage90{sfx}"] = c50, c90
        scales = residual_grid or {}
        for a, k, g in noise_grid(list(scales), dof_grid, gain_grid):
            sfx = grid_suffix(a, k, g, residual=True)
            c50, c90 = U.mixture_interval_coverage(fg_rgb, fg_truth, scales[a], dof=k, std_gain=g)
            out[f"fg_pred_coverage50{sfx}"], out[f"fg_pred_coverage90{sfx}"] = c50, c90
    if depth is not None and has_fg:
        dmean = depth.mean(0)
        derr = (dmean - truth_depth).abs()
        out["depth_rmse_mean"] = float(derr[fg].square().mean().sqrt())
        if depth.shape[0] > 1:
            dstd = depth.std(0, unbiased=False)
            out.update(
                depth_mean_std=float(dstd[fg].mean()),
                depth_ause_rmse=U.ause(derr[fg], dstd[fg]),
                depth_ause_rmse_norm=U.ause_normalised(derr[fg], dstd[fg]),
                depth_nll=U.gaussian_nll(truth_depth[fg], dmean[fg], dstd[fg]),
                depth_spearman=U.spearman(dstd[fg], derr[fg]),
                depth_coverage50=U.sample_interval_coverage(depth, truth_depth, 0.5, fg),
                depth_coverage90=U.sample_interval_coverage(depth, truth_depth, 0.9, fg),
            )
        fg_depth, fg_truth_depth = depth[:, fg], truth_depth[fg]
        if noise is not None:
            kernel = {"dof": dof[1], "std_gain": gain[1]}
            c50, c90 = U.mixture_interval_coverage(fg_depth, fg_truth_depth, noise[1], **kernel)
            out.update(depth_pred_coverage50=c50, depth_pred_coverage90=c90)
            out["depth_pred_mixture_nll"] = U.mixture_nll(fg_depth, fg_truth_depth, noise[1], **kernel)
        for level, k, g in noise_grid(depth_noise_grid, dof_grid, gain_grid):
            sfx = grid_suffix(level, k, g)
            c50, c90 = U.mixture_interval_coverage(fg_depth, fg_truth_depth, level, dof=k, std_gain=g)
            out[f"depth_pred_coverage50{sfx}"], out[f"depth_pred_coverage90{sfx}"] = c50, c90
    return out


def sample_interval_width(samples: Tensor, level: float) -> float:
    """Mean width of the samples' own central ``level`` interval (empirical quantiles over the first axis of
    ``samples [N, ...]``, as :func:`~prob3d_plugins.common.uncertainty_metrics.sample_interval_coverage`)."""
    flat = samples.reshape(samples.shape[0], -1).double()
    q = torch.quantile(flat, torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=torch.float64), dim=0)
    return float((q[1] - q[0]).mean())


def predictive_interval_width(samples: Tensor, noise: Union[float, Tensor], level: float, chunk: int = 65536) -> float:
    """Mean width of the central ``level`` interval of the predictive mixture ``(1 / N) sum_k N(y; sample_k,
    noise^2)`` of ``samples [N, ...]``, element by element
    (:func:`~prob3d_plugins.common.uncertainty_metrics.gaussian_mixture_intervals`; ``noise``: one std, or one per
    sample and element, of the samples' shape)."""
    flat = samples.reshape(samples.shape[0], -1).T.double()  # [R, N]
    var = (
        noise.reshape(samples.shape[0], -1).T.double().square()
        if isinstance(noise, Tensor)
        else torch.full_like(flat, noise**2)
    )
    widths = []
    for j in range(0, len(flat), chunk):
        c = flat[j : j + chunk]
        intervals, _ = U.gaussian_mixture_intervals(c, var[j : j + chunk], torch.ones_like(c), (level,))
        widths.append(intervals[:, 0, 1] - intervals[:, 0, 0])
    return float(torch.cat(widths).mean()) if widths else float("nan")


def observed_residuals(
    renderer: LatentRenderer, latents: Tensor, observations: List[Observation], max_rays: Optional[int] = 4096
) -> Dict[str, float]:
    """How far the samples ``latents [N, C, r, r]`` are from what was observed, per channel, on at most
    ``max_rays`` rays of each observation (a random subset, the same for every sample and every call; None: all):
    ``observed_rgb_rmse``
    (RMS over samples, observed RGB rays and channels of ``render - observed``), ``observed_rgb_object_rmse`` (the
    same on the rays the samples' mean accumulation calls object, > 0.5), ``observed_rgb_sigma`` (the RGB
    observations' likelihood ``sigma``, their noise), ``observed_rgb_object_excess`` (the object rays' residual
    beyond that noise, ``sqrt(max(rmse^2 - sigma^2, 0))``: what the samples miss that the likelihood does not call
    noise) and ``observed_depth_rmse`` (z-depth, ``observed_depth_sigma``). A channel with no observation, or no
    object ray, is left out. These need no ground truth: they are what an instance-adaptive
    predictive noise (:func:`adaptive_noise`) reads."""
    sums: Dict[str, list] = {"rgb": [0.0, 0], "rgb_object": [0.0, 0], "z_depth": [0.0, 0]}
    object_noise = 0.0  # sum over the object rays' elements of the likelihood's sigma^2
    sigmas: Dict[str, list] = {"rgb": [], "z_depth": []}
    device = _device_of(renderer)
    with torch.no_grad():
        planes = [renderer.planes(z[None]) for z in latents.to(device)]  # D1 once per sample, not per observation
        for obs in observations:
            if obs.num_rays == 0:
                continue
            sigmas[obs.channel].append(obs.sigma)
            keep = torch.arange(obs.num_rays)
            if max_rays is not None and obs.num_rays > max_rays:
                keep = torch.randperm(obs.num_rays, generator=torch.Generator().manual_seed(0))[:max_rays]
            rays, target = obs.rays[keep].to(device), obs.target[keep].to(device)
            values, accs = [], []
            for plane in planes:
                parts = [renderer.render_planes(plane, rays[j : j + 4096]) for j in range(0, len(keep), 4096)]
                values.append(torch.cat([p[obs.channel] for p in parts]))
                accs.append(torch.cat([p["accumulation"] for p in parts]))
            sq = (torch.stack(values) - target[None]).double().square()  # [N, M, C]
            sums[obs.channel][0] += float(sq.sum())
            sums[obs.channel][1] += sq.numel()
            if obs.channel == "rgb":
                obj = torch.stack(accs).mean(0)[:, 0] > 0.5  # [M]
                sums["rgb_object"][0] += float(sq[:, obj].sum())
                sums["rgb_object"][1] += int(obj.sum()) * sq.shape[0] * sq.shape[2]
                object_noise += obs.sigma**2 * int(obj.sum()) * sq.shape[0] * sq.shape[2]
    out: Dict[str, float] = {}
    names = {"rgb": "observed_rgb", "rgb_object": "observed_rgb_object", "z_depth": "observed_depth"}
    for key, (total, count) in sums.items():
        if count:
            out[f"{names[key]}_rmse"] = float(np.sqrt(total / count))
    for key, values in sigmas.items():
        if values:
            out[f"{names[key]}_sigma"] = float(np.mean(values))
    total, count = sums["rgb_object"]
    if count:
        out["observed_rgb_object_excess"] = float(np.sqrt(max(total - object_noise, 0.0) / count))
    return out


def fit_single_scene_nerf(
    renderer: LatentRenderer,
    latent_shape: tuple,
    observations: List[Observation],
    steps: int,
    generator: torch.Generator,
    lr: float = 1e-2,
) -> tuple[Tensor, LatentRenderer]:
    """The ``nerf`` baseline: free planes (shape of D1's output) and a new D2, fitted to the observations only.
    Returns (planes ``[1, 3, F, R, R]``, its renderer)."""
    from prob3d_plugins.triplane.guidance import _subsets

    device = _device_of(renderer)
    with torch.no_grad():
        planes_shape = renderer.planes(torch.zeros(1, *latent_shape, device=device)).shape
    torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=generator)))
    d1 = renderer.d1
    planes = (0.1 * torch.randn(planes_shape)).to(device).requires_grad_(True)
    d2 = TriplaneDecoder(renderer.d2.config).to(device)
    single = LatentRenderer(d1, d2, renderer.config)
    opt = torch.optim.Adam([planes, *d2.parameters()], lr=lr)
    for _ in range(steps):
        subsets = _subsets(observations, 2048, generator)
        loss = planes.new_zeros(())
        for k, obs in enumerate(observations):
            idx = subsets[k].to(device)
            out = single.render_planes(planes, obs.rays[idx])
            loss = loss + obs.nll(out, obs.target[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return planes.detach(), single


def render_planes_views(renderer: LatentRenderer, planes: Tensor, cameras) -> Dict[str, Tensor]:
    """Like :func:`render_views` for explicit planes (renders on the planes' device, returned on the CPU)."""
    rgb, depth = [], []
    cameras = cameras.to(planes.device)
    with torch.no_grad():
        for i in range(len(cameras)):
            bundle = cameras.generate_rays(camera_indices=i)
            flat = bundle.flatten()
            parts = [renderer.render_planes(planes, flat[j : j + 4096]) for j in range(0, len(flat), 4096)]
            rgb.append(torch.cat([p["rgb"] for p in parts]).reshape(*bundle.shape, 3))
            depth.append(torch.cat([p["z_depth"] for p in parts]).reshape(*bundle.shape))
    return {"rgb": torch.stack(rgb).cpu(), "z_depth": torch.stack(depth).cpu()}


def _device_of(module: torch.nn.Module) -> torch.device:
    return next(module.parameters()).device


def _observation_to(obs: Observation, device: torch.device) -> Observation:
    """The observation with its rays and targets on ``device`` (masks and images stay on the CPU for figures)."""
    sigma = obs.channel_sigma.to(device) if obs.channel_sigma is not None else None
    opacity = obs.opacity_variances.to(device) if obs.opacity_variances is not None else None
    return dataclasses.replace(
        obs, rays=obs.rays.to(device), target=obs.target.to(device), channel_sigma=sigma, opacity_variances=opacity
    )


def render_cpu(renderer: LatentRenderer, z: Tensor, cameras) -> Dict[str, Tensor]:
    """:func:`render_views` on the renderer's device, returned on the CPU."""
    device = _device_of(renderer)
    return {k: v.cpu() for k, v in render_views(renderer, z.to(device), cameras.to(device)).items()}


def run_posterior(
    ad: AutoDecoder,
    prior: LatentPrior,
    scene: str,
    specs: List[ObservationSpec],
    settings: PosteriorSettings,
    query_views: Optional[int] = None,
) -> PosteriorResult:
    """Sample the posterior of a held-out instance given ``specs`` with ``settings.sampler`` and score it and the
    baselines on the instance's evaluation views (the first ``query_views`` of them, default all). Sampling and the
    baselines run on ``settings.device``; renders, latents and scores come back on the CPU."""
    if settings.sampler not in SAMPLERS:
        raise ConfigError(f"unknown sampler {settings.sampler!r}; choose from {', '.join(SAMPLERS)}")
    baselines_run = [canonical_baseline(b) for b in settings.baselines]
    device = resolve_device(settings.device)
    name = resolve_scene(ad.collection, scene, "heldout")
    captured = load_instance_views(ad.collection, name, "train")
    query = load_instance_views(ad.collection, name, "test")
    if query_views is not None:
        n = min(query_views, len(query.names))
        query = InstanceViews(query.cameras[:n], query.images[:n], query.alpha[:n], query.depths[:n], query.names[:n])
    gen = torch.Generator().manual_seed(settings.seed)
    noise = decoder_noise(ad) if settings.decoder_noise else None
    built = [build_observation(s, captured, gen, noise, settings.noise_model) for s in specs]
    observations = [_observation_to(o, device) for o in built]
    renderer = ad.model.field.to(device)
    prior = prior.to(device)
    guidance = sampler_guidance(settings.sampler, settings.guidance)
    tune = finetune_kind(settings.sampler) if settings.finetune_steps > 0 else None
    bar = progress_bar(settings.progress)
    with bar:
        sampling = bar.add_task(f"{name}: {settings.num_samples} {settings.sampler} samples", total=settings.steps)
        started = time.perf_counter()
        sample_gen = torch.Generator().manual_seed(settings.seed + 1)
        latents, history = sample_posterior(
            prior,
            renderer,
            observations,
            settings.num_samples,
            settings.steps,
            guidance,
            sample_gen,
            callback=lambda i: bar.advance(sampling),
            sampler=settings.sampler,
            chain=settings.chain,
        )
        finetune_history: List[Dict[str, float]] = []
        if tune == "adam":
            tuning = bar.add_task(f"{name}: fine-tune (Adam)", total=settings.num_samples)
            tuned = []
            for z in latents:
                tuned.append(
                    finetune_latent(
                        renderer,
                        z,
                        observations,
                        settings.finetune_steps,
                        settings.finetune_lr,
                        prior,
                        generator=gen,
                        power=settings.finetune_likelihood_power,
                    )
                )
                bar.advance(tuning)
            latents = torch.stack(tuned)
        elif tune == "ula":
            tuning = bar.add_task(f"{name}: fine-tune (Langevin)", total=settings.finetune_steps)
            latents = langevin_finetune(
                prior,
                renderer,
                latents,
                observations,
                settings.finetune_steps,
                gen,
                temperature=guidance.temperature,
                delta=settings.ula_delta,
                timestep=settings.ula_timestep,
                max_drift=settings.ula_max_drift,
                history=finetune_history,
                callback=lambda i: bar.advance(tuning),
            )
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        seconds = (time.perf_counter() - started) / settings.num_samples
    per = [render_cpu(renderer, z, query.cameras) for z in latents]
    renders = {k: torch.stack([p[k] for p in per]) for k in per[0]}
    residuals = observed_residuals(renderer, latents, observations, settings.residual_rays)
    arguments = predictive_arguments(observations, settings, residuals, noise)
    noise_map = opacity_noise_map(settings, noise, renders["accumulation"])
    if noise_map is not None:
        arguments["noise"] = (noise_map, arguments["noise"][1])
    metrics = score_samples(renders["rgb"], query.images, renders["z_depth"], query.depths, **arguments)
    metrics.update(residuals)
    surface = query.depths > 0  # the samples' mean rendered opacity on the true object and on the background
    if bool(surface.any()) and bool((~surface).any()):
        metrics["object_opacity"] = float(renders["accumulation"][:, surface].mean())
        metrics["background_opacity"] = float(renders["accumulation"][:, ~surface].mean())
    rgb_noise, depth_noise = predictive_noises(observations, settings, residuals, noise)
    metrics.update(predictive_rgb_noise=rgb_noise, predictive_depth_noise=depth_noise)
    if noise is not None:
        metrics.update(
            likelihood_noise_rgb=list(noise.rgb),
            decoder_noise_rgb=noise.rgb_rms,
            decoder_noise_depth=noise.depth,
            decoder_noise_object_rgb=list(noise.rgb_object),
            decoder_noise_instances=noise.instances,
        )
    with torch.no_grad():
        metrics["observation_nll"] = float(
            np.mean([float(observation_loss(renderer, z, observations)) for z in latents])
        )
    metrics.update(
        sampler=settings.sampler,
        device=str(device),
        seconds_per_sample=seconds,
        num_samples=settings.num_samples,
        steps=settings.steps,
        guidance_scale=settings.guidance.scale,
        step_rule=guidance.step_rule,
        temperature=guidance.temperature,
        corrector_steps=guidance.corrector_steps,
        observed_fraction=observed_fraction(built, captured),
        observed_rays=sum(o.num_rays for o in observations),
        finetune_steps=settings.finetune_steps if tune else 0,
    )
    metrics["max_noise_change"] = guidance.max_noise_change if guidance.step_rule != "dps" else 0.0
    if settings.sampler in ("annealed-langevin", "smc"):
        metrics["likelihood_rays"] = min(settings.likelihood_rays or 10**12, sum(o.num_rays for o in observations))
    metrics.update(chain_diagnostics(settings.sampler, history, settings.num_samples, latents))
    clipped = [h["clipped"] for h in history if "clipped" in h]
    if clipped:
        metrics["guidance_clipped_fraction"] = float(np.mean(clipped))
    if finetune_history:
        metrics["finetune_clipped_fraction"] = float(np.mean([h["clipped"] for h in finetune_history]))
    metrics["guidance_history"] = history[:: max(1, len(history) // 10)]
    baselines: Dict[str, Dict] = {}
    bar = progress_bar(settings.progress)
    with bar:
        baseline_task = bar.add_task(f"{name}: baselines", total=len(baselines_run))
        for base in baselines_run:
            baselines[base] = _run_baseline(base, renderer, prior, observations, query, settings, gen, noise)
            bar.advance(baseline_task)
    return PosteriorResult(name, built, query, latents.cpu(), renders, metrics, baselines, seconds)


def _run_baseline(
    base: str,
    renderer: LatentRenderer,
    prior: LatentPrior,
    observations: List[Observation],
    query: InstanceViews,
    settings: PosteriorSettings,
    gen: torch.Generator,
    noise: Optional[DecoderNoise] = None,
) -> Dict:
    """One baseline's renders of the query views and their scores (see the module docstring)."""
    tick = time.perf_counter()
    base = canonical_baseline(base)
    device = _device_of(renderer)
    if base == "max-likelihood":
        z = finetune_latent(
            renderer,
            torch.zeros(prior.latent_shape, device=device),
            observations,
            settings.map_steps,
            lr=5e-2,
            prior=None,
            generator=gen,
        )
        rend = render_cpu(renderer, z, query.cameras)
        rgb = rend["rgb"][None]
        scores = score_samples(rgb, query.images, rend["z_depth"][None], query.depths)
    elif base == "nerf":
        planes, single = fit_single_scene_nerf(renderer, prior.latent_shape, observations, settings.nerf_steps, gen)
        rend = render_planes_views(single, planes, query.cameras)
        rgb = rend["rgb"][None]
        scores = score_samples(rgb, query.images, rend["z_depth"][None], query.depths)
    else:  # prior
        _, start = initial_noise(prior, settings.num_samples, torch.Generator().manual_seed(settings.seed + 1))
        z = prior.sample(settings.num_samples, steps=settings.steps, noise=start)  # the posterior's own noise
        per = [render_cpu(renderer, zi, query.cameras) for zi in z]
        rgb = torch.stack([p["rgb"] for p in per])
        depth = torch.stack([p["z_depth"] for p in per])
        scores = score_samples(
            rgb, query.images, depth, query.depths, **predictive_arguments(observations, settings, noise=noise)
        )
    scores["seconds"] = time.perf_counter() - tick
    return {"metrics": scores, "rgb": rgb}


def save_std_map(path: Path, std: np.ndarray, vmax: float) -> None:
    """The per-pixel std as a PNG with a colour bar, on the fixed scale ``[0, vmax]`` (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    height, width = std.shape
    fig, ax = plt.subplots(figsize=(3.2 * width / max(height, width) + 0.9, 3.2 * height / max(height, width)))
    shown = ax.imshow(std, cmap="inferno", vmin=0.0, vmax=vmax, interpolation="nearest")
    ax.set_axis_off()
    fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.04, label="sample std (RGB mean)")
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


def write_outputs(
    result: PosteriorResult, out: Path, rerun_path: Optional[Path] = None, std_vmax: float = 0.25
) -> Dict:
    """PNG renders (every sample, mean, depth), the std maps (on one colour scale ``[0, std_vmax]`` with a colour bar;
    the values in ``std_<view>.npy``), ``metrics.json`` and optionally a rerun recording."""
    import json

    out.mkdir(parents=True, exist_ok=True)
    rgb, depth = result.renders["rgb"], result.renders["z_depth"]
    dmax = float(max(result.query.depths.max(), depth.max())) or 1.0
    for v, name in enumerate(result.query.names):
        for i in range(rgb.shape[0]):
            save_png(out / f"sample{i:02d}_{name}.png", rgb[i, v].numpy())
            save_png(out / f"sample{i:02d}_{name}_depth.png", (depth[i, v] / dmax).numpy())
        save_png(out / f"mean_{name}.png", rgb[:, v].mean(0).numpy())
        std = rgb[:, v].std(0, unbiased=False).mean(-1) if rgb.shape[0] > 1 else torch.zeros(rgb.shape[2:4])
        save_std_map(out / f"std_{name}.png", std.numpy(), std_vmax)
        np.save(out / f"std_{name}.npy", std.numpy())
        save_png(out / f"truth_{name}.png", result.query.images[v].numpy())
        for base, data in result.baselines.items():
            save_png(out / f"baseline_{base}_{name}.png", data["rgb"][:, v].mean(0).numpy())
    for k, obs in enumerate(result.observations):
        if obs.image is not None:
            shown = torch.where(obs.pixel_mask[..., None], obs.image.clamp(0, 1), torch.full_like(obs.image, 0.5))
            save_png(out / f"observation{k}.png", torch.cat(list(shown), dim=1).numpy())
        else:
            save_png(out / f"observation{k}.png", torch.cat(list(obs.pixel_mask.float()), dim=1).numpy())
    torch.save(result.latents, out / "latents.pt")
    doc = {
        "scene": result.scene,
        "observations": [o.spec.text for o in result.observations],
        "posterior": result.metrics,
        "baselines": {k: v["metrics"] for k, v in result.baselines.items()},
        "query_views": result.query.names,
    }
    (out / "metrics.json").write_text(json.dumps(doc, indent=2))
    if rerun_path is not None:
        record_rerun(result, rerun_path)
    return doc


def record_rerun(result: PosteriorResult, path: Path, stride: int = 1) -> None:
    """A rerun recording: query cameras, the truth, and each sample's renders and back-projected coloured points
    (``world/sample_i/points``) so the samples can be compared in 3D."""
    import rerun as rr

    rec = rr.RecordingStream("prob3d_posterior")
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    cams = result.query.cameras
    for v, name in enumerate(result.query.names):
        c2w = cams.camera_to_worlds[v].numpy()
        base = f"world/cameras/{name}"
        rec.log(base, rr.Transform3D(translation=c2w[:3, 3], mat3x3=c2w[:3, :3]), static=True)
        rec.log(
            base + "/image",
            rr.Pinhole(
                focal_length=[float(cams.fx[v]), float(cams.fy[v])],
                principal_point=[float(cams.cx[v]), float(cams.cy[v])],
                width=int(cams.width[v]),
                height=int(cams.height[v]),
                camera_xyz=rr.ViewCoordinates.RUB,
            ),
            static=True,
        )
        rec.log(base + "/image/truth", rr.Image((result.query.images[v].numpy() * 255).astype(np.uint8)), static=True)
    for i in range(result.renders["rgb"].shape[0]):
        points, colors = [], []
        for v in range(len(result.query.names)):
            bundle = cams.generate_rays(camera_indices=v)
            depth = result.renders["z_depth"][i, v]
            acc = result.renders["accumulation"][i, v]
            t = depth * bundle.metadata["directions_norm"][..., 0]
            pts = bundle.origins + bundle.directions * t[..., None]
            keep = acc > 0.5
            points.append(pts[keep][::stride])
            colors.append(result.renders["rgb"][i, v][keep][::stride])
            rec.log(
                f"world/cameras/{result.query.names[v]}/image/sample_{i}",
                rr.Image((result.renders["rgb"][i, v].numpy() * 255).astype(np.uint8)),
                static=True,
            )
        if points:
            rec.log(
                f"world/sample_{i}/points",
                rr.Points3D(
                    torch.cat(points).numpy(), colors=(torch.cat(colors).numpy() * 255).astype(np.uint8), radii=0.01
                ),
                static=True,
            )
    rec.flush()
    rec.disconnect()


def posterior_to_folder(
    load_config: Path,
    prior_path: Path,
    scene: str,
    specs: Sequence[ObservationSpec],
    settings: PosteriorSettings,
    output_dir: Path,
    *,
    query_views: Optional[int] = None,
    collection: Optional[Path] = None,
    overwrite: bool = False,
    rerun: bool = False,
) -> Dict:
    """``prob3d-posterior`` as a library call: load the triplane-latent run ``load_config`` (a ``config.yml``) and the
    latent prior ``prior_path``, sample and score held-out instance ``scene`` given ``specs``
    (:func:`run_posterior`) and write everything to ``output_dir`` (:func:`write_outputs`; ``rerun``: also
    ``posterior.rrd``). Returns the metrics document. Bad options, no observation, or an earlier run in
    ``output_dir`` without ``overwrite`` are one-line :class:`ConfigError`\\ s."""
    settings.check()
    if not specs:
        raise ConfigError("give at least one --observe spec")
    if (output_dir / "metrics.json").exists() and not overwrite:
        raise ConfigError(
            f"{output_dir} holds an earlier posterior run; pass --overwrite to replace it or choose another "
            "--output-dir"
        )
    ad = load_autodecoder(load_config, collection)
    prior = LatentPrior.load(prior_path, expected_shape=tuple(ad.latents.shape[1:]))
    result = run_posterior(ad, prior, scene, list(specs), settings, query_views)
    return write_outputs(result, output_dir, output_dir / "posterior.rrd" if rerun else None, settings.std_vmax)
