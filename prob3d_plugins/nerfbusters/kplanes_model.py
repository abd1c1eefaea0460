"""Nerfbusters on a K-Planes base: the visibility loss and DSDS fine-tuning a K-Planes run.

DSDS and the visibility loss act on any density field (:mod:`prob3d_plugins.nerfbusters.terms`); nerfacto stays the
paper's base (:mod:`prob3d_plugins.nerfbusters.model`). On this project's 2-core CPU nerfacto's torch path gets 15-40
steps per 100 s, while ``kplanes-small`` converges on a toy scene in minutes, so a base that has reached its plateau
(where floaters are what is left to fix) exists here only on K-Planes. ``nerfbusters-kplanes(-small)`` fine-tunes a
``kplanes(-small)`` checkpoint exactly as ``nerfbusters`` fine-tunes nerfacto: same terms, same placement of cubes,
Adam 1e-2 without a schedule; the K-Planes photometric loss and its own regularisers stay on.

Builds on :mod:`prob3d_plugins.kplanes.model` (the field, sampler and losses of the base).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

from nerfstudio.cameras.rays import RayBundle
from torch import Tensor

from prob3d_plugins.kplanes.model import KPlanesModel, KPlanesModelConfig
from prob3d_plugins.nerfbusters.terms import NerfbustersTerms, NerfbustersTermsConfig

COMPATIBLE_KPLANES = ("kplanes", "kplanes-small", "nerfbusters-kplanes", "nerfbusters-kplanes-small")
"""Methods whose checkpoints hold a static K-Planes model (what ``nerfbusters-kplanes`` fine-tunes)."""


@dataclass
class NerfbustersKPlanesModelConfig(KPlanesModelConfig, NerfbustersTermsConfig):
    """Config of :class:`NerfbustersKPlanesModel` (K-Planes + visibility loss + cube regulariser)."""

    _target: Type = field(default_factory=lambda: NerfbustersKPlanesModel)
    """Target class to instantiate."""


class NerfbustersKPlanesModel(NerfbustersTerms, KPlanesModel):
    """K-Planes + the Nerfbusters terms (see :mod:`prob3d_plugins.nerfbusters.terms`)."""

    config: NerfbustersKPlanesModelConfig
    compatible_methods = COMPATIBLE_KPLANES
    """Methods whose runs this model fine-tunes (``--pipeline.init-checkpoint``)."""
    base_name = "kplanes"
    """The base model, as named in error messages."""

    def populate_modules(self) -> None:
        super().populate_modules()
        self.setup_nerfbusters()

    def nerfbusters_density_fns(self, bundle: RayBundle) -> list:
        return self._density_fns(bundle)

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> dict[str, Tensor]:
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if self.training:
            loss_dict.update(self.nerfbusters_losses(outputs, metrics_dict))
        return loss_dict
