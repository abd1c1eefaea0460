"""Blender and D-NeRF parsers with the K-Planes reference's scene box and backgrounds (``kplanes-blender-data``,
``kplanes-dnerf-data``).

They are nerfstudio's ``blender-data`` / ``dnerf-data`` with two changes that the K-Planes reference
(sarafridov/K-Planes) makes for these datasets:

- the scene box is ``+-1.3`` (``scene_bound``) instead of nerfstudio's ``+-1.5``, so a grid of the same resolution has
  finer cells on the object (the reference's synthetic and D-NeRF loaders use a radius of 1.3);
- ``alpha_color`` defaults to ``None``: images keep their alpha channel, so the model trains on random backgrounds
  against the RGBA ground truth and evaluates on white, as the reference does (with a colour set, nerfstudio
  composites the images on it before the model sees them).

They also exist because nerfstudio's ``DNeRFDataParserConfig.alpha_color`` is typed ``str``: with tyro >= 1.0 a
method whose default is ``DNeRFDataParserConfig(alpha_color=None)`` fails to parse (``--help`` included), since
that default matches no registered dataparser subcommand. This parser types the field ``Optional[str]``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Optional, Type

import torch
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.data.dataparsers.blender_dataparser import Blender, BlenderDataParserConfig
from nerfstudio.data.dataparsers.dnerf_dataparser import DNeRF, DNeRFDataParserConfig
from nerfstudio.data.scene_box import SceneBox

from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.common.files import read_json


def _with_box(outputs: DataparserOutputs, bound: float) -> DataparserOutputs:
    """The outputs with the scene box replaced by the cube ``[-bound, bound]^3``."""
    if not bound > 0:
        raise ConfigError(f"scene_bound must be positive, got {bound}")
    aabb = torch.tensor([[-bound] * 3, [bound] * 3], dtype=torch.float32)
    return dataclasses.replace(outputs, scene_box=SceneBox(aabb=aabb))


@dataclass
class KPlanesBlenderDataParserConfig(BlenderDataParserConfig):
    """nerfstudio's Blender parser with the K-Planes reference's box (+-1.3) and RGBA images (``alpha_color=None``)."""

    _target: Type = field(default_factory=lambda: KPlanesBlender)
    """Target class to instantiate."""
    alpha_color: Optional[str] = None
    """Background to composite the images on before training; None keeps the alpha channel (the reference's
    random-background training)."""
    scene_bound: float = 1.3
    """Half-size of the cubic scene box, in the units of the (scaled) poses; multiplied by ``scale_factor``."""


class KPlanesBlender(Blender):
    """Blender data in the K-Planes reference's box."""

    config: KPlanesBlenderDataParserConfig

    def _generate_dataparser_outputs(self, split: str = "train") -> DataparserOutputs:
        read_json(self.config.data / f"transforms_{split}.json")  # nerfstudio's reader would end in a traceback
        outputs = super()._generate_dataparser_outputs(split)
        return _with_box(outputs, self.config.scene_bound * self.config.scale_factor)


@dataclass
class KPlanesDNeRFDataParserConfig(DNeRFDataParserConfig):
    """nerfstudio's D-NeRF parser with the K-Planes reference's box (+-1.3) and RGBA images (``alpha_color=None``)."""

    _target: Type = field(default_factory=lambda: KPlanesDNeRF)
    """Target class to instantiate."""
    alpha_color: Optional[str] = None  # type: ignore[assignment]
    """Background to composite the images on before training; None keeps the alpha channel (the reference's
    random-background training)."""
    scene_bound: float = 1.3
    """Half-size of the cubic scene box, in the units of the (scaled) poses; multiplied by ``scale_factor``."""


class KPlanesDNeRF(DNeRF):
    """D-NeRF data in the K-Planes reference's box."""

    config: KPlanesDNeRFDataParserConfig

    def _generate_dataparser_outputs(self, split: str = "train") -> DataparserOutputs:
        read_json(self.config.data / f"transforms_{split}.json")  # nerfstudio's reader would end in a traceback
        outputs = super()._generate_dataparser_outputs(split)
        return _with_box(outputs, self.config.scene_bound * self.config.scale_factor)
