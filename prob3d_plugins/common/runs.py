"""A trained nerfstudio run, as prob3d's tools take it: ``--load-config RUN/config.yml``, checked by
:func:`check_load_config` and loaded for rendering or evaluation by :func:`load_pipeline`."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Literal, Optional

from prob3d_plugins.common.errors import CLIError

__all__ = ["check_load_config", "load_pipeline", "load_run"]


def check_load_config(path: Optional[Path], flag: str = "--load-config") -> Path:
    """``path`` if it is a file; else a :class:`~prob3d_plugins.common.errors.CLIError` that names the flag and what
    it wants."""
    if path is None:
        raise CLIError(f"{flag} is required: the config.yml of a trained run")
    path = Path(path)
    if path.is_dir() and (path / "config.yml").is_file():
        raise CLIError(f"{flag} {path}: a run folder; give its config.yml ({path / 'config.yml'})")
    if not path.is_file():
        raise CLIError(f"{flag} {path}: not found (give the config.yml of a trained run)")
    return path


def load_run(
    config: Path,
    test_mode: Literal["test", "val", "inference"] = "test",
    flag: str = "--load-config",
    update_config_callback: Optional[Callable[[Any], Any]] = None,
) -> tuple[Any, Any, Path]:
    """(config, pipeline, checkpoint path) of the run whose ``config.yml`` is ``config`` (checked first; ``flag``
    names it in the error), with its newest checkpoint, in eval mode: nerfstudio's ``eval_setup``, as ``ns-eval``
    loads a run. The compat fixes are applied first, so a library call behaves as the command line does.
    ``update_config_callback`` edits the loaded config before the pipeline is built (``eval_setup``'s hook)."""
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.common import compat

    compat.apply()
    loaded, pipeline, checkpoint, _ = eval_setup(
        check_load_config(config, flag), test_mode=test_mode, update_config_callback=update_config_callback
    )
    return loaded, pipeline, checkpoint


def load_pipeline(config: Path, test_mode: Literal["test", "val", "inference"] = "test", flag: str = "--load-config"):
    """The pipeline of :func:`load_run`."""
    return load_run(config, test_mode, flag)[1]
