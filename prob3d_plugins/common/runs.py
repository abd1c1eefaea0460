"""A trained nerfstudio run, as prob3d's tools take it: ``--load-config RUN/config.yml``, checked by
:func:`check_load_config` and loaded for rendering or evaluation by :func:`load_pipeline`."""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

from prob3d_plugins.common.errors import CLIError

__all__ = ["check_load_config", "load_pipeline"]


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


def load_pipeline(config: Path, test_mode: Literal["test", "val", "inference"] = "test", flag: str = "--load-config"):
    """The pipeline of the run whose ``config.yml`` is ``config`` (checked first; ``flag`` names it in the error),
    with its newest checkpoint, in eval mode (nerfstudio's ``eval_setup``). The compat fixes are applied first, so a
    library call behaves as the command line does."""
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.common import compat

    compat.apply()
    _, pipeline, _, _ = eval_setup(check_load_config(config, flag), test_mode=test_mode)  # in eval mode
    return pipeline
