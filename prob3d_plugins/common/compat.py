"""Compatibility fixes that let nerfstudio 1.1.5 run on today's stack (torch >= 2.6, offline machines, no CUDA).

How the fixes are applied
-------------------------
Every prob3d entry-point module runs ``from prob3d_plugins.common import compat; compat.apply()`` when it is imported.
nerfstudio imports those modules from ``discover_methods()`` / ``discover_dataparsers()``, i.e. while
nerfstudio itself is still being imported (dataparser discovery starts inside
``nerfstudio.data.datamanagers.base_datamanager``), so the fixes are in place before ``ns-train``, ``ns-eval``,
``ns-render`` or the viewer parse their command line. Because of that, ``apply()`` never imports a nerfstudio
module that may be half-initialised: it patches what is already defined and defers the rest (the
``VanillaPipeline`` patch is made when the first LPIPS placeholder is built, which happens inside
``VanillaPipeline.__init__``; the ``Trainer`` check when the first ``MachineConfig`` is built, if
``nerfstudio.engine.trainer`` was still loading).
``apply()`` is idempotent: calling it again only re-scans for modules and classes that appeared since the last
call. Call it yourself when you use nerfstudio as a library without going through the plugin registry. The fixes
are process-wide once applied, and each one is inert where it is not needed (see ``docs/compat.md``, which lists
every fix, where it applies and how to turn it off).

The fixes
---------
``torch_load``
    torch >= 2.6 loads with ``weights_only=True`` by default. nerfstudio checkpoints (``Trainer.save_checkpoint``)
    hold numpy float64 learning rates in the optimizer and scheduler states, so ``ns-eval``, ``ns-render`` and
    ``--load-dir`` resume fail with ``Unsupported global: numpy.core.multiarray.scalar`` (nerfstudio #3683).
    The fix does *not* turn ``weights_only`` off; it allowlists (``torch.serialization.add_safe_globals``) just the
    numpy globals such checkpoints contain: the scalar reconstructor under its numpy-2 name
    ``numpy._core.multiarray.scalar`` and its numpy-1 name ``numpy.core.multiarray.scalar``, ``numpy.dtype`` and
    the concrete ``numpy.dtypes.*DType`` classes (except ``ObjectDType``). Arbitrary objects still fail to load.
``lpips``
    torchmetrics' LPIPS downloads torchvision's backbone weights (AlexNet: ``alexnet-owt-7be5be79.pth``) into
    ``torch.hub.get_dir()/checkpoints`` when a model is built, so nerfstudio's models cannot even be constructed
    offline (nerfstudio #2415). The name ``LearnedPerceptualImagePatchSimilarity`` in ``torchmetrics.image``,
    ``torchmetrics.image.lpip`` and every imported ``nerfstudio.*`` module is rebound to :class:`OfflineLPIPS`
    (:func:`offline_lpips_class`), a *subclass* of torchmetrics' class, so ``isinstance`` checks keep working. It is
    the real metric when the weights file is already on disk; otherwise it is built without its backbone, returns
    NaN and warns once, naming the file to fetch and where to put it. ``VanillaPipeline``'s evaluation methods then
    drop every ``*lpips*`` entry of a model holding such a stand-in, so LPIPS is left out of the metrics (and of
    ``ns-eval``'s json) instead of being reported as NaN. To get LPIPS back, download the file on a networked machine
    and copy it into that folder (set ``TORCH_HOME`` to move the folder); no hash check is made on a cached file.
``device``
    nerfstudio's ``MachineConfig.device_type`` defaults to ``"cuda"``, so ``ns-train <method>`` fails on a machine
    without CUDA. With the fix the *default* is :func:`prob3d_plugins.common.device.resolve_device`'s automatic choice:
    ``"cuda"`` when CUDA is available, else ``"cpu"`` (the dataclass field's default, which tyro shows, and every
    ``MachineConfig()`` built without a ``device_type``). An *explicit* device is kept as given, never changed: a
    ``MachineConfig(device_type="cuda")`` built in Python, ``--machine.device-type cuda`` on the command line (tyro
    passes it to the constructor) or a ``config.yml`` that says ``cuda`` (``--load-config``) all reach nerfstudio's
    ``Trainer``, whose ``__init__`` first checks the device and, without CUDA, stops with one line
    (:class:`~prob3d_plugins.common.device.DeviceUnavailableError`). ``sys.argv`` is never read, so the rule is the
    same in a notebook and on the command line. With CUDA available nothing changes. ``ns-eval`` and ``ns-render``
    do not use ``device_type`` (nerfstudio's ``eval_setup`` picks CUDA when available itself).

One-line errors
---------------
In nerfstudio's own commands (:func:`in_nerfstudio_command`: a ``nerfstudio.scripts.*`` module is loaded),
``apply()`` also installs :func:`prob3d_plugins.common.errors.install_one_line_errors`, so an uncaught prob3d error
prints as its one line (``PROB3D_TRACEBACK=1`` shows the traceback), and notes method names that another installed
plugin registers too. It is not a compatibility fix and has no switch of its own beyond that variable.

Turning fixes off
-----------------
Set ``PROB3D_DISABLE_COMPAT`` before nerfstudio starts: ``all`` (or ``1``/``true``) disables every fix, or give a
comma-separated list of fix names, e.g. ``PROB3D_DISABLE_COMPAT=lpips,device``. Fixes already applied in a
running process are not undone.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
import threading
import warnings
from pathlib import Path
from types import ModuleType
from typing import Any, Callable
from urllib.parse import urlparse

import torch
from torch import Tensor, nn

from prob3d_plugins.common.device import DeviceUnavailableError, default_device_type, resolve_device
from prob3d_plugins.common.errors import install_one_line_errors

__all__ = [
    "DISABLE_ENV_VAR",
    "DeviceUnavailableError",
    "FIX_NAMES",
    "LPIPSUnavailableWarning",
    "apply",
    "default_device_type",
    "disabled_fixes",
    "in_nerfstudio_command",
    "lpips_available",
    "lpips_weights_path",
    "lpips_weights_url",
    "offline_lpips",
    "offline_lpips_class",
    "torch_load_safe_globals",
]

DISABLE_ENV_VAR = "PROB3D_DISABLE_COMPAT"
"""Environment variable that turns fixes off ("all"/"1", or a comma list of :data:`FIX_NAMES`)."""

FIX_NAMES: tuple[str, ...] = ("torch_load", "lpips", "device")
"""Names of the individual fixes, as accepted by :data:`DISABLE_ENV_VAR`."""

_LOCK = threading.RLock()
_MARK = "_prob3d_compat_patched"
_ALL_WORDS = {"all", "1", "true", "yes", "on"}


# ----------------------------------------------------------------------------------------------------------------------
# Switches
# ----------------------------------------------------------------------------------------------------------------------


def disabled_fixes() -> frozenset[str]:
    """Return the fix names disabled through the ``PROB3D_DISABLE_COMPAT`` environment variable.

    Unknown names are reported with a warning and otherwise ignored.
    """
    raw = os.environ.get(DISABLE_ENV_VAR, "").strip().lower()
    if not raw or raw in {"0", "false", "no", "off", "none"}:
        return frozenset()
    if raw in _ALL_WORDS:
        return frozenset(FIX_NAMES)
    names = {part.strip() for part in raw.split(",") if part.strip()}
    if names & _ALL_WORDS:
        return frozenset(FIX_NAMES)
    unknown = names.difference(FIX_NAMES)
    if unknown:
        warnings.warn(
            f"{DISABLE_ENV_VAR}: unknown fix name(s) {sorted(unknown)}; known names are {list(FIX_NAMES)}",
            stacklevel=2,
        )
    return frozenset(names & set(FIX_NAMES))


def apply() -> dict[str, bool]:
    """Apply every compatibility fix that is not disabled; safe to call any number of times.

    Returns:
        A mapping from fix name to whether that fix is active after this call.
    """
    disabled = disabled_fixes()
    result: dict[str, bool] = {}
    with _LOCK:
        for name, fix in (("torch_load", _fix_torch_load), ("lpips", _fix_lpips), ("device", _fix_device)):
            if name in disabled:
                result[name] = False
                continue
            fix()
            result[name] = True
        if in_nerfstudio_command():
            install_one_line_errors()
            from prob3d_plugins.common.plugin_conflicts import note_method_conflicts

            note_method_conflicts()
    return result


def in_nerfstudio_command() -> bool:
    """Whether this process runs one of nerfstudio's commands (``ns-train``, ``ns-eval``, ``ns-render``, the viewer,
    ...): one of the ``nerfstudio.scripts.*`` modules, which only the commands import, is loaded (possibly still
    loading: ``apply()`` runs during its imports). Decides where the one-line error hook goes; ``sys.argv`` is not
    read."""
    return any(name.startswith("nerfstudio.scripts.") for name in list(sys.modules))


# ----------------------------------------------------------------------------------------------------------------------
# (a) torch.load allowlist
# ----------------------------------------------------------------------------------------------------------------------


def _numpy_scalar_reconstructor() -> Callable[..., Any] | None:
    import numpy as np

    for modname in ("numpy._core.multiarray", "numpy.core.multiarray"):
        try:
            module = __import__(modname, fromlist=["scalar"])
        except ImportError:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            scalar = getattr(module, "scalar", None)
        if scalar is not None:
            return scalar
    return getattr(np, "_scalar_reconstructor", None)


def torch_load_safe_globals() -> list[Any]:
    """Return the numpy globals that the ``torch_load`` fix allowlists for ``weights_only`` loading.

    Entries are either objects or ``(object, "dotted.name")`` pairs, as ``torch.serialization.add_safe_globals``
    accepts them.
    """
    import numpy as np

    entries: list[Any] = []
    scalar = _numpy_scalar_reconstructor()
    if scalar is not None:
        # numpy 2 pickles it as numpy._core.multiarray.scalar, numpy 1 as numpy.core.multiarray.scalar.
        entries += [(scalar, "numpy._core.multiarray.scalar"), (scalar, "numpy.core.multiarray.scalar")]
    entries.append(np.dtype)
    dtypes_mod = getattr(np, "dtypes", None)
    if dtypes_mod is not None:
        for attr in sorted(dir(dtypes_mod)):
            cls = getattr(dtypes_mod, attr)
            if attr.endswith("DType") and attr != "ObjectDType" and isinstance(cls, type) and issubclass(cls, np.dtype):
                entries.append(cls)
    return entries


def _fix_torch_load() -> None:
    add = getattr(torch.serialization, "add_safe_globals", None)
    if add is None:  # torch < 2.4 has no weights_only allowlist and does not default to weights_only
        return
    add(torch_load_safe_globals())


# ----------------------------------------------------------------------------------------------------------------------
# (b) offline LPIPS
# ----------------------------------------------------------------------------------------------------------------------

_LPIPS_WEIGHTS_ENUMS = {"alex": "AlexNet_Weights", "vgg": "VGG16_Weights", "squeeze": "SqueezeNet1_1_Weights"}
_LPIPS_FALLBACK_URLS = {
    "alex": "https://download.pytorch.org/models/alexnet-owt-7be5be79.pth",
    "vgg": "https://download.pytorch.org/models/vgg16-397923af.pth",
    "squeeze": "https://download.pytorch.org/models/squeezenet1_1-b8a52dc0.pth",
}
_LPIPS_NAME = "LearnedPerceptualImagePatchSimilarity"
_REAL_LPIPS: type | None = None
_WARNED_LPIPS: set = set()
_LPIPS_ACTIVE = False


class LPIPSUnavailableWarning(UserWarning):
    """Warned (once per process and backbone) when LPIPS is replaced by a placeholder for lack of weights."""


def lpips_weights_url(net_type: str = "alex") -> str:
    """Return the torchvision URL of the backbone weights LPIPS needs for ``net_type`` ("alex", "vgg", "squeeze")."""
    if net_type not in _LPIPS_WEIGHTS_ENUMS:
        raise ValueError(f"net_type must be one of {sorted(_LPIPS_WEIGHTS_ENUMS)}, got {net_type!r}")
    try:
        import torchvision.models

        return str(getattr(torchvision.models, _LPIPS_WEIGHTS_ENUMS[net_type]).DEFAULT.url)
    except (ImportError, AttributeError):
        return _LPIPS_FALLBACK_URLS[net_type]


def lpips_weights_path(net_type: str = "alex") -> Path:
    """Return where ``torch.hub`` (and so torchvision) looks for the LPIPS backbone weights of ``net_type``.

    That is ``Path(torch.hub.get_dir()) / "checkpoints" / <file name of the download URL>``; it follows
    ``TORCH_HOME`` at call time.
    """
    filename = os.path.basename(urlparse(lpips_weights_url(net_type)).path)
    return Path(torch.hub.get_dir()) / "checkpoints" / filename


def lpips_available(net_type: str = "alex") -> bool:
    """Return whether the real LPIPS metric can be built without network access (backbone weights on disk)."""
    try:
        import torchmetrics.image.lpip  # noqa: F401
    except ImportError:
        return False
    return lpips_weights_path(net_type).is_file()


def _real_lpips_class() -> type:
    global _REAL_LPIPS
    if _REAL_LPIPS is None:
        import torchmetrics.image.lpip as lpip_mod

        candidate = getattr(lpip_mod, _LPIPS_NAME)
        if getattr(candidate, "is_placeholder", None) is not None:  # pragma: no cover - module state tampered with
            raise RuntimeError("the real torchmetrics LPIPS class is no longer reachable")
        _REAL_LPIPS = candidate
    return _REAL_LPIPS


_OFFLINE_LPIPS: type | None = None


def offline_lpips_class() -> type:
    """Return :class:`OfflineLPIPS`: a subclass of torchmetrics' ``LearnedPerceptualImagePatchSimilarity``.

    With the backbone weights on disk (:func:`lpips_weights_path`) an instance *is* the real metric (same
    ``__init__``, ``update`` and ``compute``). Without them it is built without its backbone, so nothing is
    downloaded: ``forward`` and ``compute`` return NaN, ``update`` ignores its batch, ``is_placeholder`` is True,
    and one warning names the file to fetch. Being a subclass, ``isinstance(metric,
    LearnedPerceptualImagePatchSimilarity)`` holds either way. The class is made on first use, because torchmetrics
    is imported lazily.
    """
    global _OFFLINE_LPIPS
    with _LOCK:
        if _OFFLINE_LPIPS is not None:
            return _OFFLINE_LPIPS
        real = _real_lpips_class()
        from torchmetrics import Metric

        class OfflineLPIPS(real):  # type: ignore[misc, valid-type]
            """torchmetrics' LPIPS that never downloads: the real metric when the backbone weights are on disk,
            otherwise a NaN-valued stand-in (``is_placeholder``); see :func:`offline_lpips_class`."""

            is_placeholder: bool = False

            def __init__(
                self, net_type: str = "alex", reduction: Any = "mean", normalize: bool = False, **kwargs: Any
            ) -> None:
                if lpips_available(net_type):
                    super().__init__(net_type=net_type, reduction=reduction, normalize=normalize, **kwargs)
                    return
                if net_type not in _LPIPS_WEIGHTS_ENUMS:
                    raise ValueError(f"net_type must be one of {sorted(_LPIPS_WEIGHTS_ENUMS)}, got {net_type!r}")
                Metric.__init__(self, **kwargs)  # the metric machinery without the backbone that would download
                self.is_placeholder = True
                self.net_type = net_type
                self.reduction = reduction
                self.normalize = normalize
                _warn_lpips_missing(net_type)
                if _LPIPS_ACTIVE:
                    _patch_pipeline_metrics()

            def forward(self, img1: Tensor, img2: Tensor | None = None) -> Tensor:  # type: ignore[override]
                """The real LPIPS, or a NaN scalar on the device of ``img1`` without the backbone weights."""
                if self.is_placeholder:
                    return torch.full((), float("nan"), device=img1.device if isinstance(img1, Tensor) else None)
                return super().forward(img1, img2)

            def update(self, img1: Tensor, img2: Tensor) -> None:  # type: ignore[override]
                """The real update, or nothing without the backbone weights."""
                if not self.is_placeholder:
                    super().update(img1, img2)

            def compute(self) -> Tensor:  # type: ignore[override]
                """The real value, or NaN without the backbone weights."""
                if self.is_placeholder:
                    return torch.tensor(float("nan"))
                return super().compute()

            def extra_repr(self) -> str:
                """Name the missing backbone of a stand-in."""
                if self.is_placeholder:
                    return f"net_type={self.net_type!r}, unavailable (missing {lpips_weights_path(self.net_type).name})"
                return super().extra_repr()

        OfflineLPIPS.__module__ = __name__
        _OFFLINE_LPIPS = OfflineLPIPS
        return OfflineLPIPS


def _warn_lpips_missing(net_type: str) -> None:
    with _LOCK:
        if net_type in _WARNED_LPIPS:
            return
        _WARNED_LPIPS.add(net_type)
    path = lpips_weights_path(net_type)
    warnings.warn(
        f"LPIPS is unavailable and will be left out of the metrics: torchvision's '{net_type}' backbone weights "
        f"'{path.name}' are not in '{path.parent}' and are not downloaded (offline). To enable LPIPS, download "
        f"{lpips_weights_url(net_type)} on a machine with network access and place it as '{path}' "
        f"(the folder is torch.hub.get_dir()/checkpoints; set TORCH_HOME to change it).",
        LPIPSUnavailableWarning,
        stacklevel=3,
    )


def offline_lpips(*args: Any, **kwargs: Any) -> nn.Module:
    """Build an :class:`OfflineLPIPS` (see :func:`offline_lpips_class`); same arguments as torchmetrics' class."""
    return offline_lpips_class()(*args, **kwargs)


