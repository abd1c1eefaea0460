"""Volumetric disentanglement (thesis ch. 6, Benaim et al. 2022): a *full* and a *background* volume on identical
ray samples; the foreground is their volumetric difference.

- One proposal sampler (k-planes proposal densities) places the samples for both volumes. Its interlevel loss is
  applied to *both* volumes' weights, so the proposal envelope covers the full scene's surfaces and the background
  surfaces hidden behind the object (which the full volume's weights never reach).
- The full volume is trained on every pixel (MSE); the background volume only outside the object's 2D masks
  (``masked_rgb_loss``, eq 6.1). Masks come per ray in the batch (``fg_mask``; see
  ``prob3d_plugins/disentangle/foreground_masks.py``), *not* through nerfstudio's sampling mask.
- The field type is selectable: ``kplanes`` (our k-planes field; fast on a CPU) or ``nerfacto`` (nerfstudio's hash
  field). Both volumes use the same type and size.
- Named outputs for the viewer and ``ns-render``: ``rgb_full``, ``rgb_background``, ``rgb_foreground``, and
  ``depth_*`` / ``accumulation_*`` of each (``rgb``/``depth``/``accumulation`` are the full volume's). The foreground
  follows eqs 6.2-6.3 in ``prob3d_plugins/disentangle/volume_mixing.py`` (negative weights explained there).
- **Several objects** (Fig. 6.8): with K objects (``num_objects``, by default the data's: ``fg_mask`` then has one
  channel per object), there is one background volume per object, each trained without *its* object's pixels
  (eq 6.1 with mask channel k), all on the same shared samples; the foreground of object k is the full volume minus
  background k (eq 6.2). Object 1's background is ``bg_field`` and its outputs keep the one-object names
  (``rgb_background``, ``rgb_foreground``, losses ``rgb_background``, ...); object k > 1's are in
  ``more_bg_fields[k - 2]`` and carry the suffix ``_k`` (``rgb_background_2``, ``rgb_foreground_2``, ...). One
  object gives exactly the one-object model (same modules, outputs and checkpoint keys). ``set_active_object(k)``
  picks the background that :meth:`DisentangledModel.volumes` returns (the manipulations' ``--object``).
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

from prob3d_plugins.common.errors import ConfigError, DataError
from prob3d_plugins.common.image_metrics import masked_psnr, masked_ssim, psnr_from_mse
from prob3d_plugins.disentangle.losses import masked_rgb_loss
from prob3d_plugins.disentangle.volume_mixing import Foreground, Volume, foreground_volume, render_foreground
from prob3d_plugins.kplanes.field import KPlanesField
from prob3d_plugins.kplanes.losses import plane_tv
from prob3d_plugins.kplanes.model import KPlanesModel, KPlanesModelConfig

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
    num_objects: Optional[int] = None
    """Objects to disentangle, one background volume each (None: the training data's ``num_objects``, 1 when it has
    none)."""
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
            raise ConfigError("disentangled-nerf is for static scenes (dynamic=False)")
        super().populate_modules()  # proposal sampler, renderers and the full volume (self.field)
        k = self.config.num_objects
        if k is None:
            k = int((self.kwargs.get("metadata") or {}).get("num_objects", 1))
        if k < 1:
            raise ConfigError(f"num_objects must be >= 1, got {k}")
        res = list(self.config.grid_base_resolution)
        self.bg_field: Optional[nn.Module] = self.make_field(res) if self.config.background_volume else None
        self.more_bg_fields = nn.ModuleList(
            [self.make_field(res) for _ in range(k - 1)] if self.config.background_volume else []
        )
        """The background volumes of objects 2..K (empty for one object)."""
        self.active_object = 1
        """The object whose background :meth:`volumes` returns by default (see :meth:`set_active_object`)."""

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
        raise ConfigError(f"unknown field_type {cfg.field_type!r}; choose kplanes or nerfacto")

    # ---- objects ---------------------------------------------------------------------------------------------------

    def background_fields(self) -> List[nn.Module]:
        """The background volumes, object 1 first (empty for the single-volume model)."""
        if self.bg_field is None:
            return []
        return [self.bg_field, *getattr(self, "more_bg_fields", [])]

    @property
    def num_objects(self) -> int:
        """K, the objects this model disentangles (0 for the single-volume model)."""
        return len(self.background_fields())

    def background_field(self, object_id: Optional[int] = None) -> nn.Module:
        """The background volume of object ``object_id`` (1-based; None: the active object)."""
        k = getattr(self, "active_object", 1) if object_id is None else object_id
        fields = self.background_fields()
        if not 1 <= k <= len(fields):
            raise ConfigError(f"object {k} does not exist: this model disentangles {len(fields)} object(s) (ids 1..)")
        return fields[k - 1]

    def set_active_object(self, object_id: int) -> None:
        """Make :meth:`volumes` (and so every manipulation) use object ``object_id``'s background volume."""
        self.background_field(object_id)  # range check
        self.active_object = object_id

    @staticmethod
    def object_suffix(object_id: int) -> str:
        """Output/loss name suffix of an object: none for object 1 (the one-object names), ``_k`` otherwise."""
        return "" if object_id == 1 else f"_{object_id}"

    def get_param_groups(self) -> Dict[str, List[nn.Parameter]]:
        fields = list(self.field.parameters())
        for bg in self.background_fields():
            fields += list(bg.parameters())
        return {"proposal_networks": list(self.proposal_networks.parameters()), "fields": fields}

    # ---- the two volumes on shared samples -------------------------------------------------------------------------

    def sample(
        self, ray_bundle: RayBundle, density_fns: Optional[List] = None
    ) -> Tuple[RaySamples, List[Tensor], List[RaySamples]]:
        """The shared ray samples (and the proposal levels' weights and samples). ``density_fns`` replaces the
        proposal networks' density functions (edited scenes: see ``disentangle/tasks.py``)."""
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

    def volumes(self, ray_samples: RaySamples, object_id: Optional[int] = None) -> Tuple[Volume, Optional[Volume]]:
        """The full volume and object ``object_id``'s background volume (None: the active object's) on the same
        samples (background None for the single-volume model)."""
        full, _ = self.evaluate(self.field, ray_samples)
        background = None if self.bg_field is None else self.evaluate(self.background_field(object_id), ray_samples)[0]
        return full, background

    def _render(self, volume_weights: Tensor, rgb: Tensor, ray_samples: RaySamples) -> Dict[str, Tensor]:
        return {
            "rgb": rgb,
            "accumulation": self.renderer_accumulation(weights=volume_weights),
            "depth": self.renderer_depth(weights=volume_weights, ray_samples=ray_samples),
        }

    def get_outputs(self, ray_bundle: RayBundle) -> Dict[str, Tensor | List]:
        ray_samples, weights_list, ray_samples_list = self.sample(ray_bundle)
        full, _ = self.evaluate(self.field, ray_samples)
        self.renderer_rgb.background_color = (
            self.config.background_color if self.training else self.config.eval_background_color
        )
        outputs: Dict[str, Tensor | List] = {}
        rendered = self._render(full.weights, self.renderer_rgb(rgb=full.colours, weights=full.weights), ray_samples)
        for key, value in rendered.items():
            outputs[key] = value
            outputs[f"{key}_full"] = value
        if self.training:
            outputs["weights_list"] = weights_list + [full.weights]
            outputs["ray_samples_list"] = ray_samples_list + [ray_samples]
        for k, bg_field in enumerate(self.background_fields(), start=1):
            sfx = self.object_suffix(k)
            background, _ = self.evaluate(bg_field, ray_samples)
            rendered = self._render(
                background.weights, self.renderer_rgb(rgb=background.colours, weights=background.weights), ray_samples
            )
            for key, value in rendered.items():
                outputs[f"{key}_background{sfx}"] = value
            fg: Foreground = foreground_volume(full, background)
            shown = render_foreground(fg)
            outputs[f"rgb_foreground{sfx}"] = shown["rgb"]
            outputs[f"accumulation_foreground{sfx}"] = shown["accumulation"]
            outputs[f"depth_foreground{sfx}"] = self.renderer_depth(weights=shown["weights"], ray_samples=ray_samples)
            if self.training:
                outputs[f"weights_list_background{sfx}"] = weights_list + [background.weights]
        for i in range(len(self.proposal_networks)):
            outputs[f"prop_depth_{i}"] = self.renderer_depth(weights=weights_list[i], ray_samples=ray_samples_list[i])
        return outputs

    # ---- losses and metrics ----------------------------------------------------------------------------------------

    def regularisers(self) -> Dict[str, Tensor]:
        """Plane TV of the k-planes fields (both volumes) and of the proposal networks (unweighted)."""
        terms: Dict[str, Tensor] = {}
        fields = [f for f in (self.field, *self.background_fields()) if isinstance(f, KPlanesField)]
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

    def _background_pair(self, outputs, batch, object_id: int = 1) -> Tuple[Tensor, Tensor]:
        sfx = self.object_suffix(object_id)
        view = {"rgb": outputs[f"rgb_background{sfx}"], "accumulation": outputs[f"accumulation_background{sfx}"]}
        return self._prediction_and_target(view, batch)

    def object_mask(self, batch, object_id: int, like: Tensor) -> Tensor:
        """Object ``object_id``'s mask channel of the batch's ``fg_mask`` (``[..., 1]``); one-line error when the
        data has fewer objects than the model."""
        masks = batch["fg_mask"]
        if masks.shape[-1] < object_id:
            raise DataError(
                f"the model disentangles {self.num_objects} objects but the batch's fg_mask has {masks.shape[-1]} "
                "channel(s): train on data with that many object masks (or set --pipeline.model.num-objects)"
            )
        return masks[..., object_id - 1 : object_id].to(like)

    def get_metrics_dict(self, outputs, batch) -> Dict[str, Tensor]:
        metrics = super().get_metrics_dict(outputs, batch)
        for k in range(1, self.num_objects + 1):
            sfx = self.object_suffix(k)
            if self.training and f"weights_list_background{sfx}" in outputs:
                metrics[f"distortion_background{sfx}"] = distortion_loss(
                    outputs[f"weights_list_background{sfx}"], outputs["ray_samples_list"]
                )
            if f"rgb_background{sfx}" in outputs and "fg_mask" in batch:
                pred, gt = self._background_pair(outputs, batch, k)
                mse = masked_rgb_loss(pred, gt, self.object_mask(batch, k, pred))
                metrics[f"psnr_background_unmasked{sfx}"] = psnr_from_mse(mse)
        return metrics

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        losses = super().get_loss_dict(outputs, batch, metrics_dict)
        if "rgb_background" not in outputs:
            return losses
        if "fg_mask" not in batch:
            raise ConfigError(
                "disentangled-nerf needs foreground masks in the batch (fg_mask): train with the prob3d-masked data "
                "parser and the ForegroundMaskDataManager"
            )
        coef = self.config.loss_coefficients
        for k in range(1, self.num_objects + 1):  # background k: eq 6.1 on object k's mask
            sfx = self.object_suffix(k)
            pred, gt = self._background_pair(outputs, batch, k)
            losses[f"rgb_background{sfx}"] = self.config.background_loss_mult * masked_rgb_loss(
                pred, gt, self.object_mask(batch, k, pred)
            )
            if self.training:
                assert metrics_dict is not None
                losses[f"interlevel_background{sfx}"] = coef.get("interlevel", 1.0) * interlevel_loss(
                    outputs[f"weights_list_background{sfx}"], outputs["ray_samples_list"]
                )
                losses[f"distortion_background{sfx}"] = (
                    coef.get("distortion", 0.0) * metrics_dict[f"distortion_background{sfx}"]
                )
        return losses

    def get_image_metrics_and_images(
        self, outputs: Dict[str, Tensor], batch: Dict[str, Tensor]
    ) -> Tuple[Dict[str, float], Dict[str, Tensor]]:
        metrics, images = super().get_image_metrics_and_images(outputs, batch)
        if self.num_objects == 1 and "rgb_background" in outputs and "background_image" in batch and "fg_mask" in batch:
            # object removal against exact ground truth (toy object-removal scenes): inside the object's mask
            inside = batch["fg_mask"][..., 0].to(self.device) > 0.5
            truth = batch["background_image"].to(self.device)
            metrics["psnr_removal"] = masked_psnr(outputs["rgb_background"], truth, inside)
            metrics["ssim_removal"] = masked_ssim(outputs["rgb_background"], truth, inside)
        for k in range(1, self.num_objects + 1 if self.num_objects > 1 else 1):
            # several objects: removal of object k against the exact render without it, inside object k's mask
            sfx = self.object_suffix(k)
            key = f"object_background_image_{k}"
            if key in batch and "fg_mask" in batch and f"rgb_background{sfx}" in outputs:
                inside = batch["fg_mask"][..., k - 1].to(self.device) > 0.5
                truth = batch[key].to(self.device)
                metrics[f"psnr_removal{sfx}"] = masked_psnr(outputs[f"rgb_background{sfx}"], truth, inside)
                metrics[f"ssim_removal{sfx}"] = masked_ssim(outputs[f"rgb_background{sfx}"], truth, inside)
        if "rgb_background" in outputs:
            images["full_background_foreground"] = torch.cat(
                [outputs["rgb_full"], outputs["rgb_background"], outputs["rgb_foreground"]], dim=1
            )
            images["depth_background"] = colormaps.apply_depth_colormap(
                outputs["depth_background"], accumulation=outputs["accumulation_background"]
            )
        return metrics, images
