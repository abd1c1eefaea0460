"""Where the shipped assets are: the demo scene and the trained cube prior, found through the installed package.

The files live in ``data/`` at the top of the repository (with ``data/README.md`` recording the command that made
each). The package reaches them through ``prob3d_plugins/data`` (a link to ``../data`` in a checkout, a real folder in
an installed wheel: ``pyproject.toml`` ships ``data/**`` as package data), so :func:`asset_path` gives the same
answer for an editable install, a ``pip install .`` and a wheel, and never depends on the working directory.
``PROB3D_DATA=DIR`` points it at another copy of the assets.

Configs refer to a shipped asset by its name (for example ``None`` for "the shipped cube prior"), not by its
path, so a saved ``config.yml`` records no checkout or site-packages path.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from prob3d_plugins.common.errors import Prob3dError

__all__ = ["DATA_ENV_VAR", "AssetMissingError", "CUBE_PRIOR", "DEMO_SCENE", "asset_path", "data_root"]

DATA_ENV_VAR = "PROB3D_DATA"
"""Environment variable naming a folder to use instead of the installed assets."""
CUBE_PRIOR = "cube_prior"
"""The shipped Nerfbusters cube prior, relative to the assets folder: a diffusers-format folder
(:meth:`prob3d_plugins.nerfbusters.cube_prior.CubePrior.save_pretrained`)."""
DEMO_SCENE = "demo"
"""The shipped two-video demo scene, relative to the assets folder."""


class AssetMissingError(Prob3dError, FileNotFoundError):
    """A shipped asset is not where the installed package keeps it."""


def data_root() -> Path:
    """The assets folder: ``$PROB3D_DATA`` when set, else ``prob3d_plugins/data`` of the imported package."""
    override = os.environ.get(DATA_ENV_VAR)
    if override:
        return Path(override).expanduser()
    return Path(str(resources.files("prob3d_plugins") / "data"))


def asset_path(name: str) -> Path:
    """The path of the shipped asset ``name`` (e.g. :data:`CUBE_PRIOR`); a one-line error when it is missing."""
    path = data_root() / name
    if not path.exists():
        raise AssetMissingError(
            f"shipped asset {name!r} is missing: {path} does not exist (reinstall prob3d, or set {DATA_ENV_VAR} to a "
            "folder holding it)"
        )
    return path