def _uses_lpips_placeholder(module: Any) -> bool:
    return isinstance(module, nn.Module) and any(getattr(m, "is_placeholder", False) is True for m in module.modules())


def _drop_lpips(metrics: Any) -> Any:
    if isinstance(metrics, dict):
        for key in [k for k in metrics if isinstance(k, str) and "lpips" in k]:
            del metrics[key]
    return metrics


def _wrap_dropping_lpips(method: Callable[..., Any], returns_tuple: bool) -> Callable[..., Any]:
    @functools.wraps(method)
    def wrapper(self: Any, *args: Any, **kwargs: Any) -> Any:
        out = method(self, *args, **kwargs)
        if _uses_lpips_placeholder(getattr(self, "model", None)):
            _drop_lpips(out[0] if returns_tuple and isinstance(out, tuple) else out)
        return out

    setattr(wrapper, _MARK, True)
    return wrapper


def _rebind_lpips_names() -> None:
    real = _real_lpips_class()
    offline = offline_lpips_class()
    for modname, module in list(sys.modules.items()):
        if not isinstance(module, ModuleType) or not modname.startswith(("torchmetrics", "nerfstudio")):
            continue
        if vars(module).get(_LPIPS_NAME) is real:
            setattr(module, _LPIPS_NAME, offline)


