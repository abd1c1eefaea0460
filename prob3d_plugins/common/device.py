"""The one device rule of prob3d, used by every command, trainer and compat's ``MachineConfig`` fix.

:func:`resolve_device` turns a device name into a ``torch.device``:

- no name (``None``, ``""`` or ``"auto"``): this process's CUDA device (``cuda:<local_rank>``) when CUDA is
  available, else the CPU;
- an explicit name is kept as given and checked: ``"cuda"`` (``cuda:<local_rank>``) or ``"cuda:N"`` on a machine
  without CUDA (or without device N), or ``"mps"`` without MPS, is a :class:`DeviceUnavailableError` with a one-line
  message; it is never silently replaced by the CPU. A name torch does not know, or a device type prob3d does not
  run on, is a :class:`DeviceError`.

The rule is the same in a notebook and on the command line: nothing here reads ``sys.argv``.
"""

from __future__ import annotations

from typing import Optional

import torch

from prob3d_plugins.common.errors import Prob3dError

__all__ = ["AUTO", "DeviceError", "DeviceUnavailableError", "default_device_type", "resolve_device"]

AUTO = "auto"
"""The device name that means "CUDA when available, else the CPU" (as ``None`` does)."""
SUPPORTED_TYPES = ("cpu", "cuda", "mps")
"""Device types prob3d runs on (nerfstudio's ``MachineConfig.device_type`` choices)."""


class DeviceError(Prob3dError, ValueError):
    """A device name that torch does not know, or a device type that prob3d does not run on."""


class DeviceUnavailableError(DeviceError, RuntimeError):
    """An explicitly requested device (``cuda``, ``cuda:N``, ``mps``) that this machine does not have; ``reason``
    says why (e.g. "CUDA is not available on this machine (torch 2.x)")."""

    def __init__(self, message: str, reason: str = "") -> None:
        super().__init__(message)
        self.reason = reason


def _unavailable(name: str, option: str, why: str) -> DeviceUnavailableError:
    reason = f"{why} (torch {torch.__version__})"
    return DeviceUnavailableError(
        f"{option} {name} was asked for, but {reason}; use {option} cpu, or leave {option} unset to use CUDA when "
        "it is available and the CPU otherwise",
        reason,
    )


def resolve_device(
    name: Optional[str | torch.device] = None, local_rank: int = 0, option: str = "--device"
) -> torch.device:
    """The torch device for ``name`` (module docstring): None/"auto" picks CUDA when available, else the CPU.

    Args:
        name: a device name (``cpu``, ``cuda``, ``cuda:N``, ``mps``), a ``torch.device``, or None/``"auto"``.
        local_rank: the process's local rank; ``cuda`` without an index (and the automatic choice) means
            ``cuda:<local_rank>``.
        option: how the user gave ``name`` (a flag such as ``--device`` or ``--machine.device-type``); it is named
            in the error message.

    Raises:
        DeviceUnavailableError: an explicit CUDA/MPS device that this machine does not have (one line).
        DeviceError: a name torch does not parse, or a type outside :data:`SUPPORTED_TYPES`.
    """
    if name is None or (isinstance(name, str) and name.strip().lower() in ("", AUTO)):
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise DeviceError(f"{option} {name!r}: unknown device; use cpu, cuda, cuda:N or mps") from None
    if device.type not in SUPPORTED_TYPES:
        raise DeviceError(f"{option} {name!r}: unsupported device type {device.type!r}; use cpu, cuda, cuda:N or mps")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise _unavailable(str(name), option, "CUDA is not available on this machine")
        index = local_rank if device.index is None else device.index
        count = torch.cuda.device_count()
        if index >= count:
            raise _unavailable(str(name), option, f"this machine has {count} CUDA device(s), so no cuda:{index}")
        return torch.device("cuda", index)
    if device.type == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise _unavailable(str(name), option, "MPS is not available on this machine")
    return device


def default_device_type() -> str:
    """The device type of the automatic choice: ``"cuda"`` when CUDA is available, else ``"cpu"``."""
    return resolve_device(None).type
