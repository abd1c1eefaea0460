"""The observation model's noise: what the auto-decoder cannot render, estimated from its own residuals on its
*training* instances (issue 32 item 1).

For every training instance ``s`` (its auto-decoded latent ``z_s``) a seeded random subset of the pixels of its
training views is rendered, and the per-channel RMS of ``render(z_s) - y`` is the noise ``sigma_c`` of a Gaussian
likelihood ``y_c ~ N(render_c(z), sigma_c^2)`` (the maximum-likelihood estimate of a homoscedastic noise); the
z-depth noise is the RMS on the surface pixels (true depth > 0). No held-out instance takes part. The estimate is
saved as :data:`NOISE_FILE` beside the run's ``config.yml`` (with the checkpoint step it was made from, so a
further-trained run gets a new one) and is the default likelihood sigma of every observation spec that gives no
``sigma=`` and the noise of the predictive distribution (:mod:`~prob3d_plugins.triplane.posterior_run`).

The object pixels' RMS (true alpha > 0.5) is saved too, for information: it is larger than the all-pixel noise,
since the white background is easy to render.

**Opacity-dependent noise** (``noise_model = "opacity"`` of the posterior settings): one std for every pixel is too
small on the object and too large on the background, so the variance is also modelled as a function of the opacity
``a`` the decoder *renders* at a pixel (its accumulation, known for any latent, so usable on held-out instances):
``sigma_c^2(a) = (1 - a) v0_c + a v1_c``, the variance of a pixel that is a mixture of background and surface. ``v0``
and ``v1`` are the least-squares fit of the squared residuals ``(render_c(z_s) - y_c)^2`` on ``[1 - a, a]`` over the
same training pixels (a moment estimate: unbiased when the mean squared residual is linear in ``a``), each at least
:data:`MIN_VARIANCE`. Saved as ``rgb_background`` (``sqrt(v0)``) and ``rgb_opaque`` (``sqrt(v1)``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional, Tuple

import torch

from prob3d_plugins.common.errors import DataError
from prob3d_plugins.common.files import atomic_write_json, read_json
from prob3d_plugins.triplane.autodecoder import AutoDecoder
from prob3d_plugins.triplane.dataparser import load_instance_views

NOISE_FILE = "decoder_noise.json"
"""File name of the saved estimate, beside the run's ``config.yml``."""
MIN_VARIANCE = 1e-6
"""Floor of the opacity-dependent variances ``v0``, ``v1`` (a fit may go negative where a bin is nearly exact)."""
ESTIMATE_VERSION = 2
"""Version of the saved estimate's fields (2: the opacity-dependent noise added); older files are re-estimated."""


@dataclass(frozen=True)
class DecoderNoise:
    """The auto-decoder's residual noise on its training instances."""

    rgb: Tuple[float, float, float]
    """Per-channel RMS RGB residual over the sampled pixels (the likelihood's sigma per channel)."""
    depth: float
    """RMS z-depth residual on the sampled surface pixels (scene units; NaN if none)."""
    rgb_object: Tuple[float, float, float]
    """Per-channel RMS RGB residual on the sampled object pixels (true alpha > 0.5), for information."""
    instances: int
    """Training instances used."""
    rays: int
    """Pixels rendered in all."""
    seed: int
    """Seed of the pixel choice."""
    step: int
    """Checkpoint step of the auto-decoder it was estimated from."""
    rgb_background: Tuple[float, float, float] = (float("nan"),) * 3
    """Per-channel std of the opacity-dependent noise at rendered opacity 0 (``sqrt(v0)``, module docstring)."""
    rgb_opaque: Tuple[float, float, float] = (float("nan"),) * 3
    """Per-channel std of the opacity-dependent noise at rendered opacity 1 (``sqrt(v1)``)."""

    @property
    def has_opacity_noise(self) -> bool:
        """Whether the opacity-dependent noise was estimated."""
        return all(math.isfinite(v) for v in (*self.rgb_background, *self.rgb_opaque))

    def opacity_variances(self) -> torch.Tensor:
        """``[2, 3]`` the variances ``(v0, v1)`` per channel of the opacity-dependent noise."""
        if not self.has_opacity_noise:
            raise DataError("this decoder-noise estimate has no opacity-dependent noise; re-estimate it")
        return torch.tensor([self.rgb_background, self.rgb_opaque], dtype=torch.float32).square()

    def rgb_variance(self, accumulation: torch.Tensor) -> torch.Tensor:
        """``[..., 3]`` the opacity-dependent RGB variance ``(1 - a) v0 + a v1`` at rendered opacities
        ``accumulation [...]``."""
        return opacity_variance(accumulation, self.opacity_variances().to(accumulation.device))

    @property
    def rgb_rms(self) -> float:
        """One RGB std: the RMS over the channels (the predictive noise of a pixel's channels)."""
        return math.sqrt(sum(v * v for v in self.rgb) / 3)


def opacity_variance(accumulation: torch.Tensor, variances: torch.Tensor) -> torch.Tensor:
    """``[..., C]`` the variance ``(1 - a) v0 + a v1`` of the opacity-dependent noise at opacities
    ``accumulation [...]`` (clamped to [0, 1]); ``variances [2, C]`` holds ``(v0, v1)``."""
    a = accumulation.clamp(0.0, 1.0)[..., None]
    return (1.0 - a) * variances[0] + a * variances[1]


