"""The posterior samplers on a problem with a known answer (issue 32): a Gaussian latent prior whose exact
v-prediction stands in for the U-Net (the same diffusers schedulers as :class:`LatentPrior`), a linear observation
``y = A z + N(0, s^2 I)`` and the closed-form Gaussian posterior, re-implemented here in numpy. Each sampler that
targets ``p(z | y)`` at temperature 1 must match the posterior's mean and covariance within a Monte-Carlo tolerance;
DPS, biased by construction, must reproduce the prior at ``zeta = 0`` and move towards the data otherwise."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from prob3d_plugins.triplane.guidance import GuidanceConfig
from prob3d_plugins.triplane.latent_prior import LatentPrior, LatentPriorConfig
from prob3d_plugins.triplane.observations import Observation, ObservationSpec
from prob3d_plugins.triplane.samplers import (
    ChainConfig,
    ancestral_moments,
    chain_diagnostics,
    ddpm,
    langevin_finetune,
    mala_steps,
    sample_posterior,
    sampler_guidance,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SHAPE = (2, 2, 2)
DIM = 8
LATENT_STD = 0.1  # z = 0.1 x: the codes' clamp to (-1, 1) never acts
SIGMA = 0.1


class GaussianLatentPrior(LatentPrior):
    """``x0 ~ N(mu, diag(s2))`` in the prior's normalised space; the network output is the exact v-prediction
    ``v = (sqrt(ab) x_t - E[x0 | x_t]) / sqrt(1 - ab)`` with ``E[x0 | x_t] = mu + sqrt(ab) s2 / (ab s2 + 1 - ab)
    (x_t - sqrt(ab) mu)``."""

    def __init__(self, mu: torch.Tensor, s2: torch.Tensor) -> None:
        c = SHAPE[0]
        config = LatentPriorConfig(
            latent_shape=SHAPE,
            block_out_channels=(8, 8),
            norm_num_groups=4,
            attention=False,
            latent_std=(LATENT_STD,) * c,
        )
        super().__init__(config)
        self.mu, self.s2 = mu.reshape(1, *SHAPE), s2.reshape(1, *SHAPE)

    def forward(self, x_t: torch.Tensor, t) -> torch.Tensor:
        ab = self.alphas_cumprod[int(torch.as_tensor(t).reshape(-1)[0])]
        x0 = self.mu + ab.sqrt() * self.s2 / (ab * self.s2 + 1 - ab) * (x_t - ab.sqrt() * self.mu)
        return (ab.sqrt() * x_t - x0) / (1 - ab).sqrt()


class LinearRenderer(torch.nn.Module):
    """``render(z) = A z`` at "rays" that are the rows of ``A`` (one channel)."""

    def planes(self, z: torch.Tensor) -> torch.Tensor:
        return z.reshape(z.shape[0], -1)

    def render_planes(self, planes: torch.Tensor, rays: torch.Tensor) -> dict:
        return {"rgb": (rays @ planes[0])[:, None]}


def linear_gaussian_problem(seed: int = 0):
    """(prior, renderer, observation, posterior mean [D], posterior covariance [D, D]) in the latent space z."""
    gen = torch.Generator().manual_seed(seed)
    mu = 0.5 * torch.randn(DIM, generator=gen)
    s2 = 0.5 + torch.rand(DIM, generator=gen)  # prior variances 0.5-1.5 in the normalised space
    prior = GaussianLatentPrior(mu, s2).eval().requires_grad_(False)
    a = 0.5 * torch.randn(3, DIM, generator=gen)
    z_true = LATENT_STD * (mu + s2.sqrt() * torch.randn(DIM, generator=gen))
    y = a @ z_true + SIGMA * torch.randn(3, generator=gen)
    obs = Observation(ObservationSpec("views", sigma=SIGMA), a, y[:, None], "rgb", SIGMA, [0], torch.ones(1, 1, 3) > 0)
    # the closed form, in float64: prior N(m, P) on z, likelihood N(y; A z, s^2 I)
    m, p = LATENT_STD * mu.double().numpy(), np.diag(LATENT_STD**2 * s2.double().numpy())
    an, yn = a.double().numpy(), y.double().numpy()
    precision = np.linalg.inv(p) + an.T @ an / SIGMA**2
    cov = np.linalg.inv(precision)
    mean = cov @ (np.linalg.solve(p, m) + an.T @ yn / SIGMA**2)
    return prior, LinearRenderer(), obs, mean, cov


def moment_errors(samples: torch.Tensor, mean: np.ndarray, cov: np.ndarray) -> tuple[float, float]:
    """The samples' mean and covariance against the closed form, whitened by the posterior covariance ``C``:
    (max |C^-1/2 (mean_N - mean)|, max |C^-1/2 cov_N C^-1/2 - I|); for exact samples these are O(1 / sqrt(N))."""
    x = samples.reshape(len(samples), -1).double().numpy()
    vals, vecs = np.linalg.eigh(cov)
    white = vecs @ np.diag(vals**-0.5) @ vecs.T
    w = (x - mean) @ white
    return float(np.abs(w.mean(0)).max()), float(np.abs(np.cov(w.T) - np.eye(DIM)).max())


def tolerance(n: int) -> tuple[float, float]:
    """Monte-Carlo tolerances of :func:`moment_errors` for ``n`` independent samples: 4.5 standard errors of a
    whitened mean (1 / sqrt(n)) and of a whitened variance (sqrt(2 / n)), taken over 8 means and 36 covariance
    entries."""
    return 4.5 / np.sqrt(n), 4.5 * np.sqrt(2.0 / n)


N = 600


def _tweedie_ula(prior, renderer, obs, steps: int, generator_seed: int = 0) -> torch.Tensor:
    cfg = sampler_guidance("tweedie-ula", GuidanceConfig(rays_per_step=10**6, max_noise_change=0.0))
    start, _ = sample_posterior(prior, renderer, [obs], N, 20, cfg, torch.Generator().manual_seed(generator_seed))
    # e = delta (1 - ab_t) / 2 = 0.01 at t = 20: ULA's own bias is e P / 2 < 2.5% here
    delta = 0.02 / float(1 - prior.alphas_cumprod[20])
    return langevin_finetune(
        prior, renderer, start, [obs], steps, torch.Generator().manual_seed(1), 1.0, delta, 20, 10**6, max_drift=0.0
    )


def test_tweedie_ula_matches_the_closed_form_posterior():
    """``tweedie-ula`` with enough steps samples the posterior. With the prior score taken from the v-prediction as
    if it were a noise prediction (the bug of issue 32) the stationary law is another Gaussian: this test failed."""
    prior, renderer, obs, mean, cov = linear_gaussian_problem()
    samples = _tweedie_ula(prior, renderer, obs, 400)
    err_mean, err_cov = moment_errors(samples, mean, cov)
    tol_mean, tol_cov = tolerance(N)
    assert err_mean < tol_mean and err_cov < tol_cov, (err_mean, err_cov)


def _run(sampler: str, n: int, steps: int, seed: int = 0, **chain) -> tuple[torch.Tensor, list, tuple]:
    prior, renderer, obs, mean, cov = linear_gaussian_problem()
    corrector_steps, zeta = chain.pop("corrector_steps", 2), chain.pop("zeta", 0.3)
    cfg = sampler_guidance(sampler, GuidanceConfig(rays_per_step=10**6, corrector_steps=corrector_steps, scale=zeta))
    z, history = sample_posterior(
        prior, renderer, [obs], n, steps, cfg, torch.Generator().manual_seed(seed), sampler=sampler,
        chain=ChainConfig(**chain),
    )  # fmt: skip
    return z, history, (prior, obs, mean, cov)


@pytest.mark.parametrize("guided_predictor", [True, False])
def test_annealed_langevin_matches_the_closed_form_posterior_and_reports_its_acceptance(guided_predictor):
    """The predictor-corrector sampler with its Metropolis-adjusted last level samples the posterior, with the guided
    predictor or the prior's; its diagnostics say how: the kept steps' acceptance is near the 0.574 it adapts to, and
    the corrector accepted on the way."""
    z, history, (_, _, mean, cov) = _run("annealed-langevin", N, 20, final_steps=60, guided_predictor=guided_predictor)
    err_mean, err_cov = moment_errors(z, mean, cov)
    tol_mean, tol_cov = tolerance(N)
    assert err_mean < tol_mean and err_cov < tol_cov, (err_mean, err_cov)
    diag = chain_diagnostics("annealed-langevin", history, N, z)
    assert 0.4 < diag["langevin_acceptance"] < 0.75 and diag["langevin_step_size"] > 0
    assert 0.0 < diag["corrector_acceptance"] <= 1.0
    # the predictor alone (no corrector, no last level) is biased: the check above can fail
    z0, _, _ = _run("annealed-langevin", N, 20, final_steps=0, corrector_steps=0)
    assert max(a / b for a, b in zip(moment_errors(z0, mean, cov), (tol_mean, tol_cov), strict=True)) > 1


def test_smc_matches_the_closed_form_posterior():
    """SMC with the DPS twist, corrected by its weights. Resampling leaves fewer distinct particles than N, so the
    tolerance is that of N / 2 independent samples. 100 DDPM steps: with 50 the prior chain's own error (the
    ancestral step's fixed variance) is already about the tolerance."""
    n = 1000
    z, history, (_, _, mean, cov) = _run("smc", n, 100)
    err_mean, err_cov = moment_errors(z, mean, cov)
    tol_mean, tol_cov = tolerance(n // 2)
    assert err_mean < tol_mean and err_cov < tol_cov, (err_mean, err_cov)
    diag = chain_diagnostics("smc", history, n, z)
    assert 0.0 < diag["smc_min_ess"] <= 1.0 and diag["smc_final_ess"] < 0.99 and 0.3 < diag["smc_distinct"] < 1.0


def test_dps_reproduces_the_prior_at_zeta_zero_and_moves_towards_the_data():
    """DPS is biased by construction (its step is a fixed ``zeta`` on the residual norm, not the posterior score),
    so it is not held to the posterior's moments. It must: (1) at ``zeta = 0`` be the prior's own ancestral sampler,
    reproducing the prior's mean and covariance; (2) at the paper's ``zeta`` (0.3) fit the data better than the prior
    (the residual of the samples' mean) and be narrower than the prior along the observed directions ``A``."""
    prior_z, _, (prior, obs, _, _) = _run("dps", N, 100, zeta=0.0)
    m = LATENT_STD * prior.mu.reshape(-1).double().numpy()
    p = np.diag(LATENT_STD**2 * prior.s2.reshape(-1).double().numpy())
    err_mean, err_cov = moment_errors(prior_z, m, p)
    tol_mean, tol_cov = tolerance(N)
    assert err_mean < tol_mean and err_cov < tol_cov, (err_mean, err_cov)
    z, _, _ = _run("dps", N, 100, zeta=0.3)
    a, y = obs.rays.double().numpy(), obs.target[:, 0].double().numpy()
    x = z.reshape(N, -1).double().numpy()
    assert np.linalg.norm(a @ x.mean(0) - y) < 0.5 * np.linalg.norm(a @ m - y)
    assert np.trace(a @ np.cov(x.T) @ a.T) < 0.5 * np.trace(a @ p @ a.T)


def test_ancestral_moments_are_diffusers_ddpm_step():
    """:func:`ancestral_moments` against ``DDPMScheduler.step`` (same noise drawn from the same generator seed)."""
    prior, _, _, _, _ = linear_gaussian_problem()
    sched = ddpm(prior, 10)
    x = torch.randn(5, *SHAPE, generator=torch.Generator().manual_seed(3))
    for t in (int(sched.timesteps[0]), int(sched.timesteps[5]), 0):
        out = prior(x, t)
        mean, var = ancestral_moments(prior, sched, x, t, out)
        stepped = sched.step(out, t, x, generator=torch.Generator().manual_seed(4)).prev_sample
        noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(4)) if t > 0 else 0.0
        assert torch.allclose(stepped, mean + var**0.5 * noise, atol=1e-5)
        assert (var > 0) == (t > 0)


