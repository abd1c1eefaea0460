"""A posterior-sampling problem with a known answer (issue 32): a Gaussian latent prior whose exact v-prediction
stands in for the U-Net (on :class:`~.latent_prior.LatentPrior`'s own diffusers schedulers), a linear observation
``y = A z + N(0, s^2 I)``, and the closed-form Gaussian posterior. ``benchmarks/triplane_linear_gaussian.py``
scores every sampler on it; ``tests/test_posterior_linear_gaussian.py`` has its own copy (a test re-implements what
it checks)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from prob3d_plugins.triplane.latent_prior import LatentPrior, LatentPriorConfig
from prob3d_plugins.triplane.observations import Observation, ObservationSpec


class GaussianLatentPrior(LatentPrior):
    """``x0 ~ N(mu, diag(s2))`` in the prior's normalised space (latents ``z = latent_std x``); the network output is
    the exact v-prediction ``v = (sqrt(ab) x_t - E[x0 | x_t]) / sqrt(1 - ab)``, ``E[x0 | x_t] = mu + sqrt(ab) s2 /
    (ab s2 + 1 - ab) (x_t - sqrt(ab) mu)``."""

    def __init__(self, mu: torch.Tensor, s2: torch.Tensor, shape: tuple[int, int, int], latent_std: float) -> None:
        config = LatentPriorConfig(
            latent_shape=shape,
            block_out_channels=(8, 8),
            norm_num_groups=4,
            attention=False,
            latent_std=(latent_std,) * shape[0],
        )
        super().__init__(config)
        self.mu, self.s2 = mu.reshape(1, *shape), s2.reshape(1, *shape)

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


@dataclass
class LinearGaussianProblem:
    """The prior, renderer and observation, and the closed-form posterior of the latents (flattened)."""

    prior: GaussianLatentPrior
    """The prior."""
    renderer: LinearRenderer
    """The linear "renderer"."""
    observation: Observation
    """``y`` at the rows of ``A``."""
    mean: np.ndarray
    """``[D]`` posterior mean."""
    cov: np.ndarray
    """``[D, D]`` posterior covariance."""

    def moment_errors(self, samples: torch.Tensor) -> tuple[float, float]:
        """(max |C^-1/2 (mean_N - mean)|, max |C^-1/2 cov_N C^-1/2 - I|): O(1 / sqrt(N)) for exact samples."""
        x = samples.reshape(len(samples), -1).double().numpy()
        vals, vecs = np.linalg.eigh(self.cov)
        w = (x - self.mean) @ (vecs @ np.diag(vals**-0.5) @ vecs.T)
        return float(np.abs(w.mean(0)).max()), float(np.abs(np.cov(w.T) - np.eye(len(self.mean))).max())


def linear_gaussian_problem(
    seed: int = 0, shape: tuple[int, int, int] = (2, 2, 2), rays: int = 3, sigma: float = 0.1, latent_std: float = 0.1
) -> LinearGaussianProblem:
    """A random instance: prior means ``0.5 N(0, 1)`` and variances ``U(0.5, 1.5)`` in the normalised space,
    ``A = 0.5 N(0, 1)`` with ``rays`` rows, ``y`` from a latent drawn from the prior."""
    gen = torch.Generator().manual_seed(seed)
    dim = int(np.prod(shape))
    mu = 0.5 * torch.randn(dim, generator=gen)
    s2 = 0.5 + torch.rand(dim, generator=gen)
    prior = GaussianLatentPrior(mu, s2, shape, latent_std).eval().requires_grad_(False)
    a = 0.5 * torch.randn(rays, dim, generator=gen)
    z_true = latent_std * (mu + s2.sqrt() * torch.randn(dim, generator=gen))
    y = a @ z_true + sigma * torch.randn(rays, generator=gen)
    obs = Observation(
        ObservationSpec("views", sigma=sigma), a, y[:, None], "rgb", sigma, [0], torch.ones(1, 1, rays) > 0
    )
    m, p = latent_std * mu.double().numpy(), np.diag(latent_std**2 * s2.double().numpy())
    an, yn = a.double().numpy(), y.double().numpy()
    cov = np.linalg.inv(np.linalg.inv(p) + an.T @ an / sigma**2)
    mean = cov @ (np.linalg.solve(p, m) + an.T @ yn / sigma**2)
    return LinearGaussianProblem(prior, LinearRenderer(), obs, mean, cov)
