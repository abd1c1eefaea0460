"""Observation specs of posterior sampling and the observed rays they select from a held-out instance.

Grammar: ``KIND:key=value,key=value`` (keys in any order), one spec per ``--observe``; several specs combine (their
likelihoods add). Views are taken from the instance's *training* capture in order (view 0, 1, ...); novel-view
evaluation uses its *evaluation* capture, which no observation ever touches.

===========  ==========================================  =====================================================
kind         keys (defaults)                             observed
===========  ==========================================  =====================================================
``views``    ``k`` (1), ``sigma`` (0.05)                 every pixel's RGB of the first ``k`` views
``pixels``   ``frac`` (required), ``views`` (1),         a random fraction ``frac`` of the pixels (RGB) of each
             ``sigma`` (0.05)                            of the first ``views`` views
``depth``    ``n`` (required), ``views`` (1),            ``n`` random surface points (z-depth) from the first
             ``sigma`` (0.02)                            ``views`` views (pixels with depth > 0)
``noisy``    ``sigma`` (required), ``k`` (1),            the first ``k`` views with i.i.d. N(0, sigma^2) noise
             ``sigma_lik`` (= ``sigma``)                 added to RGB (not clipped)
===========  ==========================================  =====================================================

``sigma`` is the standard deviation of that observation's Gaussian likelihood (for ``noisy`` the noise level added).
A spec that gives none gets the auto-decoder's own noise when :func:`build_observation` is handed it
(:mod:`~prob3d_plugins.triplane.decoder_noise`: per channel, estimated on the training instances; for ``noisy``
the likelihood's std is then ``sqrt(sigma^2 + decoder^2)`` per channel unless ``sigma_lik`` is given), else the
defaults in the table. Every bad value is an :class:`ObservationError` with a one-line message.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Dict, Literal, Optional, Tuple, Union, get_args

import torch
from nerfstudio.cameras.rays import RayBundle

from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.triplane.dataparser import InstanceViews

if TYPE_CHECKING:
    from prob3d_plugins.triplane.decoder_noise import DecoderNoise

KINDS = ("views", "pixels", "depth", "noisy")
"""Observation kinds."""
_KEYS = {
    "views": {"k": int, "sigma": float},
    "pixels": {"frac": float, "views": int, "sigma": float},
    "depth": {"n": int, "views": int, "sigma": float},
    "noisy": {"sigma": float, "k": int, "sigma_lik": float},
}
_REQUIRED = {"views": (), "pixels": ("frac",), "depth": ("n",), "noisy": ("sigma",)}


class ObservationError(Prob3dError, ValueError):
    """A malformed observation spec or one that asks for more than the instance has."""


@dataclass(frozen=True)
class ObservationSpec:
    """One parsed ``--observe`` spec."""

    kind: Literal["views", "pixels", "depth", "noisy"]
    """Observation kind."""
    views: int = 1
    """Number of views used (``k`` for views/noisy)."""
    frac: float = 1.0
    """Fraction of each view's pixels (pixels)."""
    n: int = 0
    """Number of depth points (depth)."""
    noise: float = 0.0
    """Std of the added image noise (noisy)."""
    sigma: float = 0.05
    """Std of the Gaussian likelihood (the kind's default when the spec gives none)."""
    text: str = ""
    """The spec as given."""
    sigma_given: bool = field(default=False, compare=False)
    """Whether the spec set the likelihood's std (``sigma=``; ``sigma_lik=`` for ``noisy``); if not,
    :func:`build_observation` uses the auto-decoder's noise when it has it."""

    @property
    def label(self) -> str:
        """Short name for tables and folders."""
        return {
            "views": f"views_k{self.views}",
            "pixels": f"pixels_{self.frac:g}_v{self.views}",
            "depth": f"depth_n{self.n}_v{self.views}",
            "noisy": f"noisy_s{self.noise:g}_k{self.views}",
        }[self.kind]