def test_mala_leaves_a_gaussian_invariant_and_ula_does_not_at_a_large_step():
    """:func:`mala_steps` on ``N(0, 1)`` in 8 dimensions at a step of 1.5 (far past ULA's stable range for this
    target): the Metropolis test keeps the variance at 1, unadjusted Langevin inflates it (stationary variance
    ``1 / (1 - e / 2)`` = 4)."""

    def terms(x):
        return -x, torch.zeros(len(x)), torch.zeros_like(x)

    start = torch.randn(4000, 8, generator=torch.Generator().manual_seed(0))
    kept, _ = mala_steps(start, terms, 40, 1.5, torch.Generator().manual_seed(1))
    assert float(kept.var()) == pytest.approx(1.0, rel=0.06)
    wild, _ = mala_steps(start, terms, 40, 1.5, torch.Generator().manual_seed(1), metropolis=False)
    assert float(wild.var()) > 2.0


def test_the_settings_make_the_chain_and_dps_scale():
    """Every temperature-1 option of the one settings class reaches the sampler's configuration."""
    from prob3d_plugins.triplane.posterior_run import PosteriorSettings

    st = PosteriorSettings(
        likelihood_rays=7, final_steps=3, score_timestep=5, metropolis=False, target_accept=0.3,
        guided_predictor=False, smc_proposal_scale=0.2, ess_threshold=0.25, dps_scale=0.4, sampler="dps",
    )  # fmt: skip
    assert st.chain == ChainConfig(7, 3, 5, False, 0.3, False, 0.2, 0.25)
    assert st.guidance.scale == 0.4 and PosteriorSettings(sampler="guided").guidance.scale == st.guidance_scale
    assert sampler_guidance("dps", st.guidance).max_noise_change == 0.0
