"""What both diffusion priors (the Nerfbusters cube prior, the triplane latent prior) share: a diffusers denoiser,
diffusers' DDPM noise schedule, a config dataclass, and one way to save and load them.

A :class:`DiffusionPrior` is a ``torch.nn.Module`` holding

- ``unet``: the denoiser, a diffusers ``ModelMixin`` + ``ConfigMixin`` (``UNet3D``, ``UNet2DModel``), so its
  weights are written and read by diffusers' ``save_pretrained`` / ``from_pretrained`` (safetensors, no pickle);
- ``scheduler``: a diffusers ``DDPMScheduler`` (its ``alphas_cumprod`` is also a buffer that follows the device);
- ``config``: the prior's config dataclass (plain fields and nested dataclasses; ``_target`` is never stored).

A saved prior is a folder in diffusers' own layout, as a ``DiffusionPipeline`` keeps its parts: ``unet/``
(``config.json`` + ``diffusion_pytorch_model.safetensors``), ``scheduler/`` (``scheduler_config.json``) and the
prior's JSON file (:attr:`DiffusionPrior.pretrained_file`: ``format``, ``version``, the prior's ``config`` and the
run's ``meta`` data), so a diffusers user reads the parts with ``<UNet>.from_pretrained(folder, subfolder="unet")``
and ``DDPMScheduler.from_pretrained(folder, subfolder="scheduler")``. It is written into a temporary sibling and
moved into place when complete (:func:`~prob3d_plugins.common.files.atomic_folder`); an existing folder is replaced
only when it holds that JSON file. The single-file ``torch.save`` dicts of earlier versions (``format``,
``version``, ``config``, ``state_dict``, ``meta``; read with ``weights_only=True``) still load, and remain the
resumable training checkpoints (``latest.pt``, plus the optimiser state) of
:class:`~prob3d_plugins.common.prior_trainer.PriorTrainer`.

A prior subclass sets :attr:`~DiffusionPrior.format`, :attr:`~DiffusionPrior.kind`,
:attr:`~DiffusionPrior.pretrained_file` and :attr:`~DiffusionPrior.config_class`, and builds its ``unet`` and
schedule (:meth:`DiffusionPrior.set_scheduler`) in ``__init__(config)``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, ClassVar, Optional, TypeVar, Union

import torch
from diffusers import DDPMScheduler
from torch import nn

from prob3d_plugins.common.files import CheckpointError, atomic_folder

__all__ = ["DiffusionPrior", "config_from_dict", "config_to_dict", "json_safe"]

P = TypeVar("P", bound="DiffusionPrior")
Device = Union[str, torch.device]


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return config_to_dict(value)
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def config_to_dict(config: Any) -> dict:
    """A config dataclass as nested plain dicts and lists (no classes; ``_target`` left out), for JSON and
    weights-only checkpoints."""
    return {f.name: _plain(getattr(config, f.name)) for f in dataclasses.fields(config) if f.name != "_target"}


def _tuples(value: Any) -> Any:
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def config_from_dict(config_class: type, data: dict, kind: str = "prior", prefix: str = "") -> Any:
    """Inverse of :func:`config_to_dict` for ``config_class`` (lists become tuples; a field whose default is a
    dataclass is read recursively); unknown keys are a :class:`CheckpointError`."""
    default = config_class()
    names = {f.name for f in dataclasses.fields(config_class) if f.name != "_target"}
    unknown = set(data) - names
    if unknown:
        raise CheckpointError(f"unknown {kind} config keys {sorted(prefix + k for k in unknown)}")
    values = {}
    for name, value in data.items():
        nested = getattr(default, name)
        if dataclasses.is_dataclass(nested) and isinstance(value, dict):
            values[name] = config_from_dict(type(nested), value, kind, f"{prefix}{name}.")
        else:
            values[name] = _tuples(value)
    return config_class(**values)


def json_safe(value: Any) -> Any:
    """``value`` with anything JSON cannot hold (tensors, paths, ...) as plain numbers, lists or strings."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if torch.is_tensor(value):
        return value.tolist()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def _first_line(err: BaseException) -> str:
    return (str(err).strip().splitlines() or [""])[0][:200]


