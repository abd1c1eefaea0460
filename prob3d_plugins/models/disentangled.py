"""Volumetric disentanglement (thesis ch. 6, Benaim et al. 2022): a *full* and a *background* volume on identical
ray samples; the foreground is their volumetric difference.

- One proposal sampler (k-planes proposal densities) places the samples for both volumes. Its interlevel loss is
  applied to *both* volumes' weights, so the proposal envelope covers the full scene's surfaces and the background
  surfaces hidden behind the object (which the full volume's weights never reach).
- The full volume is trained on every pixel (MSE); the background volume only outside the object's 2D masks
  (``masked_rgb_loss``, eq 6.1). Masks come per ray in the batch (``fg_mask``; see
  ``prob3d_plugins/datamanagers/foreground_masks.py``), *not* through nerfstudio's sampling mask.
- The field type is selectable: ``kplanes`` (our k-planes field; fast on a CPU) or ``nerfacto`` (nerfstudio's hash
  field). Both volumes use the same type and size.
- Named outputs for the viewer and ``ns-render``: ``rgb_full``, ``rgb_background``, ``rgb_foreground``, and
  ``depth_*`` / ``accumulation_*`` of each (``rgb``/``depth``/``accumulation`` are the full volume's). The foreground
  follows eqs 6.2-6.3 in ``prob3d_plugins/geometry/volume_mixing.py`` (negative weights explained there).
- ``background_volume=False`` gives the single-volume model with the same field and sampler (the baseline for
  training cost and for the NeRF fitted to 2D-inpainted frames).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Literal, Optional, Tuple, Type

import torch
from nerfstudio.cameras.rays import RayBundle, RaySamples
from nerfstudio.field_components.field_heads import FieldHeadNames
from nerfstudio.field_components.spatial_distortions import SceneContraction
from nerfstudio.fields.nerfacto_field import NerfactoField
from nerfstudio.model_components.losses import distortion_loss, interlevel_loss
from nerfstudio.utils import colormaps
from torch import Tensor, nn

from prob3d_plugins.evaluation.image_metrics import psnr_from_mse
from prob3d_plugins.evaluation.protocol_metrics import masked_psnr, masked_ssim
from prob3d_plugins.fields.kplanes_field import KPlanesField
from prob3d_plugins.geometry.volume_mixing import Foreground, Volume, foreground_volume, render_foreground
from prob3d_plugins.losses.disentangle_losses import masked_rgb_loss
from prob3d_plugins.losses.kplanes_losses import plane_tv
from prob3d_plugins.models.kplanes import KPlanesModel, KPlanesModelConfig

FieldType = Literal["kplanes", "nerfacto"]


@dataclass
class DisentangledModelConfig(KPlanesModelConfig):
    """Full + background volumes on shared samples (see the module docstring). Sampler, k-planes field and
    regulariser settings are those of ``KPlanesModelConfig``."""

    _target: Type = field(default_factory=lambda: DisentangledModel)
    """Target class to instantiate."""
    field_type: FieldType = "nerfacto"
    """Field of both volumes: ``nerfacto`` (nerfstudio's hash field) or ``kplanes`` (our k-planes field)."""
    background_volume: bool = True
    """Train the background volume next to the full one. False gives the single-volume baseline."""
    background_loss_mult: float = 1.0
    """Weight of the background volume's masked loss (eq 6.1) relative to the full volume's MSE."""
    hash_num_levels: int = 16
    """nerfacto field: hash-grid levels."""
    hash_max_res: int = 2048
    """nerfacto field: finest hash-grid resolution."""
    hash_log2_size: int = 19
    """nerfacto field: log2 of the hash-table size per level."""
    hash_features_per_level: int = 2
    """nerfacto field: features per level."""
    hash_hidden_dim: int = 64
    """nerfacto field: hidden units of the density and colour MLPs."""


class DisentangledModel(KPlanesModel):
    """Volumetric disentanglement (see the module docstring)."""

    config: DisentangledModelConfig

    def populate_modules(self) -> None:
        if self.config.dynamic:
            raise ValueError("disentangled-nerf is for static scenes (dynamic=False)")
        super().populate_modules()  # proposal sampler, renderers and the full volume (self.field)
        self.bg_field: Optional[nn.Module] = (
            self.make_field(list(self.config.grid_base_resolution)) if self.config.background_volume else None
        )

    def make_field(self, resolution: List[int]) -> nn.Module:
        """One volume's field: k-planes (the parent's) or nerfstudio's nerfacto hash field."""
        cfg = self.config
        if cfg.field_type == "kplanes":
            return super().make_field(resolution)
        if cfg.field_type == "nerfacto":
            return NerfactoField(
                self.scene_box.aabb,
                num_images=self.num_train_data,
                hidden_dim=cfg.hash_hidden_dim,
                hidden_dim_color=cfg.hash_hidden_dim,
                num_levels=cfg.hash_num_levels,
                max_res=cfg.hash_max_res,
                log2_hashmap_size=cfg.hash_log2_size,
                features_per_level=cfg.hash_features_per_level,
                appearance_embedding_dim=cfg.appearance_embedding_dim,
                spatial_distortion=SceneContraction(order=float("inf")) if cfg.is_contracted else None,
                implementation=cfg.implementation,
            )
        raise ValueError(f"unknown field_type {cfg.field_type!r}; choose kplanes or nerfacto")

    def get_param_groups(self) -> Dict[str, List[nn.Parameter]]:
        fields = list(self.field.parameters())
        if self.bg_field is not None:
            fields += list(self.bg_field.parameters())
        return {"proposal_networks": list(self.proposal_networks.parameters()), "fields": fields}

    # ---- the two volumes on shared samples -------------------------------------------------------------------------

    def sample(
        self, ray_bundle: RayBundle, density_fns: Optional[List] = None
    ) -> Tuple[RaySamples, List[Tensor], List[RaySamples]]:
        """The shared ray samples (and the proposal levels' weights and samples). ``density_fns`` replaces the
        proposal networks' density functions (edited scenes: see ``manipulation/tasks.py``)."""
        fns = self.proposal_density_fns(ray_bundle) if density_fns is None else density_fns
        return self.proposal_sampler(ray_bundle, density_fns=fns)

    def proposal_density_fns(self, ray_bundle: RayBundle) -> List:
        """The proposal networks' density functions, one per proposal level (positions ``[..., 3]`` -> ``[..., 1]``)."""
        return self._density_fns(ray_bundle)

    @staticmethod
    def evaluate(field_module: nn.Module, ray_samples: RaySamples) -> Tuple[Volume, Tensor]:
        """One volume on the given samples: its weights/colours and its densities."""
        out = field_module(ray_samples)
        density = out[FieldHeadNames.DENSITY]
        return Volume(ray_samples.get_weights(density), out[FieldHeadNames.RGB]), density

    def volumes(self, ray_samples: RaySamples) -> Tuple[Volume, Optional[Volume]]:
        """The full and background volumes on the same samples (background None for the single-volume model)."""
        full, _ = self.evaluate(self.field, ray_samples)
        background = None if self.bg_field is None else self.evaluate(self.bg_field, ray_samples)[0]
        return full, background

    def _render(self, volume_weights: Tensor, rgb: Tensor, ray_samples: RaySamples) -> Dict[str, Tensor]:
        return {
            "rgb": rgb,
            "accumulation": self.renderer_accumulation(weights=volume_weights),
            "depth": self.renderer_depth(weights=volume_weights, ray_samples=ray_samples),
        }

    def get_outputs(self, ray_bundle: RayBundle) -> Dict[str, Tensor | List]:
        ray_samples, weights_list, ray_samples_list = self.sample(ray_bundle)
        full, background = self.volumes(ray_samples)
        self.renderer_rgb.background_color = (
            self.config.background_color if self.training else self.config.eval_background_color
        )
        outputs: Dict[str, Tensor | List] = {}
        rendered = self._render(full.weights, self.renderer_rgb(rgb=full.colours, weights=full.weights), ray_samples)
        for key, value in rendered.items():
            outputs[key] = value
            outputs[f"{key}_full"] = value
        if background is not None:
            rendered = self._render(
                background.weights, self.renderer_rgb(rgb=background.colours, weights=background.weights), ray_samples
            )
            for key, value in rendered.items():
                outputs[f"{key}_background"] = value
            fg: Foreground = foreground_volume(full, background)
            shown = render_foreground(fg)
            outputs["rgb_foreground"] = shown["rgb"]
            outputs["accumulation_foreground"] = shown["accumulation"]
            outputs["depth_foreground"] = self.renderer_depth(weights=shown["weights"], ray_samples=ray_samples)
        if self.training:
            outputs["weights_list"] = weights_list + [full.weights]
            outputs["ray_samples_list"] = ray_samples_list + [ray_samples]
            if background is not None:
                outputs["weights_list_background"] = weights_list + [background.weights]
        for i in range(len(self.proposal_networks)):
            outputs[f"prop_depth_{i}"] = self.renderer_depth(weights=weights_list[i], ray_samples=ray_samples_list[i])
        return outputs

    # ---- losses and metrics ----------------------------------------------------------------------------------------

    def regularisers(self) -> Dict[str, Tensor]:
        """Plane TV of the k-planes fields (both volumes) and of the proposal networks (unweighted)."""
        terms: Dict[str, Tensor] = {}
        fields = [f for f in (self.field, self.bg_field) if isinstance(f, KPlanesField)]
        if fields:
            terms["plane_tv"] = torch.stack(
                [plane_tv(f.encoding.space_planes(), f.encoding.time_planes()) for f in fields]
            ).mean()
        props = [net.encoding for net in self.proposal_networks]
        if props:
            terms["plane_tv_proposal_net"] = torch.stack(
                [plane_tv(p.space_planes(), p.time_planes()) for p in props]
            ).mean()
        return terms

    def _background_pair(self, outputs, batch) -> Tuple[Tensor, Tensor]:
        view = {"rgb": outputs["rgb_background"], "accumulation": outputs["accumulation_background"]}
        return self._prediction_and_target(view, batch)

    def get_metrics_dict(self, outputs, batch) -> Dict[str, Tensor]:
        metrics = super().get_metrics_dict(outputs, batch)
        if self.training and "weights_list_background" in outputs:
            metrics["distortion_background"] = distortion_loss(
                outputs["weights_list_background"], outputs["ray_samples_list"]
            )
        if "rgb_background" in outputs and "fg_mask" in batch:
            pred, gt = self._background_pair(outputs, batch)
            mse = masked_rgb_loss(pred, gt, batch["fg_mask"].to(pred))
            metrics["psnr_background_unmasked"] = psnr_from_mse(mse)
        return metrics

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        losses = super().get_loss_dict(outputs, batch, metrics_dict)
        if "rgb_background" not in outputs:
            return losses
        if "fg_mask" not in batch:
            raise ValueError(
                "disentangled-nerf needs foreground masks in the batch (fg_mask): train with the prob3d-masked data "
                "parser and the ForegroundMaskDataManager"
            )
        coef = self.config.loss_coefficients
        pred, gt = self._background_pair(outputs, batch)
        losses["rgb_background"] = self.config.background_loss_mult * masked_rgb_loss(
            pred, gt, batch["fg_mask"].to(pred)
        )
        if self.training:
            assert metrics_dict is not None
            losses["interlevel_background"] = coef.get("interlevel", 1.0) * interlevel_loss(
                outputs["weights_list_background"], outputs["ray_samples_list"]
            )
            losses["distortion_background"] = coef.get("distortion", 0.0) * metrics_dict["distortion_background"]
        return losses

    def get_image_metrics_and_images(
        self, outputs: Dict[str, Tensor], batch: Dict[str, Tensor]
    ) -> Tuple[Dict[str, float], Dict[str, Tensor]]:
        metrics, images = super().get_image_metrics_and_images(outputs, batch)
        if "rgb_background" in outputs and "background_image" in batch and "fg_mask" in batch:
            # object removal against exact ground truth (toy object-removal scenes): inside the object's mask
            inside = batch["fg_mask"][..., 0].to(self.device) > 0.5
            truth = batch["background_image"].to(self.device)
            metrics["psnr_removal"] = masked_psnr(outputs["rgb_background"], truth, inside)
            metrics["ssim_removal"] = masked_ssim(outputs["rgb_background"], truth, inside)
        if "rgb_background" in outputs:
            images["full_background_foreground"] = torch.cat(
                [outputs["rgb_full"], outputs["rgb_background"], outputs["rgb_foreground"]], dim=1
            )
            images["depth_background"] = colormaps.apply_depth_colormap(
                outputs["depth_background"], accumulation=outputs["accumulation_background"]
            )
        return metrics, images