def _loaded_attr(modname: str, attr: str) -> Any:
    """Return ``attr`` of module ``modname`` if that module is imported and defines it (never imports anything).

    ``apply()`` runs while nerfstudio is importing itself (plugin discovery starts inside
    ``nerfstudio.data.datamanagers.base_datamanager``), so modules such as ``nerfstudio.pipelines.base_pipeline``
    may be absent or half-initialised at that moment; importing them from here would be a circular import.
    """
    module = sys.modules.get(modname)
    return getattr(module, attr, None) if module is not None else None


def _patch_pipeline_metrics() -> bool:
    """Make ``VanillaPipeline``'s evaluation methods drop LPIPS entries; returns whether the class was there."""
    pipeline_cls = _loaded_attr("nerfstudio.pipelines.base_pipeline", "VanillaPipeline")
    if not isinstance(pipeline_cls, type):
        return False
    for name, returns_tuple in (
        ("get_eval_image_metrics_and_images", True),
        ("get_average_image_metrics", False),
        ("get_average_eval_image_metrics", False),
    ):
        method = vars(pipeline_cls).get(name)
        if method is not None and not getattr(method, _MARK, False):
            setattr(pipeline_cls, name, _wrap_dropping_lpips(method, returns_tuple))
    return True


def _fix_lpips() -> None:
    global _LPIPS_ACTIVE
    try:
        import torchmetrics.image.lpip  # noqa: F401  (torchmetrics never imports nerfstudio: safe at any time)
    except ImportError:  # torchmetrics/torchvision missing: nothing to fix
        return
    _real_lpips_class()
    _rebind_lpips_names()
    _LPIPS_ACTIVE = True
    # If VanillaPipeline is not defined yet, the patch happens when the first placeholder is built, which is inside
    # VanillaPipeline.__init__ (model setup), so before any pipeline can report metrics.
    _patch_pipeline_metrics()


