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

from prob3d_plugins.errors import Prob3dError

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
