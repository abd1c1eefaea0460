"""Nerfbusters (thesis sec. 5.6): nerfacto fine-tuned with a visibility loss and a local 3D diffusion prior.

The model is nerfstudio's nerfacto (the paper's base) plus the terms of :mod:`prob3d_plugins.nerfbusters.terms` in
``get_loss_dict``: the visibility loss (eq 5.11) and a cube regulariser (DSDS, eq 5.10, or a Table 5.3 baseline). The
same terms on a K-Planes base are :mod:`prob3d_plugins.nerfbusters.kplanes_model`.

The ablation variants of Table 5.3 are switches: ``--pipeline.model.use-visibility-loss {True,False}`` and
``--pipeline.model.cube-regulariser {dsds,sds,sparsity-released,tv-released,sparsity,tv,regnerf,none}``. Fine-tuning from a
nerfacto run is the pipeline's job (:mod:`prob3d_plugins.nerfbusters.pipeline`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig
from nerfstudio.models.nerfacto import NerfactoModel, NerfactoModelConfig
from torch import Tensor

from prob3d_plugins.nerfbusters.terms import (
    DEFAULT_PRIOR,
    RELEASED_WEIGHTS,
    NerfbustersTerms,
    NerfbustersTermsConfig,
    PriorMissingError,
    Regulariser,
)

__all__ = [
    "DEFAULT_PRIOR",
    "RELEASED_WEIGHTS",
    "NerfbustersModel",
    "NerfbustersModelConfig",
    "PriorMissingError",
    "Regulariser",
]

COMPATIBLE_NERFACTO = ("nerfacto", "nerfacto-big", "nerfacto-huge", "nerfbusters", "nerfbusters-small")
"""Methods whose checkpoints hold a nerfacto model (what ``nerfbusters`` fine-tunes)."""


@dataclass
class NerfbustersModelConfig(NerfactoModelConfig, NerfbustersTermsConfig):
    """Config of :class:`NerfbustersModel` (nerfacto + visibility loss + cube regulariser)."""

    _target: Type = field(default_factory=lambda: NerfbustersModel)
    """Target class to instantiate."""
    predict_normals: bool = True
    """Predict normals (the reference's setting; the protocol scores normals)."""
    camera_optimizer: CameraOptimizerConfig = field(default_factory=lambda: CameraOptimizerConfig(mode="off"))
    """Poses are fixed while fine-tuning (the paper turns pose refinement off for evaluation)."""


class NerfbustersModel(NerfbustersTerms, NerfactoModel):
    """nerfacto + the Nerfbusters terms (see :mod:`prob3d_plugins.nerfbusters.terms`)."""

    config: NerfbustersModelConfig
    compatible_methods = COMPATIBLE_NERFACTO
    """Methods whose runs this model fine-tunes (``--pipeline.init-checkpoint``)."""
    base_name = "nerfacto"
    """The base model, as named in error messages."""

    def populate_modules(self) -> None:
        super().populate_modules()
        self.setup_nerfbusters()

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> dict[str, Tensor]:
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if self.training:
            loss_dict.update(self.nerfbusters_losses(outputs, metrics_dict))
        return loss_dict
