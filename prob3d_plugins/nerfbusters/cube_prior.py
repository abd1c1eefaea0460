"""The Nerfbusters local 3D prior: a 3D U-Net that predicts the noise of DDPM-noised 32^3 occupancy cubes.

Noise schedule as the released model: ``DDPMScheduler(num_train_timesteps=1000, beta_start=0.0015, beta_end=0.05,
beta_schedule="linear", prediction_type="epsilon")`` (alpha_bar_10 ~ 0.981, alpha_bar_50 ~ 0.871); training loss
``MSE(eps_theta(x_t, t), eps)`` with ``t ~ U{0..999}`` (we do not add the released code's blurred-cube term to the
noise target). :meth:`CubePrior.single_step_denoise` is the one reverse step that DSDS uses (thesis eq 5.10):
``x0 = (x_t - sqrt(1 - alpha_bar_t) eps_theta) / sqrt(alpha_bar_t)``, clipped to [-1, 1] as diffusers'
``DDPMScheduler.step(...).pred_original_sample`` does, but with one timestep per cube.

Trained priors are saved in diffusers' own format (:meth:`CubePrior.save_pretrained`, as the latent prior): a folder
with ``unet/`` (:class:`~prob3d_plugins.nerfbusters.unet3d.UNet3D` is a diffusers ``ModelMixin``/``ConfigMixin``:
``config.json`` + ``diffusion_pytorch_model.safetensors``), ``scheduler/`` (``DDPMScheduler.save_pretrained``) and
``prob3d_cube_prior.json`` (the prior's config and the run's meta data: training step, validation metrics, ...), so
no pickle is loaded and a diffusers user reads the parts with ``UNet3D.from_pretrained(folder, subfolder="unet")``
and ``DDPMScheduler.from_pretrained(folder, subfolder="scheduler")``. The shipped prior (``data/cube_prior/``) is
such a folder.

:meth:`CubePrior.load` reads such a folder, and still reads the single-file ``torch.save`` dicts of earlier versions
(``format``, ``version``, ``config``, ``state_dict``, ``meta``; ``torch.load(weights_only=True)``), which also remain
the resumable training checkpoints of ``prob3d-train-cube-prior`` (``latest.pt``, with the optimiser state).
:func:`convert_checkpoint` (``prob3d-train-cube-prior --convert OLD.pt --output-dir NEW``) turns such a file into a folder.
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

from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.common.files import (  # noqa: F401 (atomic_save: re-exported for the trainer)
    CheckpointError,
    atomic_save,
    load_pretrained_unet,
    read_pretrained_doc,
    save_pretrained_folder,
)
from prob3d_plugins.nerfbusters.unet3d import UNet3DConfig, unet_preset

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
        """Write the prior as a diffusers-format folder (:meth:`save_pretrained`)."""
        return self.save_pretrained(path, meta)

    def save_pretrained(self, directory: Union[str, Path], meta: Optional[dict] = None) -> Path:
        """Write ``unet/``, ``scheduler/`` and ``prob3d_cube_prior.json`` into ``directory`` (see the module
        docstring); written to a temporary folder next to it and moved into place when complete. An existing
        ``directory`` is replaced only when it is a cube-prior folder."""
        doc = {
            "format": FORMAT,
            "version": PRETRAINED_VERSION,
            "config": config_to_dict(self.config),
            "meta": dict(meta or {}),
        }
        return save_pretrained_folder(directory, "cube-prior", self.unet, self.scheduler, PRETRAINED_FILE, doc)

    @classmethod
    def from_pretrained(
        cls, directory: Union[str, Path], map_location: Union[str, torch.device] = "cpu"
    ) -> tuple[CubePrior, dict]:
        """A prior and its meta data from a :meth:`save_pretrained` folder (the U-Net through
        ``UNet3D.from_pretrained``, safetensors; nothing is unpickled)."""
        from prob3d_plugins.nerfbusters.unet3d import UNet3D

        doc = read_pretrained_doc(directory, "cube-prior", PRETRAINED_FILE, FORMAT, PRETRAINED_VERSION)
        prior = cls(config_from_dict(doc.get("config", {})))
        load_pretrained_unet(Path(directory), UNet3D, prior.unet)
        return prior.to(map_location), dict(doc.get("meta", {}))

    @classmethod
    def load(cls, path: Union[str, Path], map_location: Union[str, torch.device] = "cpu") -> CubePrior:
        """Load for inference (eval mode, parameters frozen) from a :meth:`save_pretrained` folder, or from a
        single-file weights dict of an earlier version (or a training checkpoint).

        Raises :class:`CheckpointError` if ``path`` is not a cube prior.
        """
        prior, _ = cls.load_with_meta(path, map_location)
        return prior.requires_grad_(False).to(map_location).eval()

    @classmethod
    def load_with_meta(
        cls, path: Union[str, Path], map_location: Union[str, torch.device] = "cpu"
    ) -> tuple[CubePrior, dict]:
        """A prior (trainable, as saved) and its meta data from a :meth:`save_pretrained` folder or a single-file
        weights dict (what :meth:`load` reads)."""
        path = Path(path)
        if path.is_dir():
            return cls.from_pretrained(path, map_location)
        return _from_weights_file(cls, path, map_location)


def _from_weights_file(
    cls: type[CubePrior], path: Path, map_location: Union[str, torch.device] = "cpu"
) -> tuple[CubePrior, dict]:
    data = read_weights(path, map_location)
    prior = cls(config_from_dict(data["config"]))
    try:
        prior.load_state_dict(data["state_dict"])
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not match its config: {str(err).splitlines()[0]}") from None
    return prior, dict(data.get("meta", {}))


def _json_safe(value: Any) -> Any:
    """``value`` with anything JSON cannot hold (tensors, paths, ...) as plain numbers, lists or strings."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if torch.is_tensor(value):
        return value.tolist()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def convert_checkpoint(old: Union[str, Path], new: Union[str, Path], overwrite: bool = False) -> Path:
    """Write the single-file cube prior (or training checkpoint) ``old`` as a :meth:`CubePrior.save_pretrained`
    folder ``new``, with the same weights and meta data (plus ``converted_from``: the old file's name).

    ``new`` must not exist unless ``overwrite`` is set (and it is then replaced only when it is a cube-prior folder).
    """
    old, new = Path(old), Path(new)
    if new.exists() and not overwrite:
        raise CheckpointError(f"{new} exists; choose another output folder (or pass --overwrite)")
    prior, meta = _from_weights_file(CubePrior, old)
    meta = _json_safe(meta)
    meta["converted_from"] = old.name
    return prior.save_pretrained(new, meta)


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
