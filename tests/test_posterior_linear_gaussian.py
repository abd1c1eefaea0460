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
from prob3d_plugins.triplane.samplers import langevin_finetune, sample_posterior, sampler_guidance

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