# ----------------------------------------------------------------------------------------------------------------------
# (c) device: MachineConfig.device_type defaults to CUDA when available, else the CPU; an explicit device is checked
# ----------------------------------------------------------------------------------------------------------------------

_DEVICE_OPTION = "--machine.device-type"


def _device_given(args: tuple, kwargs: dict, position: int) -> bool:
    return "device_type" in kwargs or len(args) > position


def _check_machine(machine: Any) -> None:
    """Stop with one line when ``machine.device_type`` names a device this machine does not have."""
    device_type = getattr(machine, "device_type", None)
    if not isinstance(device_type, str):
        return
    try:
        resolve_device(device_type, option=_DEVICE_OPTION)
    except DeviceUnavailableError as err:
        raise DeviceUnavailableError(
            f"machine.device_type is {device_type!r} (given as {_DEVICE_OPTION} {device_type}, as "
            f"MachineConfig(device_type={device_type!r}) or in the run's config.yml), but {err.reason}; use "
            f"{_DEVICE_OPTION} cpu, or leave it unset to use CUDA when it is available and the CPU otherwise",
            err.reason,
        ) from None


def _patch_trainer() -> bool:
    """Make ``Trainer.__init__`` check its machine's device first; returns whether the class was there."""
    trainer_cls = _loaded_attr("nerfstudio.engine.trainer", "Trainer")
    if not isinstance(trainer_cls, type):
        return False
    init = vars(trainer_cls).get("__init__")
    if init is None or getattr(init, _MARK, False):
        return True

    @functools.wraps(init)
    def __init__(self: Any, config: Any, *args: Any, **kwargs: Any) -> None:
        _check_machine(getattr(config, "machine", None))
        init(self, config, *args, **kwargs)

    setattr(__init__, _MARK, True)
    trainer_cls.__init__ = __init__  # type: ignore[method-assign]
    return True


