"""``prob3d-scene``: nerfstudio-data with the defaults our toy scenes need, plus their extra ground truth.

Our scenes are ordinary nerfstudio-data folders, so ``nerfstudio-data --eval-mode filename
--depth-unit-scale-factor 1 --orientation-method none --center-method none`` reads them too. This parser sets
those defaults (the poses are then only scaled to fit the unit box) and also passes the exact ground
truth that nerfstudio-data ignores to the model through ``DataparserOutputs.metadata``:

- ``normal_filenames``: world-space normals (``.npy``, in the scene's original world frame; rotate them by
  ``dataparser_transform[:3, :3]`` to get the parser's frame);
- ``foreground_mask_filenames``: foreground masks (``.png``; *not* a sampling mask);
- ``background_filenames`` / ``background_depth_filenames``: object-removal ground truth, when present;
- ``depth_convention``: ``"z"`` (depth along the optical axis, in scene units, 0 = no surface);
- ``bounded_scene``: True: every surface of a toy scene lies inside the unit scene box, cameras included.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Type

from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.data.dataparsers.nerfstudio_dataparser import Nerfstudio, NerfstudioDataParserConfig

from prob3d_plugins.common.files import read_json

EXTRA_KEYS = {
    "normal_file_path": "normal_filenames",
    "foreground_mask_path": "foreground_mask_filenames",
    "background_file_path": "background_filenames",
    "background_depth_file_path": "background_depth_filenames",
}


@dataclass
class Prob3dSceneDataParserConfig(NerfstudioDataParserConfig):
    """Config of the ``prob3d-scene`` parser (nerfstudio-data defaults changed for ``prob3d-make-scene`` output)."""

    _target: Type = field(default_factory=lambda: Prob3dScene)
    """Target class to instantiate."""
    eval_mode: Literal["fraction", "filename", "interval", "all"] = "filename"
    """Split by filename: ``frame_train_*`` trains, ``frame_eval_*`` (the second capture) evaluates."""
    depth_unit_scale_factor: float = 1.0
    """Our depths are stored in scene units, not millimetres."""
    orientation_method: Literal["pca", "up", "vertical", "none"] = "none"
    """Our worlds are already z-up; nerfstudio's "up" would tilt them by the cameras' mean up vector."""
    center_method: Literal["poses", "focus", "none"] = "none"
    """Our scenes are centred on the object; centring on the cameras of a one-sided capture would push the room out
    of the scene box."""


class Prob3dScene(Nerfstudio):
    """nerfstudio-data plus the ground-truth file lists of our scenes (see the module docstring)."""

    config: Prob3dSceneDataParserConfig

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> DataparserOutputs:
        root = self.config.data if self.config.data.is_dir() else self.config.data.parent
        meta_path = self.config.data if self.config.data.suffix == ".json" else root / "transforms.json"
        meta = read_json(meta_path)  # before nerfstudio reads it: a truncated file is one line naming it
        outputs = super()._generate_dataparser_outputs(split, **kwargs)
        frames = {Path(f["file_path"]).name: f for f in meta["frames"]}
        extra: dict = {"depth_convention": "z", "bounded_scene": True}
        for key, name in EXTRA_KEYS.items():
            entries = [frames.get(p.name, {}).get(key) for p in outputs.image_filenames]
            if all(e is not None for e in entries):
                extra[name] = [root / e for e in entries]
        outputs.metadata = {**outputs.metadata, **extra}
        return outputs
