"""The Nerfbusters local 3D prior: a 3D U-Net that predicts the noise of DDPM-noised 32^3 occupancy cubes.

Noise schedule as the released model: ``DDPMScheduler(num_train_timesteps=1000, beta_start=0.0015, beta_end=0.05,
beta_schedule="linear", prediction_type="epsilon")`` (alpha_bar_10 ~ 0.981, alpha_bar_50 ~ 0.871); training loss
``MSE(eps_theta(x_t, t), eps)`` with ``t ~ U{0..999}`` (we do not add the released code's blurred-cube term to the
noise target). :meth:`CubePrior.single_step_denoise` is the one reverse step that DSDS uses (thesis eq 5.10):
``x0 = (x_t - sqrt(1 - alpha_bar_t) eps_theta) / sqrt(alpha_bar_t)``, clipped to [-1, 1] as diffusers'
``DDPMScheduler.step(...).pred_original_sample`` does, but with one timestep per cube.

Weights files are plain ``torch.save`` dicts readable with ``torch.load(weights_only=True)``: ``format``,
``version``, ``config`` (nested dict of str/int/float/bool/list), ``state_dict`` and ``meta`` (training step,
validation metrics, ...). Training checkpoints of ``prob3d-train-cube-prior`` add optimizer and RNG state and load
here too.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Type, Union

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from nerfstudio.configs.base_config import InstantiateConfig
from torch import Tensor, nn

from prob3d_plugins.diffusion.unet3d import UNet3DConfig, unet_preset
from prob3d_plugins.files import CheckpointError, atomic_save

FORMAT = "prob3d-cube-prior"
"""Value of the ``format`` key of every weights file."""
VERSION = 1
"""Weights-file layout version."""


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
    """``small`` or ``paper`` prior (see :func:`~prob3d_plugins.diffusion.unet3d.unet_preset`)."""
    return CubePriorConfig(unet=unet_preset(name))


def _plain(value: Any) -> Any:
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def config_to_dict(config: CubePriorConfig) -> dict:
    """The config as nested plain dicts/lists (no classes), for weights-only checkpoints."""
    out = {}
    for f in dataclasses.fields(config):
        if f.name == "_target":
            continue
        value = getattr(config, f.name)
        out[f.name] = (
            {g.name: _plain(getattr(value, g.name)) for g in dataclasses.fields(value) if g.name != "_target"}
            if dataclasses.is_dataclass(value)
            else _plain(value)
        )
    return out


def config_from_dict(data: dict) -> CubePriorConfig:
    """Inverse of :func:`config_to_dict` (unknown keys are an error)."""
    data = dict(data)
    unet_fields = {f.name: f for f in dataclasses.fields(UNet3DConfig) if f.name != "_target"}
    unet_data = dict(data.pop("unet", {}))
    unknown = set(unet_data) - set(unet_fields)
    if unknown:
        raise CheckpointError(f"unknown U-Net config keys {sorted(unknown)}")
    unet = UNet3DConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in unet_data.items()})
    prior_fields = {f.name for f in dataclasses.fields(CubePriorConfig)} - {"_target", "unet"}
    if set(data) - prior_fields:
        raise CheckpointError(f"unknown prior config keys {sorted(set(data) - prior_fields)}")
    return CubePriorConfig(unet=unet, **data)


class CubePrior(nn.Module):
    """Epsilon-prediction diffusion model over occupancy cubes (N, 1, R, R, R) in {-1, 1} (+1 = occupied)."""

    def __init__(self, config: CubePriorConfig) -> None:
        super().__init__()
        self.config = config
        self.unet = config.unet.setup()
        self.scheduler = DDPMScheduler(
            num_train_timesteps=config.num_train_timesteps,
            beta_start=config.beta_start,
            beta_end=config.beta_end,
            beta_schedule=config.beta_schedule,
            prediction_type="epsilon",
            clip_sample=config.clip_sample,
        )
        alphas = torch.as_tensor(self.scheduler.alphas_cumprod, dtype=torch.float32).clone()
        self.register_buffer("alphas_cumprod", alphas, persistent=False)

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
            raise ValueError(f"unknown sampler {method!r}; choose 'ddim' or 'ddpm'")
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

    def weights(self, meta: Optional[dict] = None) -> dict:
        """The weights-file dict (see the module docstring)."""
        state = {k: v.detach().cpu() for k, v in self.state_dict().items()}
        return {
            "format": FORMAT,
            "version": VERSION,
            "config": config_to_dict(self.config),
            "state_dict": state,
            "meta": dict(meta or {}),
        }

    def save(self, path: Union[str, Path], meta: Optional[dict] = None) -> Path:
        """Write the weights file atomically (temporary file, then ``os.replace``)."""
        return atomic_save(self.weights(meta), path)

    @classmethod
    def load(cls, path: Union[str, Path], map_location: Union[str, torch.device] = "cpu") -> CubePrior:
        """Load a weights file (or a training checkpoint) for inference: eval mode, parameters frozen.

        Raises :class:`CheckpointError` if ``path`` is not a cube-prior file.
        """
        data = read_weights(path, map_location)
        prior = cls(config_from_dict(data["config"]))
        try:
            prior.load_state_dict(data["state_dict"])
        except RuntimeError as err:
            raise CheckpointError(f"{path}: weights do not match its config: {str(err).splitlines()[0]}") from None
        return prior.requires_grad_(False).to(map_location).eval()


def read_weights(path: Union[str, Path], map_location: Union[str, torch.device] = "cpu") -> dict:
    """``torch.load(path, weights_only=True)`` of a cube-prior file, checked; :class:`CheckpointError` otherwise."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # pickle/zip errors of many types
        first = (str(err).strip().splitlines() or [""])[0][:200]
        raise CheckpointError(f"cannot read checkpoint {path}: {type(err).__name__}: {first}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a {FORMAT} weights file")
    if data.get("version") != VERSION:
        raise CheckpointError(f"{path} has weights-file version {data.get('version')}, expected {VERSION}")
    if not isinstance(data.get("config"), dict) or not isinstance(data.get("state_dict"), dict):
        raise CheckpointError(f"{path} lacks its config or state_dict")
    return data