def _fix_device() -> None:
    machine_cls = _loaded_attr("nerfstudio.configs.base_config", "MachineConfig")
    if machine_cls is None and "nerfstudio.configs.base_config" not in sys.modules:
        from nerfstudio.configs.base_config import MachineConfig as machine_cls
    if not isinstance(machine_cls, type):  # half-initialised right now: the next apply() call patches it
        return

    init = machine_cls.__init__
    if not getattr(init, _MARK, False):
        names = [f.name for f in dataclasses.fields(machine_cls) if f.init]
        if "device_type" not in names:  # pragma: no cover - another nerfstudio: nothing we know how to fix
            return
        position = names.index("device_type")
        default = default_device_type()
        # What tyro and dataclasses.fields() report as the default (nerfstudio's is "cuda").
        machine_cls.__dataclass_fields__["device_type"].default = default
        machine_cls.device_type = default  # type: ignore[attr-defined]

        @functools.wraps(init)
        def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
            if not _device_given(args, kwargs, position):
                kwargs["device_type"] = default_device_type()
            init(self, *args, **kwargs)
            _patch_trainer()  # nerfstudio.engine.trainer may still have been loading when apply() ran

        setattr(__init__, _MARK, True)
        machine_cls.__init__ = __init__  # type: ignore[method-assign]
    _patch_trainer()
