"""File I/O shared by the library: atomic torch saves, PNG writing and the checkpoint error.

One home for what several modules write, so the library never imports a CLI script for it and the two diffusion
priors share it without one borrowing the other's module.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Union

import numpy as np
import torch

from prob3d_plugins.common.errors import Prob3dError

__all__ = ["CheckpointError", "atomic_save", "save_png", "to_uint8"]


class CheckpointError(Prob3dError, ValueError):
    """A weights file that is missing, unreadable, or not what it should be (a cube prior, a latent prior)."""


def atomic_save(obj: Any, path: Union[str, Path]) -> Path:
    """``torch.save`` to a temporary file next to ``path``, then rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def to_uint8(image: np.ndarray) -> np.ndarray:
    """A float image in [0, 1] (clipped) as uint8; a boolean mask as 0/255; uint8 input is returned unchanged."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    if image.dtype == bool:
        return image.astype(np.uint8) * 255
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def save_png(path: Union[str, Path], image: np.ndarray, upscale: int = 1) -> Path:
    """Write an ``[H, W]``, ``[H, W, 1]``, ``[H, W, 3]`` or ``[H, W, 4]`` image (float in [0, 1], bool, or uint8) as
    PNG, optionally enlarged ``upscale`` times (nearest neighbour). The one PNG writer of the library."""
    from PIL import Image

    data = to_uint8(image)
    if data.ndim == 3 and data.shape[-1] == 1:
        data = data[..., 0]
    if upscale > 1:
        data = data.repeat(upscale, axis=0).repeat(upscale, axis=1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(data).save(path)
    return path


def save_pretrained_folder(directory: Union[str, Path], kind: str, unet: Any, scheduler: Any, doc_file: str, doc: dict):
    """Write a prior as a diffusers-format folder: ``unet/`` (``save_pretrained``, safetensors), ``scheduler/`` and
    our JSON ``doc_file``; built in a temporary sibling folder and moved into place when complete. An existing
    ``directory`` is replaced only when it holds ``doc_file`` (a ``kind`` folder)."""
    import json
    import shutil
    import tempfile

    directory = Path(directory)
    if directory.exists() and not (directory / doc_file).is_file():
        raise CheckpointError(f"{directory} exists and is not a {kind} folder; not overwriting it")
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        unet.save_pretrained(tmp / "unet", safe_serialization=True)
        scheduler.save_pretrained(tmp / "scheduler")
        (tmp / doc_file).write_text(json.dumps(doc, indent=2) + "\n")
        if directory.exists():
            shutil.rmtree(directory)
        tmp.rename(directory)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return directory


def read_pretrained_doc(directory: Union[str, Path], kind: str, doc_file: str, fmt: str, version: int) -> dict:
    """Our JSON ``doc_file`` of a :func:`save_pretrained_folder` folder, checked for ``fmt`` / ``version``."""
    import json

    directory = Path(directory)
    try:
        doc = json.loads((directory / doc_file).read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"cannot read {kind} folder {directory}: {err}") from None
    if not isinstance(doc, dict) or doc.get("format") != fmt or doc.get("version") != version:
        raise CheckpointError(f"{directory / doc_file} is not a {fmt} v{version} file")
    return doc


def load_pretrained_unet(directory: Union[str, Path], unet_cls: Any, into: torch.nn.Module) -> None:
    """Load ``directory/unet`` with diffusers' ``unet_cls.from_pretrained`` (safetensors, nothing unpickled) into the
    U-Net ``into`` that the folder's config built; one-line :class:`CheckpointError` on failure."""
    try:
        unet = unet_cls.from_pretrained(directory, subfolder="unet", low_cpu_mem_usage=False)
    except (OSError, ValueError, RuntimeError, TypeError) as err:
        first = (str(err).strip().splitlines() or [""])[0][:200]
        raise CheckpointError(f"cannot read the U-Net of {directory}: {first}") from None
    try:
        into.load_state_dict(unet.state_dict())
    except RuntimeError as err:
        raise CheckpointError(f"{directory}: U-Net does not match its config: {str(err).splitlines()[0]}") from None
