"""The Nerfbusters local 3D prior: a 3D U-Net that predicts the noise of DDPM-noised 32^3 occupancy cubes.

Noise schedule as the released model: ``DDPMScheduler(num_train_timesteps=1000, beta_start=0.0015, beta_end=0.05,
beta_schedule="linear", prediction_type="epsilon")`` (alpha_bar_10 ~ 0.981, alpha_bar_50 ~ 0.871); training loss
``MSE(eps_theta(x_t, t), eps)`` with ``t ~ U{0..999}`` (we do not add the released code's blurred-cube term to the
noise target). :meth:`CubePrior.single_step_denoise` is the one reverse step that DSDS uses (thesis eq 5.10):
``x0 = (x_t - sqrt(1 - alpha_bar_t) eps_theta) / sqrt(alpha_bar_t)``, clipped to [-1, 1] as diffusers'
``DDPMScheduler.step(...).pred_original_sample`` does, but with one timestep per cube.

Trained priors are saved, loaded and converted by the persistence base both priors share,
:class:`~prob3d_plugins.common.diffusion_prior.DiffusionPrior`: a folder in diffusers' own format with ``unet/``
(:class:`~prob3d_plugins.nerfbusters.unet3d.UNet3D` is a diffusers ``ModelMixin``/``ConfigMixin``), ``scheduler/``
and ``prob3d_cube_prior.json`` (the prior's config and the run's meta data: training step, validation metrics, ...).
The shipped prior (``data/cube_prior/``) is such a folder. :meth:`CubePrior.load` also reads the single-file
``torch.save`` dicts of earlier versions, which remain the resumable training checkpoints of
``prob3d-train-cube-prior`` (``latest.pt``); :func:`convert_checkpoint` (``prob3d-train-cube-prior --convert OLD.pt
--output-dir NEW``) turns such a file into a folder. Training: :mod:`prob3d_plugins.nerfbusters.prior_training`.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Type, Union

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from nerfstudio.configs.base_config import InstantiateConfig
from torch import Tensor, nn

from prob3d_plugins.common import diffusion_prior
from prob3d_plugins.common.diffusion_prior import DiffusionPrior
from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.common.files import CheckpointError
from prob3d_plugins.nerfbusters.unet3d import UNet3DConfig, unet_preset

__all__ = [
    "CheckpointError",
    "CubePrior",
    "CubePriorConfig",
    "config_from_dict",
    "config_to_dict",
    "convert_checkpoint",
    "prior_preset",
    "read_weights",
]

FORMAT = "prob3d-cube-prior"
"""Value of the ``format`` key of every weights file."""
VERSION = 1
"""Single-file layout version (training checkpoints and priors of earlier versions)."""
PRETRAINED_FILE = "prob3d_cube_prior.json"
"""The prior's own part of a :meth:`CubePrior.save_pretrained` folder."""
PRETRAINED_VERSION = 2
"""Folder layout version."""


@dataclass
class CubePriorConfig(InstantiateConfig):
    """U-Net plus the DDPM noise schedule of the released Nerfbusters prior."""

    _target: Type = field(default_factory=lambda: CubePrior)
    """Target class to instantiate."""
    unet: UNet3DConfig = field(default_factory=UNet3DConfig)
    """The noise-prediction network."""
    num_train_timesteps: int = 1000
    """Diffusion steps T."""
    beta_start: float = 0.0015
    """beta_1 of the linear schedule."""
    beta_end: float = 0.05
    """beta_T of the linear schedule."""
    beta_schedule: str = "linear"
    """diffusers beta schedule name."""
    clip_sample: bool = True
    """Clip predicted x0 to [-1, 1] (diffusers' default, as the released model)."""


def prior_preset(name: str) -> CubePriorConfig:
    """``small`` or ``paper`` prior (see :func:`~prob3d_plugins.nerfbusters.unet3d.unet_preset`)."""
    return CubePriorConfig(unet=unet_preset(name))


def config_to_dict(config: CubePriorConfig) -> dict:
    """The config as nested plain dicts/lists (no classes), for weights-only checkpoints."""
    return diffusion_prior.config_to_dict(config)


def config_from_dict(data: dict) -> CubePriorConfig:
    """Inverse of :func:`config_to_dict` (unknown keys are a :class:`CheckpointError`)."""
    return diffusion_prior.config_from_dict(CubePriorConfig, data, CubePrior.kind)