def parse_observation(text: str) -> ObservationSpec:
    """Parse ``KIND:key=value,...`` (see the module docstring)."""
    kind, _, rest = text.strip().partition(":")
    if kind not in KINDS:
        raise ObservationError(f"observation {text!r}: unknown kind {kind!r}; choose from {', '.join(KINDS)}")
    values: dict = {}
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, raw = item.partition("=")
        if not eq:
            raise ObservationError(f"observation {text!r}: expected key=value, got {item!r}")
        if key not in _KEYS[kind]:
            raise ObservationError(
                f"observation {text!r}: unknown key {key!r} for {kind} (keys: {', '.join(_KEYS[kind])})"
            )
        if key in values:
            raise ObservationError(f"observation {text!r}: {key} given twice")
        try:
            values[key] = _KEYS[kind][key](raw)
        except ValueError:
            raise ObservationError(
                f"observation {text!r}: {key}={raw!r} is not a valid {_KEYS[kind][key].__name__}"
            ) from None
    missing = [k for k in _REQUIRED[kind] if k not in values]
    if missing:
        raise ObservationError(f"observation {text!r}: {kind} needs {', '.join(missing)}")
    for key in ("sigma", "sigma_lik"):
        if key in values and not values[key] > 0:
            raise ObservationError(f"observation {text!r}: {key} must be > 0, got {values[key]}")
    for key in ("k", "views", "n"):
        if key in values and values[key] < 1:
            raise ObservationError(f"observation {text!r}: {key} must be at least 1, got {values[key]}")
    if "frac" in values and not 0 < values["frac"] <= 1:
        raise ObservationError(f"observation {text!r}: frac must lie in (0, 1], got {values['frac']}")
    given = "sigma_lik" in values if kind == "noisy" else "sigma" in values
    if kind == "views":
        return ObservationSpec(
            kind, views=values.get("k", 1), sigma=values.get("sigma", 0.05), text=text, sigma_given=given
        )
    if kind == "pixels":
        return ObservationSpec(
            kind, views=values.get("views", 1), frac=values["frac"], sigma=values.get("sigma", 0.05), text=text,
            sigma_given=given,
        )  # fmt: skip
    if kind == "depth":
        return ObservationSpec(
            kind, views=values.get("views", 1), n=values["n"], sigma=values.get("sigma", 0.02), text=text,
            sigma_given=given,
        )  # fmt: skip
    return ObservationSpec(
        kind, views=values.get("k", 1), noise=values["sigma"], sigma=values.get("sigma_lik", values["sigma"]), text=text,
        sigma_given=given,
    )  # fmt: skip


