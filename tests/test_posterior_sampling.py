"""Posterior samplers and their calibration scores: the Langevin corrector's stationary law on a known Gaussian score,
DPS's update and the Tweedie step against re-implementations of their formulas, every sampler's shapes, the interval
coverage of an oracle Gaussian, the un-floored NLL, Ilg et al.'s normalised AUSE, the one SSIM, the device option,
every sampler's std below the prior's on the observed view (toy renderer), and on the tiny trained collection: query
views disjoint from the observed views and the new scores in the results."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from diffusers import DDPMScheduler
from test_triplane_components import SHAPE, _guidance_problem  # the tiny prior, renderer and one observed view
from test_triplane_pipeline import prior_path, run  # noqa: F401  (the tiny trained collection: module fixtures)

from prob3d_plugins.common import uncertainty_metrics as U
from prob3d_plugins.common.image_metrics import ssim
from prob3d_plugins.triplane.dataparser import instance_names, load_instance_views
from prob3d_plugins.triplane.guidance import GuidanceConfig, PosteriorGuidance, initial_noise
from prob3d_plugins.triplane.posterior_run import DeviceError, canonical_baseline, resolve_device
from prob3d_plugins.triplane.samplers import (
    DEFAULT_SAMPLER,
    DEFAULT_TEMPERATURE,
    SAMPLERS,
    TEMPERATURE_ONE_SAMPLERS,
    ChainConfig,
    ddim_sample,
    finetune_kind,
    langevin_corrector,
    langevin_finetune,
    sample_posterior,
    sampler_guidance,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _alphas_cumprod() -> torch.Tensor:
    sched = DDPMScheduler(num_train_timesteps=1000, beta_start=1e-4, beta_end=2e-2, beta_schedule="linear")
    return torch.as_tensor(sched.alphas_cumprod, dtype=torch.float32)


@pytest.mark.parametrize("t", [300, 600])
def test_langevin_corrector_keeps_and_reaches_a_gaussians_variance(t):
    """Data N(0, s^2) noised to level t is N(0, ab s^2 + 1 - ab), whose exact noise prediction is
    ``eps(x) = sigma x / var_t``; with zero likelihood the corrector must keep chains started in that law there and
    bring chains started 3x too wide to it (ULA's bias at this step size is ~2%)."""
    ab = _alphas_cumprod()
    s2 = 0.25
    var_t = float(ab[t] * s2 + 1 - ab[t])
    sigma = float((1 - ab[t]).sqrt())

    def eps_fn(x, _t):
        return sigma * x / var_t

    gen = torch.Generator().manual_seed(0)
    start = torch.randn((4000, 2, 2, 2), generator=gen) * var_t**0.5
    kept = langevin_corrector(start, t, eps_fn, ab, delta=0.1, steps=100, generator=gen)
    assert float(kept.var()) == pytest.approx(var_t, rel=0.06)
    wide = langevin_corrector(3 * start, t, eps_fn, ab, delta=0.1, steps=300, generator=gen)
    assert float(wide.var()) == pytest.approx(var_t, rel=0.06)
    assert float(wide.mean()) == pytest.approx(0.0, abs=0.03)
    frozen = langevin_corrector(3 * start, t, eps_fn, ab, delta=0.1, steps=0, generator=gen)
    assert float(frozen.var()) > 5 * var_t  # no steps: nothing moves (the checks above can fail)


def test_dps_step_rule_is_dpss_update():
    """``dps``: ``x_{t-1} = DDIM(x_t) - zeta d||(y - A(x0_hat(x_t))) / sigma|| / dx_t`` (Chung et al. Alg. 1 with the
    released code's non-squared norm), re-implemented here step by step with every observed ray."""
    prior, renderer, obs = _guidance_problem(4)
    zeta = 0.5
    noise = torch.randn(2, *SHAPE, generator=torch.Generator().manual_seed(1))
    cfg = GuidanceConfig(scale=zeta, step_rule="dps", rays_per_step=10**6, max_noise_change=0.0)
    ours = ddim_sample(prior, noise, 3, PosteriorGuidance(renderer, [obs], cfg), torch.Generator().manual_seed(2))

    sched = prior.ddim(3)
    x = noise.clone()
    for t in sched.timesteps:
        t = int(t)
        x = x.detach().requires_grad_(True)
        out = prior(x, t)
        z = prior.denormalise(prior.predict_x0(x, t, out))
        norms = []
        for zi in z:
            pred = renderer.render_planes(renderer.planes(zi[None]), obs.rays)["rgb"]
            norms.append((((obs.target - pred) / obs.sigma) ** 2).sum().sqrt())
        grad = torch.autograd.grad(sum(norms), x)[0]
        x = sched.step(out.detach(), t, x.detach(), eta=0.0).prev_sample - zeta * grad
    assert torch.allclose(ours, prior.denormalise(x.detach()), atol=1e-4)
    plain = ddim_sample(
        prior, noise, 3, PosteriorGuidance(renderer, [obs], GuidanceConfig(scale=0.0)), torch.Generator()
    )
    assert not torch.allclose(ours, plain, atol=1e-3)


@pytest.mark.parametrize("temperature", [1.0, 4.0])
def test_tweedie_step_is_the_posterior_score_step(temperature):
    """``tweedie``: ``x0' = x0 - (1 - ab) / sqrt(ab) * d(NLL / T)/dx_t``, NLL the exact sum over every observed ray
    ``||y - A||^2 / (2 sigma^2)``, re-implemented here."""
    prior, renderer, obs = _guidance_problem(5)
    x_t, t = torch.randn(2, *SHAPE, generator=torch.Generator().manual_seed(3)), 900
    cfg = GuidanceConfig(step_rule="tweedie", temperature=temperature, rays_per_step=10**6, max_noise_change=0.0)
    guided = prior.predict_x0(x_t, t, PosteriorGuidance(renderer, [obs], cfg)(prior, x_t, t, 0))

    x = x_t.clone().requires_grad_(True)
    x0 = prior.predict_x0(x, t, prior(x, t))
    nll = 0.0
    for zi in prior.denormalise(x0):
        pred = renderer.render_planes(renderer.planes(zi[None]), obs.rays)["rgb"]
        nll = nll + ((obs.target - pred) ** 2).sum() / (2 * obs.sigma**2)
    grad = torch.autograd.grad(nll, x)[0]
    ab = prior.alphas_cumprod[t]
    expected = -(1 - ab) / ab.sqrt() * grad / temperature
    step = guided - x0.detach()
    assert float(step.abs().max()) > 1e-4 / temperature  # not vanishingly small: the comparison means something
    assert torch.allclose(step, expected, rtol=1e-3, atol=1e-3 * float(expected.abs().max()))


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_every_sampler_runs_and_returns_latents_of_the_prior_shape(sampler):
    prior, renderer, obs = _guidance_problem(6)
    cfg = sampler_guidance(sampler, GuidanceConfig(rays_per_step=32, corrector_steps=1))
    assert (cfg.step_rule == "tweedie") == (sampler.startswith("tweedie") or sampler in ("annealed-langevin", "smc"))
    assert cfg.corrector_steps == (1 if sampler in ("tweedie-langevin", "annealed-langevin") else 0)
    if sampler in TEMPERATURE_ONE_SAMPLERS:
        assert cfg.max_noise_change == 0.0  # no trust region
    chain = ChainConfig(final_steps=4, likelihood_rays=16)
    z, history = sample_posterior(
        prior, renderer, [obs], 2, 3, cfg, torch.Generator().manual_seed(0), sampler=sampler, chain=chain
    )
    assert z.shape == (2, *SHAPE) and torch.isfinite(z).all() and z.abs().max() <= 1.0
    # one history entry per diffusion step, plus one per corrector step (not after the last DDIM step); the
    # predictor-corrector records its corrector and last-level steps only
    expected = {"tweedie-langevin": 3 + 2 * cfg.corrector_steps, "annealed-langevin": 2 * cfg.corrector_steps + 4}
    assert len(history) == expected.get(sampler, 3)
    if finetune_kind(sampler) == "ula":
        steps = []
        tuned = langevin_finetune(prior, renderer, z, [obs], 3, torch.Generator().manual_seed(1), history=steps)
        assert tuned.shape == z.shape and torch.isfinite(tuned).all() and not torch.equal(tuned, z)
        assert len(steps) == 3 and all(0.0 <= h["clipped"] <= 1.0 for h in steps)
    with pytest.raises(ValueError, match="unknown sampler"):
        sampler_guidance("annealed", cfg)


def test_ula_finetune_with_zero_prior_and_likelihood_weight_is_a_random_walk_of_the_right_size():
    """ULA noise at the target temperature: with ``max_drift`` 0 and ``T`` huge the likelihood vanishes, so the step
    is the prior drift plus ``sqrt(2 e)`` noise, ``e = delta (1 - ab_t) / 2``; a huge ``delta`` at a small drift clip
    shows the clip bounds the drift."""
    prior, renderer, obs = _guidance_problem(7)
    z = 0.1 * torch.randn(64, *SHAPE, generator=torch.Generator().manual_seed(0))
    delta, t = 0.1, 20
    e = 0.5 * delta * float(1 - prior.alphas_cumprod[t])
    one = langevin_finetune(prior, renderer, z, [obs], 1, torch.Generator(), 1e12, delta, t, max_drift=0.0)
    moved = (prior.normalise(one) - prior.normalise(z)).flatten()
    x, ab = prior.normalise(z), prior.alphas_cumprod[t]
    eps = ab.sqrt() * prior(x, t) + (1 - ab).sqrt() * x  # the noise implied by the v-prediction
    drift = -e * eps / float(1 - ab) ** 0.5
    assert float((moved - drift.flatten()).std()) == pytest.approx((2 * e) ** 0.5, rel=0.05)
    assert float((moved - drift.flatten()).mean().abs()) < 0.1 * (2 * e) ** 0.5


def test_oracle_gaussian_samples_cover_their_nominal_intervals():
    """Samples drawn from the true predictive distribution N(mu, s^2) of each pixel cover the truth (a draw from the
    same law) at the nominal rate within sampling error; samples 3x too narrow cover far less."""
    rng = np.random.default_rng(0)
    pixels, n = 20000, 200
    mu = rng.random((pixels, 3))
    s = 0.02 + 0.1 * rng.random((pixels, 3))
    truth = mu + s * rng.standard_normal((pixels, 3))
    samples = mu + s * rng.standard_normal((n, pixels, 3))
    for level in (0.5, 0.9):
        # the standard error of a coverage over 60000 values is < 0.003; N = 200 quantiles cost < 0.01
        assert U.sample_interval_coverage(samples, truth, level) == pytest.approx(level, abs=0.015)
    narrow = mu + (s / 3) * rng.standard_normal((n, pixels, 3))
    assert U.sample_interval_coverage(narrow, truth, 0.5) < 0.25
    assert U.sample_interval_coverage(narrow, truth, 0.9) < 0.6
    wide = mu + 3 * s * rng.standard_normal((n, pixels, 3))
    assert U.sample_interval_coverage(wide, truth, 0.5) > 0.9
    # a mask picks the object's pixels: narrow there, oracle elsewhere
    mask = np.zeros((pixels, 1), dtype=bool)
    mask[: pixels // 2] = True
    mixed = np.where(mask[None], narrow, samples)
    assert U.sample_interval_coverage(mixed, truth, 0.5, mask) < 0.25
    assert U.sample_interval_coverage(mixed, truth, 0.5, ~mask) == pytest.approx(0.5, abs=0.02)
    with pytest.raises(ValueError, match="level"):
        U.sample_interval_coverage(samples, truth, 1.0)


def test_rank_coverage_of_calibrated_samples_is_nominal_at_any_n():
    """With few samples the empirical-quantile interval of calibrated samples covers only about
    ``level (N - 1) / (N + 1)`` (0.54 at 90% with N = 4); the randomised rank's coverage is ``level`` at every N, is
    lower for too narrow samples, splits ties (a repeated sample equal to the truth) uniformly and scores samples that
    all miss the truth 0 at 50% (at 90% a truth beyond all N samples still has a chance, 1 - 0.05 (N + 1))."""
    rng = np.random.default_rng(3)
    pixels = 60000
    truth = rng.standard_normal(pixels)
    for n in (4, 16):
        samples = rng.standard_normal((n, pixels))
        for level in (0.5, 0.9):
            # the standard error of a coverage over 60000 values is < 0.003
            assert U.sample_rank_coverage(samples, truth, level) == pytest.approx(level, abs=0.01)
            expected = level * (n - 1) / (n + 1)
            assert U.sample_interval_coverage(samples, truth, level) == pytest.approx(expected, abs=0.02)
        narrow = samples / 3
        # a truth beyond every sample has u in [0, 1 / (N + 1)]: covered at 90% with probability 0.75 (N = 4) or 0.15
        # (N = 16; 0.52 over all), so the rank coverage resolves narrowness well only with many samples
        assert U.sample_rank_coverage(narrow, truth, 0.9) < (0.85 if n == 4 else 0.6)
    point = np.broadcast_to(truth, (4, pixels))  # every sample equals the truth: ranks tie, u uniform
    assert U.sample_rank_coverage(point, truth, 0.5) == pytest.approx(0.5, abs=0.01)
    assert U.sample_rank_coverage(point + 1.0, truth, 0.5) == 0.0
    assert U.sample_rank_coverage(point + 1.0, truth, 0.9) == pytest.approx(0.75, abs=0.01)
    mask = np.zeros(pixels, dtype=bool)
    mask[: pixels // 2] = True
    mixed = np.where(mask[None], point + 1.0, rng.standard_normal((4, pixels)))
    assert U.sample_rank_coverage(mixed, truth, 0.5, mask) == 0.0
    assert U.sample_rank_coverage(mixed, truth, 0.5, ~mask) == pytest.approx(0.5, abs=0.015)
    with pytest.raises(ValueError, match="level"):
        U.sample_rank_coverage(samples, truth, 0.0)


def test_predictive_mixture_coverage_of_an_oracle_is_nominal():
    """Samples that all sit at the mean, convolved with the true noise, are the exact predictive N(mu, s^2): its
    intervals cover draws of the truth at the nominal rate; the samples alone (zero width) cover nothing, and a
    noise 3x too small covers far less."""
    rng = np.random.default_rng(1)
    pixels, n, noise = 20000, 4, 0.05
    mu = rng.random((pixels, 3))
    truth = mu + noise * rng.standard_normal((pixels, 3))
    samples = np.broadcast_to(mu, (n, pixels, 3))
    for level in (0.5, 0.9):
        (covered,) = U.mixture_interval_coverage(samples, truth, noise, (level,))
        assert covered == pytest.approx(level, abs=0.01)
        assert U.sample_interval_coverage(samples, truth, level) == 0.0
    both = U.mixture_interval_coverage(samples, truth, noise)  # (0.5, 0.9) in one bisection
    assert both == pytest.approx((0.5, 0.9), abs=0.01)
    assert U.mixture_interval_coverage(samples, truth, noise / 3, (0.5,))[0] < 0.25
    mask = np.zeros((pixels, 1), dtype=bool)
    mask[:100] = True
    assert U.mixture_interval_coverage(samples, truth, noise, (0.9,), mask)[0] == pytest.approx(0.9, abs=0.06)
    with pytest.raises(ValueError, match="noise_std"):
        U.mixture_interval_coverage(samples, truth, 0.0)
    with pytest.raises(ValueError, match="levels"):
        U.mixture_interval_coverage(samples, truth, noise, (1.0,))


def test_student_t_predictive_against_scipy():
    """The Student-t kernel, against scipy: an oracle (truth drawn from the t predictive itself) covers at the
    nominal rate and its mixture NLL is scipy's t log density; on a random mixture the coverage is the fraction of
    truths inside intervals found by brentq on scipy's t CDF; a Gaussian of the same 90% width over-covers at 50%
    on t-distributed errors, which is what the heavier kernel is for."""
    from scipy.optimize import brentq
    from scipy.stats import norm
    from scipy.stats import t as student_t

    rng = np.random.default_rng(2)
    pixels, n, scale, dof = 20000, 3, 0.05, 3.0
    mu = rng.random(pixels)
    truth = mu + scale * student_t.rvs(dof, size=pixels, random_state=rng)
    samples = np.broadcast_to(mu, (n, pixels))
    assert U.mixture_interval_coverage(samples, truth, scale, dof=dof) == pytest.approx((0.5, 0.9), abs=0.01)
    assert U.mixture_nll(samples, truth, scale, dof) == pytest.approx(
        -np.mean(student_t.logpdf((truth - mu) / scale, dof) - np.log(scale)), rel=1e-9
    )
    same90 = scale * student_t.ppf(0.95, dof) / norm.ppf(0.95)  # the Gaussian with the t's 90% interval
    c50, c90 = U.mixture_interval_coverage(samples, truth, same90)
    assert c90 == pytest.approx(0.9, abs=0.01) and c50 > 0.55
    # a mixture of 4 t components per element: brentq on the CDF for each interval end
    mix = rng.normal(0, 0.1, size=(4, 40))
    y = rng.normal(0, 0.15, size=40)
    pit = U.mixture_pit(mix, y, 0.07, dof=2.0)
    inside = {0.5: [], 0.9: []}
    for j in range(40):

        def cdf(v: float, j: int = j) -> float:
            return float(np.mean(student_t.cdf((v - mix[:, j]) / 0.07, 2.0)))

        assert pit[j] == pytest.approx(cdf(y[j]), abs=1e-12)
        for level in inside:
            lo = brentq(lambda v, q=(1 - level) / 2: cdf(v) - q, -50, 50, xtol=1e-12)
            hi = brentq(lambda v, q=(1 + level) / 2: cdf(v) - q, -50, 50, xtol=1e-12)
            inside[level].append(lo <= y[j] <= hi)
    assert U.mixture_interval_coverage(mix, y, 0.07, dof=2.0) == tuple(float(np.mean(inside[lv])) for lv in (0.5, 0.9))
    with pytest.raises(ValueError, match="dof"):
        U.mixture_interval_coverage(mix, y, 0.07, dof=0.0)
    # a scale that grows with the samples' spread: per element sqrt(s^2 + g^2 Var_k), the same as a scale array
    scale = np.sqrt(0.07**2 + 4.0 * mix.var(axis=0))
    assert U.mixture_pit(mix, y, 0.07, dof=2.0, std_gain=2.0) == pytest.approx(
        np.mean(student_t.cdf((y - mix) / scale, 2.0), axis=0), abs=1e-12
    )
    with pytest.raises(ValueError, match="std_gain"):
        U.mixture_pit(mix, y, 0.07, std_gain=-1.0)


def test_nll_has_no_floor_that_decides_it():
    truth = np.zeros(100)
    # certain and wrong: a huge NLL (a variance floor of 1e-3 would have given ~ 4.7)
    assert U.gaussian_nll(truth, truth + 0.1, np.zeros(100)) > 1e6
    # the oracle scores the Gaussian's entropy 0.5 log(2 pi e s^2) on average
    rng = np.random.default_rng(1)
    t = rng.normal(0.0, 0.05, 200000)
    expected = 0.5 * np.log(2 * np.pi * np.e * 0.05**2)
    assert U.gaussian_nll(t, np.zeros_like(t), np.full_like(t, 0.05)) == pytest.approx(expected, abs=0.01)


def test_normalised_ause_is_ilg_et_al():
    """Ilg et al.: both sparsification curves divided by the full-set error, so the area is invariant to the error's
    scale; re-implemented on the fractions 0, 0.01, ..., 0.99 of removed pixels."""
    rng = np.random.default_rng(2)
    err = rng.random(5000)
    unc = err + 0.5 * rng.random(5000)
    assert U.ause_normalised(err, err) == pytest.approx(0.0, abs=1e-12)
    value = U.ause_normalised(err, unc)
    assert value > 0 and U.ause_normalised(10 * err, unc) == pytest.approx(value)

    fractions = np.linspace(0, 1, 100, endpoint=False)

    def curve(order):
        kept = err[np.argsort(-order, kind="stable")]
        return np.array([np.sqrt(np.mean(kept[int(round(f * len(kept))) :] ** 2)) for f in fractions])

    full = np.sqrt(np.mean(err**2))
    diff = (curve(unc) - curve(err)) / full
    reference = float(np.sum((diff[1:] + diff[:-1]) / 2 * np.diff(fractions)))
    assert value == pytest.approx(reference, rel=1e-9)


def test_ssim_is_the_11px_gaussian_of_wang_et_al():
    """ns-eval's SSIM (torchmetrics) against scikit-image configured as Wang et al. 2004 (11-px Gaussian window,
    sigma 1.5, population covariance), not its default 7-px uniform window."""
    from scipy.ndimage import gaussian_filter
    from skimage.metrics import structural_similarity

    rng = np.random.default_rng(3)
    truth = gaussian_filter(rng.random((2, 32, 32, 3)), (0, 2, 2, 0))
    truth = ((truth - truth.min()) / (truth.max() - truth.min())).astype(np.float32)  # smooth images in [0, 1]
    pred = np.clip(truth + 0.05 * rng.standard_normal(truth.shape), 0, 1).astype(np.float32)
    ours = ssim(pred, truth)
    wang = [
        structural_similarity(
            a, b, data_range=1.0, channel_axis=-1, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
        )
        for a, b in zip(pred, truth, strict=True)
    ]
    box7 = [structural_similarity(a, b, data_range=1.0, channel_axis=-1) for a, b in zip(pred, truth, strict=True)]
    # torchmetrics pads and crops the border differently from scikit-image: ~0.005 on 32^2 images
    assert ours == pytest.approx(float(np.mean(wang)), abs=0.01)
    assert abs(ours - float(np.mean(box7))) > 0.03  # the 7-px uniform window gives another number
    assert ssim(torch.from_numpy(truth[0]), torch.from_numpy(truth[0])) == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(ValueError, match="11 px"):
        ssim(truth[:, :8, :8], truth[:, :8, :8])


def test_device_option_and_baseline_names(capsys):
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(None).type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(DeviceError, match="unknown device"):
        resolve_device("gpu0")
    assert canonical_baseline("map") == "max-likelihood" and canonical_baseline("nerf") == "nerf"
    with pytest.raises(ValueError, match="unknown baseline"):
        canonical_baseline("mle")
    if not torch.cuda.is_available():
        from prob3d_plugins.scripts.posterior import main as posterior

        with pytest.raises(DeviceError, match="CUDA is not available"):
            resolve_device("cuda")
        args = [
            "--load-config",
            "missing.yml",
            "--prior",
            "p",
            "--scene",
            "1",
            "--observe",
            "views:k=1",
            "--device",
            "cuda",
        ]
        assert posterior(args) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("prob3d-posterior: error:") and "CUDA is not available" in err and "\n" not in err
    from prob3d_plugins.scripts.posterior import main as posterior

    base = ["--load-config", "missing.yml", "--prior", "p", "--scene", "1", "--observe", "views:k=1", "--device", "cpu"]
    for extra, message in [
        (["--temperature", "0"], "--temperature"),
        (["--ula-timestep", "1000"], "--ula-timestep"),
        (["--baselines", "mle"], "unknown baselines"),
    ]:
        assert posterior([*base, *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("prob3d-posterior: error:") and message in err and "\n" not in err, err


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_posterior_std_is_below_the_prior_std_on_the_observed_view(sampler):
    """Every sampler's samples agree more than the prior's (same initial noise) where the observation is. A toy
    problem: the tiny trained collection's 60-step auto-decoder renders empty space (accumulation 0) for every
    latent, so its std is 0 with or without observations; here D1's weights are scaled x5 so the render depends on
    the latent (std ~0.05 between prior samples)."""
    from test_triplane_components import _camera, _observation, _renderer

    from prob3d_plugins.triplane.guidance import finetune_latent, render_views
    from prob3d_plugins.triplane.latent_prior import LatentPrior, prior_preset

    torch.manual_seed(8)
    prior = LatentPrior(prior_preset("tiny", SHAPE)).eval().requires_grad_(False)
    renderer = _renderer().requires_grad_(False)
    with torch.no_grad():
        for param in renderer.d1.parameters():
            param.mul_(5.0)
    obs = _observation(renderer, 0.8 * torch.tanh(torch.randn(SHAPE)))

    def std(latents) -> float:
        rgb = torch.stack([render_views(renderer, z, _camera())["rgb"] for z in latents])
        return float(rgb.std(0, unbiased=False).mean())

    _, noise = initial_noise(prior, 6, torch.Generator().manual_seed(1))
    unconditional = prior.sample(6, steps=6, noise=noise)
    cfg = sampler_guidance(sampler, GuidanceConfig(corrector_steps=2))
    latents, _ = sample_posterior(
        prior, renderer, [obs], 6, 6, cfg, torch.Generator().manual_seed(1), sampler=sampler, chain=ChainConfig()
    )
    if finetune_kind(sampler) == "adam":
        latents = torch.stack([finetune_latent(renderer, z, [obs], 20, 1e-2, prior) for z in latents])
    elif finetune_kind(sampler) == "ula":
        latents = langevin_finetune(prior, renderer, latents, [obs], 20, torch.Generator().manual_seed(2))
    assert std(unconditional) > 0.03  # the prior's samples do differ at this view
    assert std(latents) < 0.9 * std(unconditional)


# ---- on the tiny trained collection of tests/test_triplane_pipeline.py ---------------------------------------------


@pytest.fixture(scope="module")
def trained(run, prior_path):  # noqa: F811
    from prob3d_plugins.triplane.autodecoder import load_autodecoder
    from prob3d_plugins.triplane.latent_prior import LatentPrior

    ad = load_autodecoder(run["config"])
    prior = LatentPrior.load(prior_path, expected_shape=tuple(ad.latents.shape[1:]))
    return ad, prior, instance_names(run["data"], "heldout")[0]


def test_query_views_are_disjoint_from_the_observed_views(trained):
    from prob3d_plugins.triplane.observations import parse_observation
    from prob3d_plugins.triplane.posterior_run import PosteriorSettings, run_posterior

    ad, prior, heldout = trained
    settings = PosteriorSettings(num_samples=2, steps=2, finetune_steps=0, baselines=("map",), progress=False)
    result = run_posterior(ad, prior, heldout, [parse_observation("views:k=4")], settings)
    captured = load_instance_views(ad.collection, heldout, "train")
    observed = {captured.names[i] for o in result.observations for i in o.view_indices}
    assert observed and result.query.names and not observed & set(result.query.names)
    observed_poses = captured.cameras.camera_to_worlds[sorted(result.observations[0].view_indices)]
    for pose in result.query.cameras.camera_to_worlds:
        assert (observed_poses - pose).abs().flatten(1).max(1).values.min() > 1e-3  # no query camera was observed
    assert set(result.baselines) == {"max-likelihood"}  # "map" is the alias
    for key in ("coverage50", "fg_coverage90", "depth_coverage50", "fg_nll", "ause_rmse_norm", "fg_spearman") + (
        "pred_coverage50",
        "depth_pred_coverage90",
    ):
        assert key in result.metrics, key
    assert result.metrics["device"] == "cpu" and result.metrics["sampler"] == DEFAULT_SAMPLER
    assert result.metrics["temperature"] == DEFAULT_TEMPERATURE


@pytest.mark.parametrize("sampler", ["tweedie-langevin", "tweedie-ula", "dps", "annealed-langevin", "smc"])
def test_run_posterior_with_each_langevin_sampler(trained, sampler):
    from prob3d_plugins.triplane.observations import parse_observation
    from prob3d_plugins.triplane.posterior_run import PosteriorSettings, run_posterior

    ad, prior, heldout = trained
    settings = PosteriorSettings(
        num_samples=2, steps=3, sampler=sampler, finetune_steps=2, baselines=(), progress=False, device="cpu"
    )
    settings.corrector_steps, settings.final_steps, settings.likelihood_rays = 1, 2, 64
    result = run_posterior(ad, prior, heldout, [parse_observation("views:k=1")], settings, query_views=1)
    assert result.latents.shape == (2, *ad.latents.shape[1:]) and result.renders["rgb"].shape[:2] == (2, 1)
    metrics = result.metrics
    if sampler in TEMPERATURE_ONE_SAMPLERS:
        assert metrics["max_noise_change"] == 0.0 and metrics["temperature"] == 1.0
        assert metrics["step_rule"] == ("dps" if sampler == "dps" else "tweedie")
        if sampler == "annealed-langevin":
            assert 0.0 <= metrics["langevin_acceptance"] <= 1.0 and metrics["langevin_step_size"] > 0
        if sampler == "smc":
            assert 0.0 < metrics["smc_min_ess"] <= 1.0 and 0.0 < metrics["smc_distinct"] <= 1.0
        if sampler != "dps":
            assert metrics["likelihood_rays"] == 64
        return
    assert metrics["sampler"] == sampler and metrics["step_rule"] == "tweedie"
    assert metrics["corrector_steps"] == (1 if sampler == "tweedie-langevin" else 0)
    assert metrics["finetune_steps"] == (2 if sampler == "tweedie-ula" else 0)
    assert ("finetune_clipped_fraction" in metrics) == (sampler == "tweedie-ula")
    assert 0.0 <= metrics["guidance_clipped_fraction"] <= 1.0