class CubePrior(DiffusionPrior):
    """Epsilon-prediction diffusion model over occupancy cubes (N, 1, R, R, R) in {-1, 1} (+1 = occupied)."""

    format = FORMAT
    kind = "cube-prior"
    pretrained_file = PRETRAINED_FILE
    config_class = CubePriorConfig
    weights_version = VERSION
    pretrained_version = PRETRAINED_VERSION
    config: CubePriorConfig

    def __init__(self, config: CubePriorConfig) -> None:
        super().__init__(config)
        self.unet = config.unet.setup()
        scheduler = DDPMScheduler(
            num_train_timesteps=config.num_train_timesteps,
            beta_start=config.beta_start,
            beta_end=config.beta_end,
            beta_schedule=config.beta_schedule,
            prediction_type="epsilon",
            clip_sample=config.clip_sample,
        )
        self.set_scheduler(scheduler)

    @property
    def resolution(self) -> int:
        """Cube side in voxels."""
        return self.config.unet.resolution

    @property
    def num_timesteps(self) -> int:
        """T."""
        return self.config.num_train_timesteps

    def forward(self, x_t: Tensor, t: Union[Tensor, int], scale: Optional[Tensor] = None) -> Tensor:
        """Predicted noise eps_theta(x_t, t)."""
        return self.unet(x_t, t, scale)

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """Forward process q(x_t | x0) via the scheduler: ``sqrt(ab_t) x0 + sqrt(1 - ab_t) noise``."""
        return self.scheduler.add_noise(x0, noise, t.to(x0.device).long())

    def training_loss(
        self,
        x0: Tensor,
        scale: Optional[Tensor] = None,
        generator: Optional[torch.Generator] = None,
        net: Optional[nn.Module] = None,
    ) -> Tensor:
        """``MSE(eps_theta(x_t, t), eps)`` with ``t ~ U{0..T-1}`` and ``eps ~ N(0, I)`` per cube.

        ``net`` evaluates eps_theta (default ``self``; pass the DistributedDataParallel wrapper when training with
        several processes so that its gradient hooks run).
        """
        n = x0.shape[0]
        t = torch.randint(0, self.num_timesteps, (n,), generator=generator, device="cpu").to(x0.device)
        noise = torch.randn(x0.shape, generator=generator, device="cpu").to(x0.device)
        x_t = self.add_noise(x0, noise, t)
        return F.mse_loss((net or self)(x_t, t, scale), noise)

    def predict_x0(self, x_t: Tensor, t: Union[Tensor, int], scale: Optional[Tensor] = None) -> Tensor:
        """x0 implied by the predicted noise at timesteps ``t`` (scalar or (N,)), clipped to [-1, 1] if configured."""
        t = torch.as_tensor(t, device=x_t.device).long().reshape(-1).expand(x_t.shape[0])
        ab = self.alphas_cumprod.to(x_t.device)[t].reshape(-1, *([1] * (x_t.dim() - 1)))
        x0 = (x_t - (1 - ab).sqrt() * self(x_t, t, scale)) / ab.sqrt()
        return x0.clamp(-1, 1) if self.config.clip_sample else x0

    @torch.no_grad()
    def single_step_denoise(self, x_t: Tensor, t: Union[Tensor, int], scale: Optional[Tensor] = None) -> Tensor:
        """One reverse step to the predicted clean cube x0 (the DSDS step), without gradients."""
        return self.predict_x0(x_t, t, scale)

    @torch.no_grad()
    def sample(
        self,
        n: int,
        steps: int = 50,
        method: Literal["ddim", "ddpm"] = "ddim",
        scale: Optional[Tensor] = None,
        generator: Optional[torch.Generator] = None,
    ) -> Tensor:
        """``n`` unconditional samples (N, 1, R, R, R) in [-1, 1]: DDIM (eta = 0) or ancestral DDPM with ``steps``."""
        device = self.alphas_cumprod.device
        if method == "ddim":
            sched = DDIMScheduler.from_config(self.scheduler.config)
        elif method == "ddpm":
            sched = copy.deepcopy(self.scheduler)
        else:
            raise ConfigError(f"unknown sampler {method!r}; choose 'ddim' or 'ddpm'")
        sched.set_timesteps(steps)
        res = self.resolution
        x = torch.randn((n, self.config.unet.in_channels, res, res, res), generator=generator).to(device)
        if scale is not None:
            scale = torch.as_tensor(scale, dtype=torch.float32, device=device).reshape(-1).expand(n)
        for t in sched.timesteps:
            eps = self(x, torch.full((n,), int(t), device=device), scale)
            if method == "ddim":
                x = sched.step(eps, t, x, eta=0.0).prev_sample
            else:
                x = sched.step(eps, t, x, generator=generator).prev_sample
        return x.clamp(-1, 1)


def convert_checkpoint(old: Union[str, Path], new: Union[str, Path], overwrite: bool = False) -> Path:
    """Write the single-file cube prior (or training checkpoint) ``old`` as a :meth:`CubePrior.save_pretrained`
    folder ``new`` (:meth:`~prob3d_plugins.common.diffusion_prior.DiffusionPrior.convert`)."""
    return CubePrior.convert(old, new, overwrite)


def read_weights(path: Union[str, Path], map_location: Union[str, torch.device] = "cpu") -> dict:
    """``torch.load(path, weights_only=True)`` of a cube-prior file, checked; :class:`CheckpointError` otherwise."""
    return CubePrior.read_weights(path, map_location)
