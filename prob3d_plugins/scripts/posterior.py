"""``prob3d-posterior --load-config CONFIG --prior CKPT --scene HELDOUT --observe SPEC [--observe SPEC ...] --num-samples N``:
sample the posterior p(Z | y) of a held-out collection instance and render the samples at its evaluation views.

``--load-config`` is the ``config.yml`` of a ``triplane-latent`` run, ``--prior`` a ``prob3d-train-latent-prior`` weights
folder (``final``), ``--scene`` a held-out instance (``instance_00014`` or ``14``). Observation specs
(:mod:`prob3d_plugins.triplane.observations`): ``views:k=3``, ``pixels:frac=0.01,views=2``, ``depth:n=200,views=2``,
``noisy:sigma=0.1,k=3``; each may set ``sigma=`` (the likelihood std; for ``noisy`` the noise level, with
``sigma_lik=`` for the likelihood). Guidance: :mod:`prob3d_plugins.triplane.guidance`.

Writes to ``--output-dir``: ``sampleII_VIEW.png`` and ``sampleII_VIEW_depth.png`` (every sample), ``mean_VIEW.png``,
``std_VIEW.png`` / ``.npy`` (per-pixel std over samples: the uncertainty map), ``truth_VIEW.png``,
``baseline_{max-likelihood,nerf,prior}_VIEW.png``, ``observationK.png``, ``latents.pt`` and ``metrics.json`` (PSNR/SSIM of the
mean and best-of-N, AUSE, NLL, Spearman, 50%/90% interval coverage, on all pixels and on the object, the same for
depth, mean std, seconds per sample, the baselines' scores); ``--rerun`` adds
``posterior.rrd`` (cameras, truth and every sample's coloured point cloud).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, List, Literal, Optional, Sequence, Tuple

import torch
import tyro

from prob3d_plugins.scripts.cli import CLIError, check_load_config, entrypoint_for, run_tool
from prob3d_plugins.triplane.autodecoder import load_autodecoder
from prob3d_plugins.triplane.latent_prior import LatentPrior
from prob3d_plugins.triplane.observations import parse_observation
from prob3d_plugins.triplane.posterior_run import (
    BASELINE_ALIASES,
    BASELINES,
    posterior_settings,
    resolve_device,
    run_posterior,
    write_outputs,
)
from prob3d_plugins.triplane.samplers import (
    DEFAULT_DEPTH_PREDICTIVE_DOF,
    DEFAULT_DEPTH_PREDICTIVE_NOISE,
    DEFAULT_DEPTH_PREDICTIVE_STD_GAIN,
    DEFAULT_PREDICTIVE_DOF,
    DEFAULT_PREDICTIVE_NOISE,
    DEFAULT_PREDICTIVE_RESIDUAL_SCALE,
    DEFAULT_PREDICTIVE_STD_GAIN,
    DEFAULT_SAMPLER,
    DEFAULT_TEMPERATURE,
    SamplerName,
)

TOOL = "prob3d-posterior"


@dataclass
class Posterior:
    """Posterior sampling of a held-out instance."""

    load_config: Path
    """``config.yml`` of the trained triplane-latent run."""
    prior: Path
    """Latent prior weights (``prob3d-train-latent-prior`` ``final`` folder, or an older single-file prior)."""
    scene: str
    """Held-out instance (folder name or instance number)."""
    observe: Annotated[List[str], tyro.conf.UseAppendAction] = field(default_factory=list)
    """Observation spec (required; repeat the option to combine several: ``--observe views:k=1 --observe depth:n=50``)."""
    num_samples: int = 4
    """Posterior samples N."""
    steps: int = 50
    """DDIM steps."""
    guidance_scale: float = 10.0
    """Guidance step scale (step size = scale * sqrt(1 - alpha_bar_t)); 0 gives unconditional samples."""
    rays_per_step: int = 1024
    """Observed rays rendered per guidance step."""
    grad_through_unet: bool = True
    """Differentiate the likelihood with respect to x_t through the U-Net (SSDNeRF) instead of x0 only."""
    finetune_steps: int = 40
    """Latent fine-tune after sampling (Adam steps per sample on the exact likelihood plus the diffusion loss;
    0: guidance only). It is what makes the samples agree as the observations grow (benchmark, 2026-12-12)."""
    finetune_lr: float = 1e-2
    """Learning rate of the fine-tune (cosine-decayed to 0)."""
    likelihood_power: float = 1.0
    """Guidance: an observation of M rays weighs (M / 4096) ** p (0: every observation alike; 1: exact)."""
    step_rule: Literal["nll", "residual-norm", "dps"] = "nll"
    """Guidance step of the ``guided*`` samplers: ``nll`` (ours: the weighted NLL's gradient, step set by
    ``--guidance-scale``), ``residual-norm`` (ours: the same step on the whitened residual norm) or ``dps`` (DPS's own update on x_{t-1}, zeta = ``--guidance-scale``). The ``tweedie*``
    samplers always use the Tweedie-consistent step (``GuidanceConfig.step_rule``)."""
    sampler: SamplerName = DEFAULT_SAMPLER
    """``guided-finetune`` (ours: guidance then an Adam fine-tune of each sample; the default, chosen among the
    samplers on the validation instances with ``--predictive-noise`` by the object pixels' predictive interval
    coverage, 2026-12-17: see :data:`prob3d_plugins.triplane.samplers.DEFAULT_SAMPLER`), ``guided`` (the guidance
    step alone: faster, second on validation), ``tweedie`` (the Tweedie-consistent step at ``--temperature``),
    ``tweedie-langevin`` (plus SSDNeRF's Langevin corrector), ``tweedie-ula`` (plus a Langevin
    fine-tune); see :mod:`prob3d_plugins.triplane.samplers`."""
    temperature: float = DEFAULT_TEMPERATURE
    """Likelihood temperature T of the ``tweedie*`` samplers: target p(Z) p(y | Z)^(1/T) (1: the posterior, the
    default)."""
    corrector_steps: int = 2
    """``tweedie-langevin``: Langevin corrector steps after each DDIM step."""
    corrector_delta: float = 0.1
    """``tweedie-langevin``: the corrector's delta (step delta (1 - alpha_bar) / 2; SSDNeRF's langevin_delta)."""
    ula_delta: float = 0.1
    """``tweedie-ula``: delta of the Langevin fine-tune's step."""
    ula_timestep: int = 20
    """``tweedie-ula``: diffusion timestep whose network score stands for the prior's."""
    ula_max_drift: float = 1.0
    """``tweedie-ula``: clip each Langevin drift to this many times the noise's RMS (0: plain ULA)."""
    device: Optional[str] = None
    """Torch device (default: cuda when available, else cpu)."""
    backtracks: int = 0
    """Backtracking line search: halve each guidance step up to this many times until it lowers the fit (0: off)."""
    max_noise_change: float = 0.5
    """Trust region: clip each guidance step so the implied DDIM noise changes by at most this RMS (0: off)."""
    finetune_likelihood_power: float = 1.0
    """Fine-tune: the same exponent (1: the exact product likelihood)."""
    baselines: Tuple[str, ...] = ("max-likelihood", "nerf", "prior")
    """Baselines to run (any of max-likelihood (alias map), nerf, prior; none: ``--baselines``)."""
    map_steps: int = 200
    """Adam steps of the MAP baseline."""
    nerf_steps: int = 300
    """Adam steps of the single-scene NeRF baseline."""
    query_views: Optional[int] = None
    """Render only the first this many evaluation views (default all)."""
    output_dir: Path = Path("posterior")
    """Output folder."""
    overwrite: bool = False
    """Replace the results of an earlier run in ``--output-dir`` (without it an existing ``metrics.json`` is an error)."""
    collection: Optional[Path] = None
    """Collection folder (default: the one recorded in the run's config)."""
    rerun: bool = False
    """Also write ``posterior.rrd`` (rerun recording of the samples in 3D)."""
    seed: int = 0
    """Seed of observations, noise and baselines."""
    threads: Optional[int] = None
    """torch CPU threads."""
    progress: bool = True
    """Show a progress bar (``--no-progress`` for logs)."""
    std_vmax: float = 0.25
    """Top of the colour scale of the std maps (one scale for every run, so maps compare by eye)."""
    predictive_noise: Optional[float] = DEFAULT_PREDICTIVE_NOISE
    """RGB noise std of the predictive intervals (``pred_*`` scores; default: calibrated on validation instances;
    None: the RGB observations' ``sigma``)."""
    predictive_dof: Optional[float] = DEFAULT_PREDICTIVE_DOF
    """Degrees of freedom of that noise: None for a Gaussian, a number for Student's t of scale
    ``--predictive-noise`` (default: chosen with it on validation instances)."""
    depth_predictive_noise: Optional[float] = DEFAULT_DEPTH_PREDICTIVE_NOISE
    """Z-depth noise scale of the predictive depth intervals (``depth_pred_*``; default: chosen on validation
    instances; None: the depth observations' ``sigma``, 0.02 without any)."""
    depth_predictive_dof: Optional[float] = DEFAULT_DEPTH_PREDICTIVE_DOF
    """Degrees of freedom of the depth noise (None: Gaussian)."""
    predictive_std_gain: float = DEFAULT_PREDICTIVE_STD_GAIN
    """Growth of the RGB noise with the samples' spread: per pixel and channel ``sqrt(noise^2 + gain^2 Var_k)``
    (0: one scale everywhere; default: chosen with the noise on validation instances)."""
    depth_predictive_std_gain: float = DEFAULT_DEPTH_PREDICTIVE_STD_GAIN
    """The same for the depth noise."""
    predictive_residual_scale: Optional[float] = DEFAULT_PREDICTIVE_RESIDUAL_SCALE
    """Instance-adaptive RGB noise: when RGB is observed, the scale is this times the samples' RMS residual on the
    observed object rays, instead of ``--predictive-noise`` (None: one scale)."""