class DiffusionPrior(nn.Module):
    """Base of the diffusion priors: persistence and the schedule buffer (see the module docstring)."""

    format: ClassVar[str] = ""
    """Value of the ``format`` key of every weights file and folder JSON (e.g. ``prob3d-cube-prior``)."""
    kind: ClassVar[str] = "prior"
    """Name in messages (e.g. ``cube-prior``)."""
    pretrained_file: ClassVar[str] = ""
    """The prior's own JSON file in a :meth:`save_pretrained` folder."""
    config_class: ClassVar[type] = object
    """The config dataclass that ``__init__`` takes."""
    weights_version: ClassVar[int] = 1
    """Single-file layout version (training checkpoints and priors of earlier versions)."""
    pretrained_version: ClassVar[int] = 2
    """Folder layout version."""

    unet: nn.Module
    scheduler: DDPMScheduler
    alphas_cumprod: torch.Tensor

    def __init__(self, config: Any) -> None:
        super().__init__()
        self.config = config

    def set_scheduler(self, scheduler: DDPMScheduler) -> None:
        """Use ``scheduler`` as the noise schedule; its ``alphas_cumprod`` becomes a (non-persistent) buffer."""
        self.scheduler = scheduler
        alphas = torch.as_tensor(scheduler.alphas_cumprod, dtype=torch.float32).clone()
        self.register_buffer("alphas_cumprod", alphas, persistent=False)

    # ------------------------------------------------------------------------------------------------------------
    # config

    def config_dict(self) -> dict:
        """This prior's config as plain dicts and lists (:func:`config_to_dict`)."""
        return config_to_dict(self.config)

    @classmethod
    def config_from(cls, data: dict) -> Any:
        """The config of a saved prior (:func:`config_from_dict`)."""
        return config_from_dict(cls.config_class, data, cls.kind)

    # ------------------------------------------------------------------------------------------------------------
    # single-file weights dicts (earlier versions' priors, training checkpoints)

    def weights(self, meta: Optional[dict] = None) -> dict:
        """The single-file weights dict: ``format``, ``version``, ``config``, ``state_dict`` (on the CPU), ``meta``."""
        state = {k: v.detach().cpu() for k, v in self.state_dict().items()}
        return {
            "format": self.format,
            "version": self.weights_version,
            "config": self.config_dict(),
            "state_dict": state,
            "meta": dict(meta or {}),
        }

    @classmethod
    def read_weights(cls, path: Union[str, Path], map_location: Device = "cpu") -> dict:
        """``torch.load(path, weights_only=True)`` of a single-file weights dict of this prior, checked;
        :class:`CheckpointError` otherwise."""
        path = Path(path)
        if not path.exists():
            raise CheckpointError(f"{cls.kind} checkpoint not found: {path}")
        if not path.is_file():
            raise CheckpointError(f"{path} is a folder without {cls.pretrained_file}: not a {cls.kind}")
        try:
            data = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as err:  # pickle/zip errors of many types
            raise CheckpointError(f"cannot read checkpoint {path}: {type(err).__name__}: {_first_line(err)}") from None
        if not isinstance(data, dict) or data.get("format") != cls.format:
            raise CheckpointError(f"{path} is not a {cls.format} weights file")
        if data.get("version") != cls.weights_version:
            raise CheckpointError(
                f"{path} has weights-file version {data.get('version')}, expected {cls.weights_version}"
            )
        if not isinstance(data.get("config"), dict) or not isinstance(data.get("state_dict"), dict):
            raise CheckpointError(f"{path} lacks its config or state_dict")
        return data

    @classmethod
    def from_weights_file(cls: type[P], path: Union[str, Path], map_location: Device = "cpu") -> tuple[P, dict]:
        """A prior (trainable) and its meta data from a single-file weights dict."""
        data = cls.read_weights(path, map_location)
        prior = cls(cls.config_from(data["config"]))
        try:
            prior.load_state_dict(data["state_dict"])
        except RuntimeError as err:
            raise CheckpointError(f"{path}: weights do not match its config: {str(err).splitlines()[0]}") from None
        return prior.to(map_location), dict(data.get("meta", {}))

    # ------------------------------------------------------------------------------------------------------------
    # diffusers-format folders

    def save(self, path: Union[str, Path], meta: Optional[dict] = None) -> Path:
        """Write the prior as a diffusers-format folder (:meth:`save_pretrained`)."""
        return self.save_pretrained(path, meta)

    def save_pretrained(self, directory: Union[str, Path], meta: Optional[dict] = None) -> Path:
        """Write ``unet/``, ``scheduler/`` and :attr:`pretrained_file` into ``directory``, atomically; an existing
        ``directory`` is replaced only when it is a folder of this prior."""
        directory = Path(directory)
        doc = {
            "format": self.format,
            "version": self.pretrained_version,
            "config": self.config_dict(),
            "meta": dict(meta or {}),
        }
        text = json.dumps(doc, indent=2) + "\n"  # fails before anything is written if meta is not JSON
        refusal = f"{directory} exists and is not a {self.kind} folder; not overwriting it"
        with atomic_folder(directory, lambda d: (d / self.pretrained_file).is_file(), refusal) as tmp:
            self.unet.save_pretrained(tmp / "unet", safe_serialization=True)
            self.scheduler.save_pretrained(tmp / "scheduler")
            (tmp / self.pretrained_file).write_text(text)
        return directory

    @classmethod
    def read_pretrained_doc(cls, directory: Union[str, Path]) -> dict:
        """The :attr:`pretrained_file` of a :meth:`save_pretrained` folder, checked for format and version."""
        directory = Path(directory)
        try:
            doc = json.loads((directory / cls.pretrained_file).read_text())
        except (OSError, ValueError) as err:
            raise CheckpointError(f"cannot read {cls.kind} folder {directory}: {err}") from None
        if not isinstance(doc, dict) or doc.get("format") != cls.format or doc.get("version") != cls.pretrained_version:
            raise CheckpointError(
                f"{directory / cls.pretrained_file} is not a {cls.format} v{cls.pretrained_version} file"
            )
        return doc

    @classmethod
    def from_pretrained(cls: type[P], directory: Union[str, Path], map_location: Device = "cpu") -> tuple[P, dict]:
        """A prior (trainable) and its meta data from a :meth:`save_pretrained` folder: the U-Net through its
        diffusers class's ``from_pretrained`` (safetensors; nothing is unpickled)."""
        directory = Path(directory)
        doc = cls.read_pretrained_doc(directory)
        prior = cls(cls.config_from(doc.get("config", {})))
        try:
            unet = type(prior.unet).from_pretrained(directory, subfolder="unet", low_cpu_mem_usage=False)
        except (OSError, ValueError, RuntimeError, TypeError) as err:
            raise CheckpointError(f"cannot read the U-Net of {directory}: {_first_line(err)}") from None
        try:
            prior.unet.load_state_dict(unet.state_dict())
        except RuntimeError as err:
            raise CheckpointError(f"{directory}: U-Net does not match its config: {str(err).splitlines()[0]}") from None
        return prior.to(map_location), dict(doc.get("meta", {}))

    # ------------------------------------------------------------------------------------------------------------
    # either

    @classmethod
    def load_with_meta(cls: type[P], path: Union[str, Path], map_location: Device = "cpu") -> tuple[P, dict]:
        """A prior (trainable, as saved) and its meta data from a :meth:`save_pretrained` folder or a single-file
        weights dict."""
        path = Path(path)
        if path.is_dir():
            return cls.from_pretrained(path, map_location)
        return cls.from_weights_file(path, map_location)

    @classmethod
    def load(cls: type[P], path: Union[str, Path], map_location: Device = "cpu") -> P:
        """Load for inference (eval mode, parameters frozen) from a folder or a single-file weights dict;
        :class:`CheckpointError` if ``path`` is not this prior."""
        prior, _ = cls.load_with_meta(path, map_location)
        return prior.requires_grad_(False).to(map_location).eval()

    @classmethod
    def convert(cls, old: Union[str, Path], new: Union[str, Path], overwrite: bool = False) -> Path:
        """Write the single-file prior (or training checkpoint) ``old`` as a :meth:`save_pretrained` folder ``new``
        with the same weights and meta data (plus ``converted_from``: the old file's name). ``new`` must not exist
        unless ``overwrite`` is set (and it is then replaced only when it is a folder of this prior)."""
        old, new = Path(old), Path(new)
        if new.exists() and not overwrite:
            raise CheckpointError(f"{new} exists; choose another output folder (or pass --overwrite)")
        prior, meta = cls.from_weights_file(old)
        meta = json_safe(meta)
        meta["converted_from"] = old.name
        return prior.save_pretrained(new, meta)