def fit_opacity_variances(accumulation: torch.Tensor, squared: torch.Tensor) -> torch.Tensor:
    """``[2, C]`` the least-squares ``(v0, v1)`` of ``squared [R, C] ~ (1 - a) v0 + a v1`` (``accumulation [R]``),
    each at least :data:`MIN_VARIANCE`. Solved per channel from the 2 x 2 normal equations; when they are singular
    (every pixel at one opacity), both get the mean squared residual."""
    a = accumulation.double().clamp(0.0, 1.0)
    design = torch.stack([1.0 - a, a], -1)  # [R, 2]
    gram = design.T @ design
    rhs = design.T @ squared.double()  # [2, C]
    if float(torch.linalg.det(gram)) <= 1e-12 * float(gram.trace()) ** 2:
        return squared.double().mean(0).clamp_min(MIN_VARIANCE).expand(2, -1).float().clone()
    fit = torch.linalg.solve(gram, rhs)
    v0, v1, floor = fit[0], fit[1], MIN_VARIANCE
    # a negative end point: that one at the floor, the other refitted alone (the constrained least squares)
    v1_given_floor = (rhs[1] - gram[1, 0] * floor) / gram[1, 1]
    v0_given_floor = (rhs[0] - gram[0, 1] * floor) / gram[0, 0]
    low0, low1 = v0 < floor, v1 < floor
    fit = torch.stack(
        [torch.where(low0, floor, torch.where(low1, v0_given_floor, v0)), torch.where(low0, v1_given_floor, v1)]
    )
    fit[1] = torch.where(low1 & ~low0, torch.full_like(v1, floor), fit[1])
    return fit.clamp_min(MIN_VARIANCE).float()


def estimate_decoder_noise(
    ad: AutoDecoder, rays_per_instance: int = 1024, seed: int = 0, max_instances: Optional[int] = None
) -> DecoderNoise:
    """:class:`DecoderNoise` from ``rays_per_instance`` random pixels of each training instance's training views
    (the first ``max_instances`` instances; default all)."""
    renderer = ad.model.field
    device = next(renderer.parameters()).device
    gen = torch.Generator().manual_seed(seed)
    names = ad.scene_names[:max_instances] if max_instances is not None else ad.scene_names
    sums = {"rgb": torch.zeros(3, dtype=torch.float64), "obj": torch.zeros(3, dtype=torch.float64), "depth": 0.0}
    counts = {"rgb": 0, "obj": 0, "depth": 0}
    accumulations, squares = [], []
    with torch.no_grad():
        for s, name in enumerate(names):
            views = load_instance_views(ad.collection, name, "train")
            v, h, w = views.images.shape[:3]
            flat = torch.randperm(v * h * w, generator=gen)[:rays_per_instance]
            coords = torch.stack([flat // (h * w), (flat // w) % h, flat % w], -1)
            rays = views.cameras.generate_rays(camera_indices=coords[:, :1], coords=coords[:, 1:].float() + 0.5)
            rays = rays.to(device)
            planes = renderer.planes(ad.latents[s : s + 1].to(device))
            parts = [renderer.render_planes(planes, rays[j : j + 4096]) for j in range(0, len(flat), 4096)]
            rgb = torch.cat([p["rgb"] for p in parts]).cpu().double()
            depth = torch.cat([p["z_depth"] for p in parts]).cpu().double()[:, 0]
            accumulations.append(torch.cat([p["accumulation"] for p in parts]).cpu().double()[:, 0])
            idx = (coords[:, 0], coords[:, 1], coords[:, 2])
            sq = (rgb - views.images[idx].double()).square()
            squares.append(sq)
            sums["rgb"] += sq.sum(0)
            counts["rgb"] += len(sq)
            obj = views.alpha[idx] > 0.5
            sums["obj"] += sq[obj].sum(0)
            counts["obj"] += int(obj.sum())
            surface = views.depths[idx] > 0
            sums["depth"] += float((depth[surface] - views.depths[idx][surface].double()).square().sum())
            counts["depth"] += int(surface.sum())

    def rms(key: str) -> Tuple[float, ...]:
        total = sums[key]
        if counts[key] == 0:
            return tuple(float("nan") for _ in range(3)) if key != "depth" else (float("nan"),)
        if key == "depth":
            return (math.sqrt(total / counts[key]),)
        return tuple(float(v) for v in (total / counts[key]).sqrt())

    variances = fit_opacity_variances(torch.cat(accumulations), torch.cat(squares)).double().sqrt()
    return DecoderNoise(
        rgb=rms("rgb"),  # type: ignore[arg-type]
        depth=rms("depth")[0],
        rgb_object=rms("obj"),  # type: ignore[arg-type]
        instances=len(names),
        rays=counts["rgb"],
        seed=seed,
        step=ad.step,
        rgb_background=tuple(float(v) for v in variances[0]),  # type: ignore[arg-type]
        rgb_opaque=tuple(float(v) for v in variances[1]),  # type: ignore[arg-type]
    )


def noise_path(ad: AutoDecoder) -> Path:
    """Where a run's estimate is saved: :data:`NOISE_FILE` beside its ``config.yml``."""
    return Path(ad.config_path).parent / NOISE_FILE


def decoder_noise(ad: AutoDecoder, rays_per_instance: int = 1024, seed: int = 0) -> DecoderNoise:
    """The run's saved estimate if it was made from this checkpoint with these settings, else a new one
    (:func:`estimate_decoder_noise`), saved beside the run's config."""
    path = noise_path(ad)
    if path.is_file():
        data = read_json(path)
        if (
            data.get("step") == ad.step
            and data.get("seed") == seed
            and data.get("rays_per_instance") == rays_per_instance
            and data.get("version") == ESTIMATE_VERSION
        ):
            data.pop("rays_per_instance")
            data.pop("version")
            return DecoderNoise(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
    noise = estimate_decoder_noise(ad, rays_per_instance, seed)
    atomic_write_json(path, {**asdict(noise), "rays_per_instance": rays_per_instance, "version": ESTIMATE_VERSION})
    return noise
