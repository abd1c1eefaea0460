"""Which nerfstudio methods the deduced uncertainty supports, and loading a run for it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prob3d_plugins.common.errors import Prob3dError

SUPPORTED_METHODS = (
    "nerfacto",
    "nerfacto-big",
    "nerfacto-huge",
    "mipnerf",
    "kplanes",
    "kplanes-small",
    "nerfbusters",
    "nerfbusters-small",
    "disentangled-nerf",
    "disentangled-nerf-small",
)
"""Method names (``config.method_name``) whose model renders ``rgb``/``depth`` (mip-NeRF: ``rgb_fine`` /
``depth_fine``, its last pass) from one radiance field ``model.field`` (plus the disentangled model's background
volumes) on per-ray samples ``[rays, samples]``."""

REFUSED_METHODS = {
    "instant-ngp": "its nerfacc sampler packs a varying number of samples per ray, while the per-ray Jacobians need "
    "[rays, samples] (and nerfacc's occupancy-grid sampling has no CPU kernels)",
    "instant-ngp-bounded": "its nerfacc sampler packs a varying number of samples per ray, while the per-ray "
    "Jacobians need [rays, samples] (and nerfacc's occupancy-grid sampling has no CPU kernels)",
}
"""Methods refused with the reason (printed in the one-line error)."""


class UnsupportedRunError(Prob3dError, ValueError):
    """A run the uncertainty commands cannot handle; the message is printed as a one-line error."""


def read_run_config(config_path: Path) -> Any:
    """The ``TrainerConfig`` of a run, checked to be of a supported method (before any data is loaded)."""
    import yaml

    config_path = Path(config_path)
    if not config_path.is_file():
        raise UnsupportedRunError(f"{config_path}: no such config file")
    try:
        config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    except Exception as err:  # noqa: BLE001 - any parse failure is bad input
        raise UnsupportedRunError(f"{config_path}: not a nerfstudio run config ({type(err).__name__})") from err
    method = getattr(config, "method_name", None)
    if method is None or not hasattr(config, "pipeline"):
        raise UnsupportedRunError(f"{config_path}: not a nerfstudio run config")
    base = getattr(getattr(config.pipeline, "model", None), "base", None)  # a cleaned run: its base model's method
    if method in REFUSED_METHODS:
        raise UnsupportedRunError(f"{config_path}: method {method!r} is not supported: {REFUSED_METHODS[method]}")
    if method not in SUPPORTED_METHODS:
        raise UnsupportedRunError(
            f"{config_path}: method {method!r} is not supported; supported: {', '.join(SUPPORTED_METHODS)}"
        )
    if base is not None:
        raise UnsupportedRunError(f"{config_path}: this run is already cleaned; use its source run")
    return config


def load_pipeline(config_path: Path):
    """(config, pipeline, checkpoint path) of a supported run (:func:`read_run_config` first), loaded as ``ns-eval``
    loads it (:func:`prob3d_plugins.common.runs.load_run`, test mode)."""
    from prob3d_plugins.common.runs import load_run

    read_run_config(config_path)
    return load_run(Path(config_path), "test")
