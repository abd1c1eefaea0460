"""The latent diffusion prior p(Z) of the triplane-latent model (poster stage 2): a DDPM over the auto-decoded latent
grids ``Z [C, r, r]`` with diffusers' ``UNet2DModel`` as the denoiser.

Schedule as SSDNeRF: ``DDPMScheduler(num_train_timesteps=1000, beta_start=1e-4, beta_end=2e-2, "linear")`` with
**v-prediction** (target ``v = sqrt(ab_t) eps - sqrt(1 - ab_t) x0``; ``epsilon`` is an option). The network sees
normalised latents ``x = (Z - mean) / std`` (per channel, statistics of the training latents, stored in the weights
file), so the prior's data has unit scale whatever the spread of the auto-decoder's tanh-bounded codes; samples are
mapped back and clamped to the codes' range (-1, 1). Loss: ``MSE(net(x_t, t), target)`` with ``t ~ U{0..T-1}``.

Sampling (:meth:`LatentPrior.sample`) is DDIM (eta = 0, diffusers' ``DDIMScheduler`` built from the training
scheduler's config). A ``guidance`` callable may replace the network output at each step (posterior sampling,
:mod:`prob3d_plugins.triplane.guidance`); with none the loop is the plain unconditional sampler.

Trained priors are saved and loaded by the persistence base both priors share,
:class:`~prob3d_plugins.common.diffusion_prior.DiffusionPrior`: a folder in diffusers' own format with ``unet/``
(``UNet2DModel``: ``config.json`` + ``diffusion_pytorch_model.safetensors``), ``scheduler/`` and
``prob3d_latent_prior.json`` (the latent shape, the per-channel normalisation and the run's meta data), so no pickle
is loaded. :meth:`LatentPrior.load` also reads the single-file ``torch.save`` dicts of earlier versions, which remain
the resumable training checkpoints (``latest.pt``); with ``expected_shape`` it refuses a prior trained on latents of
another shape. Training: :mod:`prob3d_plugins.triplane.prior_training`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal, Optional, Tuple, Union

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler, UNet2DModel
from torch import Tensor, nn

from prob3d_plugins.common import diffusion_prior
from prob3d_plugins.common.diffusion_prior import DiffusionPrior
from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.common.files import CheckpointError

FORMAT = "prob3d-latent-prior"
"""Value of the ``format`` key of every weights file."""
VERSION = 1
"""Single-file layout version (training checkpoints and priors of earlier versions)."""
PRETRAINED_FILE = "prob3d_latent_prior.json"
"""The prior's own part of a :meth:`LatentPrior.save_pretrained` folder."""
PRETRAINED_VERSION = 2
"""Folder layout version."""

Guidance = Callable[["LatentPrior", Tensor, int, int], Tensor]
"""``guidance(prior, x_t, t, step_index) -> model output`` used instead of ``prior(x_t, t)`` at each step."""


@dataclass
class LatentPriorConfig:
    """U-Net, schedule and normalisation of the latent prior."""

    latent_shape: Tuple[int, int, int] = (8, 8, 8)
    """(C, r, r) of the latents it models."""
    block_out_channels: Tuple[int, ...] = (32, 64)
    """U-Net channels per resolution level."""
    layers_per_block: int = 1
    """ResNet blocks per level."""
    attention: bool = True
    """Self-attention at the lowest resolution level."""
    norm_num_groups: int = 8
    """GroupNorm groups."""
    prediction_type: Literal["v_prediction", "epsilon"] = "v_prediction"
    """What the network predicts (SSDNeRF: v)."""
    num_train_timesteps: int = 1000
    """Diffusion steps T."""
    beta_start: float = 1e-4
    """beta_1 of the linear schedule."""
    beta_end: float = 2e-2
    """beta_T of the linear schedule."""
    latent_mean: Tuple[float, ...] = ()
    """Per-channel mean of the training latents (set by :func:`fit_normalisation`; empty: 0)."""
    latent_std: Tuple[float, ...] = ()
    """Per-channel std of the training latents (empty: 1)."""


def prior_preset(name: str, latent_shape: Tuple[int, int, int]) -> LatentPriorConfig:
    """``tiny`` (tests), ``small`` (CPU) or ``base`` (GPU) prior for latents of ``latent_shape``."""
    presets = {
        "tiny": dict(block_out_channels=(16, 32), norm_num_groups=8),
        "small": dict(block_out_channels=(32, 64), norm_num_groups=8),
        "base": dict(block_out_channels=(128, 256, 256), layers_per_block=2, norm_num_groups=32),
    }
    if name not in presets:
        raise ConfigError(f"unknown prior preset {name!r}; choose from {sorted(presets)}")
    return LatentPriorConfig(latent_shape=tuple(latent_shape), **presets[name])