def run(args: Posterior) -> dict:
    """Check the arguments, run and write; returns the metrics document."""
    if args.num_samples < 1 or args.steps < 1 or args.rays_per_step < 1:
        raise CLIError("--num-samples, --steps and --rays-per-step must be at least 1")
    if args.guidance_scale < 0:
        raise CLIError("--guidance-scale must be >= 0")
    unknown = set(args.baselines) - set(BASELINES) - set(BASELINE_ALIASES)
    if unknown:
        raise CLIError(f"unknown baselines {sorted(unknown)}; choose from {', '.join(BASELINES)} (alias map)")
    if not (args.temperature > 0 and args.corrector_delta > 0 and args.ula_delta > 0):
        raise CLIError("--temperature, --corrector-delta and --ula-delta must be > 0")
    if args.corrector_steps < 0 or args.ula_max_drift < 0 or not 0 <= args.ula_timestep < 1000:
        raise CLIError("--corrector-steps and --ula-max-drift must be >= 0 and --ula-timestep in [0, 1000)")
    resolve_device(args.device)
    specs = [parse_observation(s) for s in args.observe]
    if not specs:
        raise CLIError("give at least one --observe spec")
    if (args.output_dir / "metrics.json").exists() and not args.overwrite:
        raise CLIError(
            f"{args.output_dir} holds an earlier posterior run; pass --overwrite to replace it or choose another "
            "--output-dir"
        )
    if args.threads:
        torch.set_num_threads(args.threads)
    ad = load_autodecoder(check_load_config(args.load_config), args.collection)
    prior = LatentPrior.load(args.prior, expected_shape=tuple(ad.latents.shape[1:]))
    settings = posterior_settings(args)
    result = run_posterior(ad, prior, args.scene, specs, settings, args.query_views)
    rrd = args.output_dir / "posterior.rrd" if args.rerun else None
    return write_outputs(result, args.output_dir, rrd, args.std_vmax)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse, run, print a summary; returns the exit status (2 on bad input)."""
    args = tyro.cli(Posterior, args=argv, prog=TOOL, description=__doc__)

    def work() -> None:
        doc = run(args)
        post = doc["posterior"]
        keys = ("psnr_mean", "psnr_best_of_n", "mean_std", "ause_rmse", "nll", "spearman", "fg_coverage50")
        keys += ("fg_coverage90", "fg_pred_coverage50", "fg_pred_coverage90", "seconds_per_sample")
        summary = {k: round(post[k], 4) for k in keys if k in post}
        summary.update({f"{b}_psnr": round(m["psnr_mean"], 3) for b, m in doc["baselines"].items()})
        print(json.dumps(summary))
        print(f"wrote {args.output_dir}")

    return run_tool(TOOL, work)


entrypoint = entrypoint_for(main)


if __name__ == "__main__":
    entrypoint()