@dataclass
class Observation:
    """Observed rays of one spec and what was observed along them."""

    spec: ObservationSpec
    """The spec."""
    rays: RayBundle
    """``[M]`` observed rays."""
    target: torch.Tensor
    """``[M, 3]`` RGB or ``[M, 1]`` z-depth."""
    channel: Literal["rgb", "z_depth"]
    """Which render output the target is compared with."""
    sigma: float
    """Likelihood std (one number: the RMS over the channels when they differ)."""
    view_indices: list[int]
    """Training-capture views used."""
    pixel_mask: torch.Tensor
    """``[V, H, W]`` bool: observed pixels of those views (for figures)."""
    image: Optional[torch.Tensor] = None
    """``[V, H, W, 3]`` the observed images (noisy for ``noisy``), if RGB."""
    channel_sigma: Optional[torch.Tensor] = None
    """``[C]`` per-channel likelihood std, when the channels differ (the auto-decoder's noise); None: ``sigma``."""
    opacity_variances: Optional[torch.Tensor] = None
    """``[2, C]`` the opacity-dependent likelihood variances ``(v0, v1)`` (the auto-decoder's, plus ``noisy``'s
    added noise, :mod:`~prob3d_plugins.triplane.decoder_noise`): a ray's variance is ``(1 - a) v0 + a v1`` at the
    opacity ``a`` the latent renders there. None: the fixed ``likelihood_sigma``."""
    opacity_plugin: bool = False
    """Hold the opacity-dependent variance fixed in the gradient (``noise_model = "opacity-plugin"``)."""

    @property
    def likelihood_sigma(self) -> Union[float, torch.Tensor]:
        """The std the likelihood uses: ``channel_sigma`` if set, else ``sigma``."""
        return self.channel_sigma if self.channel_sigma is not None else self.sigma

    def nll(self, rendered: Dict[str, torch.Tensor], target: torch.Tensor) -> torch.Tensor:
        """The observation's mean negative log-likelihood of the ``target`` rays given their ``rendered`` outputs
        (:meth:`LatentRenderer.render_planes`): :func:`~prob3d_plugins.triplane.losses.gaussian_nll` with the fixed
        std, or :func:`~prob3d_plugins.triplane.losses.heteroscedastic_gaussian_nll` with the opacity-dependent
        variance."""
        return self.nll_and_whitened(rendered, target)[0]

    def nll_and_whitened(
        self, rendered: Dict[str, torch.Tensor], target: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(:meth:`nll`, the mean squared whitened residual ``sum_c (y_c - A_c)^2 / v_c`` per ray): the second is
        ``2 nll`` for a fixed std, and without the variance's log term otherwise (DPS normalises its step by its
        root, :func:`~prob3d_plugins.triplane.guidance.residual_norm`)."""
        from prob3d_plugins.triplane.decoder_noise import opacity_variance
        from prob3d_plugins.triplane.losses import gaussian_nll, heteroscedastic_gaussian_nll

        pred = rendered[self.channel]
        if self.opacity_variances is None:
            nll = gaussian_nll(pred, target, self.likelihood_sigma)
            return nll, 2.0 * nll
        opacity = rendered["accumulation"][..., 0]
        if self.opacity_plugin:
            opacity = opacity.detach()
        variance = opacity_variance(opacity, self.opacity_variances.to(pred.device))
        whitened = ((pred - target).square() / variance).reshape(pred.shape[0], -1).sum(-1).mean()
        return heteroscedastic_gaussian_nll(pred, target, variance), whitened

    @property
    def num_rays(self) -> int:
        """M."""
        return int(self.target.shape[0])


NoiseModelName = Literal["channel", "opacity", "opacity-plugin"]
"""Type of a noise model name."""
NOISE_MODELS: Tuple[str, ...] = get_args(NoiseModelName)
"""Likelihood noise models of RGB observations that give no ``sigma=``: the auto-decoder's per-channel std
(``channel``) or its opacity-dependent variance (``opacity``, :mod:`~prob3d_plugins.triplane.decoder_noise`), or that
variance as a plug-in (``opacity-plugin``: evaluated at the latent's current opacity but held fixed in the gradient,
as in iteratively reweighted least squares; not the gradient of one likelihood, so an approximation)."""


def build_observation(
    spec: ObservationSpec,
    views: InstanceViews,
    generator: torch.Generator,
    noise: Optional[DecoderNoise] = None,
    noise_model: str = "channel",
) -> Observation:
    """Select the observed rays of ``spec`` from an instance's training capture (random choices from
    ``generator``). ``noise``: the auto-decoder's noise, the likelihood's std when the spec gives none (module
    docstring); ``noise_model`` (:data:`NOISE_MODELS`): which of its RGB noises."""
    if noise_model not in NOISE_MODELS:
        raise ObservationError(f"unknown noise model {noise_model!r}; choose from {', '.join(NOISE_MODELS)}")
    num = len(views.names)
    if spec.views > num:
        raise ObservationError(f"observation {spec.text!r} asks for {spec.views} views; the instance has {num}")
    idx = list(range(spec.views))
    images = views.images[idx]
    v, h, w = images.shape[:3]
    mask = torch.ones(v, h, w, dtype=torch.bool)
    if spec.kind == "pixels":
        per_view = max(1, round(spec.frac * h * w))
        mask = torch.zeros(v, h * w, dtype=torch.bool)
        for i in range(v):
            mask[i, torch.randperm(h * w, generator=generator)[:per_view]] = True
        mask = mask.reshape(v, h, w)
    elif spec.kind == "depth":
        valid = views.depths[idx] > 0
        count = int(valid.sum())
        if spec.n > count:
            raise ObservationError(
                f"observation {spec.text!r} asks for {spec.n} depth points; the first {v} views "
                f"have {count} surface pixels"
            )
        flat = torch.nonzero(valid.reshape(-1)).reshape(-1)
        chosen = flat[torch.randperm(len(flat), generator=generator)[: spec.n]]
        mask = torch.zeros(v * h * w, dtype=torch.bool)
        mask[chosen] = True
        mask = mask.reshape(v, h, w)
    if spec.kind == "noisy":
        images = images + spec.noise * torch.randn(images.shape, generator=generator)
    coords = torch.nonzero(mask)  # [M, 3] (view, y, x)
    cams = views.cameras[: spec.views]
    pixel = coords[:, 1:].float() + 0.5
    rays = cams.generate_rays(camera_indices=coords[:, :1], coords=pixel)
    if spec.kind == "depth":
        target = views.depths[idx][mask][:, None]
        sigma = spec.sigma if spec.sigma_given or noise is None or not noise.depth > 0 else noise.depth
        return Observation(spec, rays, target, "z_depth", sigma, idx, mask)
    target = images[mask]
    channel = None
    if not spec.sigma_given and noise is not None:
        channel = torch.tensor(noise.rgb, dtype=torch.float32)
        if spec.kind == "noisy":  # the added noise and the decoder's, independent
            channel = (channel.square() + spec.noise**2).sqrt()
        channel = channel.to(target.device)
    sigma = float(channel.square().mean().sqrt()) if channel is not None else spec.sigma
    opacity = None
    if noise_model != "channel" and not spec.sigma_given and noise is not None:
        opacity = noise.opacity_variances() + (spec.noise**2 if spec.kind == "noisy" else 0.0)
        opacity = opacity.to(target.device)
    return Observation(
        spec, rays, target, "rgb", sigma, idx, mask, image=images, channel_sigma=channel, opacity_variances=opacity,
        opacity_plugin=opacity is not None and noise_model == "opacity-plugin",
    )  # fmt: skip


def observed_fraction(observations: list[Observation], views: InstanceViews) -> float:
    """Observed rays over the pixels of the whole training capture (an "information" measure for tables)."""
    total = views.images.shape[0] * views.images.shape[1] * views.images.shape[2]
    return sum(o.num_rays for o in observations) / total