def config_to_dict(config: LatentPriorConfig) -> dict:
    """The config as a plain dict (lists for tuples)."""
    return diffusion_prior.config_to_dict(config)


def config_from_dict(data: dict) -> LatentPriorConfig:
    """Inverse of :func:`config_to_dict`; unknown keys are a :class:`CheckpointError`."""
    return diffusion_prior.config_from_dict(LatentPriorConfig, data, LatentPrior.kind)


class LatentPrior(DiffusionPrior):
    """DDPM prior over latent grids (see the module docstring)."""

    format = FORMAT
    kind = "latent-prior"
    pretrained_file = PRETRAINED_FILE
    config_class = LatentPriorConfig
    weights_version = VERSION
    pretrained_version = PRETRAINED_VERSION
    config: LatentPriorConfig

    def __init__(self, config: LatentPriorConfig) -> None:
        super().__init__(config)
        c, r, _ = config.latent_shape
        levels = len(config.block_out_channels)
        down = ["DownBlock2D"] * levels
        up = ["UpBlock2D"] * levels
        if config.attention:
            down[-1], up[0] = "AttnDownBlock2D", "AttnUpBlock2D"
        self.unet = UNet2DModel(
            sample_size=r,
            in_channels=c,
            out_channels=c,
            block_out_channels=tuple(config.block_out_channels),
            down_block_types=tuple(down),
            up_block_types=tuple(up),
            layers_per_block=config.layers_per_block,
            norm_num_groups=config.norm_num_groups,
            attention_head_dim=min(32, config.block_out_channels[-1]),
        )
        scheduler = DDPMScheduler(
            num_train_timesteps=config.num_train_timesteps,
            beta_start=config.beta_start,
            beta_end=config.beta_end,
            beta_schedule="linear",
            prediction_type=config.prediction_type,
            clip_sample=False,
        )
        self.set_scheduler(scheduler)
        mean = torch.tensor(config.latent_mean or [0.0] * c, dtype=torch.float32).reshape(1, c, 1, 1)
        std = torch.tensor(config.latent_std or [1.0] * c, dtype=torch.float32).reshape(1, c, 1, 1)
        self.register_buffer("latent_mean", mean, persistent=False)
        self.register_buffer("latent_std", std, persistent=False)

    @property
    def latent_shape(self) -> Tuple[int, int, int]:
        """(C, r, r)."""
        return tuple(self.config.latent_shape)  # type: ignore[return-value]

    def normalise(self, z: Tensor) -> Tensor:
        """Latents -> the prior's unit-scale space."""
        return (z - self.latent_mean) / self.latent_std

    def denormalise(self, x: Tensor) -> Tensor:
        """The prior's space -> latents (clamped to the codes' range (-1, 1))."""
        return (x * self.latent_std + self.latent_mean).clamp(-1.0, 1.0)

    def forward(self, x_t: Tensor, t: Union[Tensor, int]) -> Tensor:
        """Network output (v or eps) at ``x_t``, timesteps ``t`` (scalar or ``[B]``)."""
        t = torch.as_tensor(t, device=x_t.device).long().reshape(-1).expand(x_t.shape[0])
        return self.unet(x_t, t).sample

    def target(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """Training target: ``v = sqrt(ab) eps - sqrt(1 - ab) x0`` or ``eps``."""
        if self.config.prediction_type == "epsilon":
            return noise
        return self.scheduler.get_velocity(x0, noise, t.long())

    def training_loss(
        self, z: Tensor, generator: Optional[torch.Generator] = None, net: Optional[nn.Module] = None
    ) -> Tensor:
        """``MSE(net(x_t, t), target)`` for latents ``z [B, C, r, r]`` (``net``: e.g. the DDP wrapper)."""
        x0 = self.normalise(z)
        n = x0.shape[0]
        t = torch.randint(0, self.config.num_train_timesteps, (n,), generator=generator).to(x0.device)
        noise = torch.randn(x0.shape, generator=generator).to(x0.device)
        x_t = self.scheduler.add_noise(x0, noise, t)
        return F.mse_loss((net or self)(x_t, t), self.target(x0, noise, t))

    def predict_x0(self, x_t: Tensor, t: int, output: Tensor) -> Tensor:
        """x0 implied by the network output at timestep ``t``: ``sqrt(ab) x_t - sqrt(1 - ab) v`` (v-prediction) or
        ``(x_t - sqrt(1 - ab) eps) / sqrt(ab)``."""
        ab = self.alphas_cumprod[int(t)]
        if self.config.prediction_type == "epsilon":
            return (x_t - (1 - ab).sqrt() * output) / ab.sqrt()
        return ab.sqrt() * x_t - (1 - ab).sqrt() * output

    def predict_eps(self, x_t: Tensor, t: int, output: Tensor) -> Tensor:
        """The noise implied by the network output at timestep ``t``: ``sqrt(ab) v + sqrt(1 - ab) x_t``
        (v-prediction: from ``x_t = sqrt(ab) x0 + sqrt(1 - ab) eps`` and ``v = sqrt(ab) eps - sqrt(1 - ab) x0``) or the
        output itself (epsilon)."""
        if self.config.prediction_type == "epsilon":
            return output
        ab = self.alphas_cumprod[int(t)]
        return ab.sqrt() * output + (1 - ab).sqrt() * x_t

    def score(self, x_t: Tensor, t: int, output: Optional[Tensor] = None) -> Tensor:
        """The prior's score at noise level ``t``, ``grad log p_t(x_t) = -eps(x_t, t) / sqrt(1 - ab_t)``, with the noise
        of :meth:`predict_eps` (``output``: the network output at ``x_t`` if already computed)."""
        out = self(x_t, t) if output is None else output
        return -self.predict_eps(x_t, t, out) / (1 - self.alphas_cumprod[int(t)]).sqrt()

    def output_for_x0(self, x_t: Tensor, t: int, x0: Tensor) -> Tensor:
        """The network output that implies ``x0`` at ``x_t`` (inverse of :meth:`predict_x0` in the output); DDIM's
        implied noise is then ``(x_t - sqrt(ab) x0) / sqrt(1 - ab)``, as SSDNeRF recomputes it after guidance."""
        ab = self.alphas_cumprod[int(t)]
        if self.config.prediction_type == "epsilon":
            return (x_t - ab.sqrt() * x0) / (1 - ab).sqrt()
        return (ab.sqrt() * x_t - x0) / (1 - ab).sqrt()

    def ddim(self, steps: int) -> DDIMScheduler:
        """A DDIM scheduler (eta 0) with ``steps`` timesteps on this prior's schedule."""
        sched = DDIMScheduler.from_config(self.scheduler.config, clip_sample=False, set_alpha_to_one=True)
        sched.set_timesteps(steps)
        return sched

    def sample(
        self,
        n: int,
        steps: int = 50,
        generator: Optional[torch.Generator] = None,
        guidance: Optional[Guidance] = None,
        noise: Optional[Tensor] = None,
        callback: Optional[Callable[[int], None]] = None,
    ) -> Tensor:
        """``n`` latents ``[n, C, r, r]`` by DDIM with ``steps`` steps from ``noise`` (default: drawn from
        ``generator``). ``guidance(prior, x_t, t, i)`` replaces the network output at step ``i`` (posterior
        sampling); None gives unconditional samples. ``callback(i)`` is called after each step (progress)."""
        device = self.alphas_cumprod.device
        sched = self.ddim(steps)
        x = noise if noise is not None else torch.randn((n, *self.latent_shape), generator=generator)
        x = x.to(device)
        for i, t in enumerate(sched.timesteps):
            if guidance is None:
                with torch.no_grad():
                    out = self(x, int(t))
            else:
                out = guidance(self, x, int(t), i)
            x = sched.step(out.detach(), t, x, eta=0.0).prev_sample
            if callback is not None:
                callback(i)
        return self.denormalise(x)

    @classmethod
    def load(
        cls,
        path: Union[str, Path],
        expected_shape: Optional[Tuple[int, int, int]] = None,
        map_location: Union[str, torch.device] = "cpu",
    ) -> LatentPrior:
        """Load for inference (eval mode, frozen) from a :meth:`save_pretrained` folder or a single-file weights dict
        of an earlier version. :class:`CheckpointError` if ``path`` is not a latent prior or was trained on latents of
        a shape other than ``expected_shape``."""
        prior = super().load(path, map_location)
        shape = tuple(prior.config.latent_shape)
        if expected_shape is not None and shape != tuple(expected_shape):
            raise CheckpointError(
                f"{path} was trained on latents of shape {shape}, but the auto-decoder's latents "
                f"have shape {tuple(expected_shape)}"
            )
        return prior.requires_grad_(False).to(map_location).eval()


def fit_normalisation(config: LatentPriorConfig, latents: Tensor) -> LatentPriorConfig:
    """``config`` with the per-channel mean/std of ``latents [S, C, r, r]`` (std floored at 1e-3)."""
    mean = latents.mean(dim=(0, 2, 3))
    std = latents.std(dim=(0, 2, 3), unbiased=False).clamp_min(1e-3) if latents.shape[0] > 1 else torch.ones_like(mean)
    return dataclasses.replace(config, latent_mean=tuple(mean.tolist()), latent_std=tuple(std.tolist()))


def read_weights(path: Union[str, Path], map_location: Union[str, torch.device] = "cpu") -> dict:
    """``torch.load(path, weights_only=True)`` of a latent-prior file, checked."""
    return LatentPrior.read_weights(path, map_location)
