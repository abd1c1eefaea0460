"""File I/O shared by the library: atomic writes of files and folders, atomic torch saves, PNG writing and the
checkpoint error.

One home for what several modules write, so the library never imports a CLI script for it and the two diffusion
priors share it without one borrowing the other's module. Every file or folder that prob3d writes in place of an
older one goes through :func:`atomic_file` or :func:`atomic_folder`: the content is written to a temporary
sibling and renamed over the target only when it is complete, so a crash, a full disk or an exception in the
writer never leaves a half-written file (the old one stays, or nothing is there).

:func:`read_json` reads the JSON files that users hand to prob3d (``transforms.json``, ``collection.json``,
manifests): a truncated or foreign file is one :class:`~prob3d_plugins.common.errors.Prob3dError` line naming it,
not a ``JSONDecodeError`` traceback through nerfstudio's dataparser machinery.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Union

import numpy as np
import torch

from prob3d_plugins.common.errors import DataError, Prob3dError

__all__ = [
    "CheckpointError",
    "atomic_file",
    "atomic_folder",
    "atomic_save",
    "read_json",
    "atomic_write_json",
    "atomic_write_text",
    "save_png",
    "to_uint8",
]


class CheckpointError(Prob3dError, ValueError):
    """A weights file that is missing, unreadable, or not what it should be (a cube prior, a latent prior)."""


@contextmanager
def atomic_file(path: Union[str, Path], suffix: Optional[str] = None) -> Iterator[Path]:
    """A temporary path next to ``path`` to write to; renamed over ``path`` (``os.replace``) when the block ends
    without an exception, removed when it raises.

    ``suffix`` is the temporary file's ending (default ``path``'s own), for writers that choose the format by it
    (an encoder, ``savefig``). The parent folder is created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ending = path.suffix if suffix is None else suffix
    tmp = path.with_name(f".{path.stem if ending else path.name}.tmp-{os.getpid()}{ending}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: Union[str, Path], text: str, encoding: str = "utf8") -> Path:
    """Write ``text`` to ``path`` atomically (:func:`atomic_file`)."""
    path = Path(path)
    with atomic_file(path) as tmp:
        tmp.write_text(text, encoding)
    return path


def atomic_write_json(path: Union[str, Path], data: Any, **dump_kwargs: Any) -> Path:
    """``json.dumps(data, indent=2, **dump_kwargs)`` written to ``path`` atomically; the text is made before the file
    is touched, so data that JSON cannot hold leaves ``path`` as it was."""
    return atomic_write_text(path, json.dumps(data, **{"indent": 2, **dump_kwargs}))


def atomic_save(obj: Any, path: Union[str, Path]) -> Path:
    """``torch.save`` to a temporary file next to ``path``, then rename it over ``path`` (:func:`atomic_file`)."""
    path = Path(path)
    with atomic_file(path) as tmp:
        torch.save(obj, tmp)
    return path


@contextmanager
def atomic_folder(
    directory: Union[str, Path], may_replace: Optional[Callable[[Path], bool]] = None, refusal: str = ""
) -> Iterator[Path]:
    """A new temporary folder next to ``directory`` to fill; when the block ends without an exception it takes
    ``directory``'s place (an old ``directory``, or a file of that name, is moved aside first and deleted only after
    the swap), when it raises it is deleted and ``directory`` is left as it was.

    ``may_replace(directory)`` decides whether an existing ``directory`` may be replaced (default: always); when it
    says no, :class:`CheckpointError` with ``refusal`` (or a default message) is raised before anything is written.
    """
    directory = Path(directory)
    if directory.exists() and may_replace is not None and not may_replace(directory):
        raise CheckpointError(refusal or f"{directory} exists and is not what this writes; not overwriting it")
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = directory.parent / f".{directory.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()  # with the umask's permissions, as a folder made in place would have (mkdtemp's are 0700)
    try:
        yield tmp
        old = None
        if directory.exists():
            old = directory.parent / f".{directory.name}.old-{os.getpid()}"
            _remove(old)
            directory.rename(old)
        tmp.rename(directory)
        if old is not None:
            _remove(old)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink()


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


def read_json(path: Union[str, Path], error: type[Prob3dError] = DataError) -> Any:
    """The JSON document at ``path``. A file that is missing, unreadable or not valid JSON (a truncated copy, say)
    raises ``error`` (a :class:`DataError` unless the caller names its own class) with one line naming the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise error(f"{path}: cannot be read ({getattr(err, 'strerror', None) or err})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise error(
            f"{path}: not valid JSON ({err.msg} at line {err.lineno}, column {err.colno}); is the file complete?"
        ) from None
