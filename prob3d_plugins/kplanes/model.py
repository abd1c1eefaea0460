"""K-Planes model for nerfstudio (thesis ch. 5.2): k-planes field, k-planes proposal sampling, space/time regularisers.

One model serves the static (tri-planes), dynamic (hex-planes) and appearance variants; ``method_configs/kplanes.py``
holds the per-method settings. Pure torch on every device (tinycudann optional).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Dict, List, Literal, Optional, Tuple, Type

import numpy as np
import torch
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.field_components.field_heads import FieldHeadNames
from nerfstudio.field_components.spatial_distortions import SceneContraction
from nerfstudio.model_components.losses import MSELoss, distortion_loss, interlevel_loss
from nerfstudio.model_components.ray_samplers import ProposalNetworkSampler, UniformSampler
from nerfstudio.model_components.renderers import AccumulationRenderer, DepthRenderer, RGBRenderer
from nerfstudio.model_components.scene_colliders import AABBBoxCollider, NearFarCollider
from nerfstudio.models.base_model import Model, ModelConfig
from nerfstudio.utils import colormaps
from nerfstudio.utils.external import TCNN_EXISTS
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor, nn
from torchmetrics.functional import structural_similarity_index_measure
from torchmetrics.image import PeakSignalNoiseRatio

from prob3d_plugins.common import compat
from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.kplanes.encoding import Reduce
from prob3d_plugins.kplanes.field import Decoder, KPlanesDensityField, KPlanesField
from prob3d_plugins.kplanes.losses import plane_tv, sparse_transients, time_smoothness


def _default_loss_coefficients() -> Dict[str, float]:
    return {
        "img": 1.0,
        "interlevel": 1.0,
        "distortion": 0.001,
        "plane_tv": 0.0001,
        "plane_tv_proposal_net": 0.0001,
        "l1_time_planes": 0.0001,
        "l1_time_planes_proposal_net": 0.0001,
        "time_smoothness": 0.1,
        "time_smoothness_proposal_net": 0.001,
    }


@dataclass
class KPlanesModelConfig(ModelConfig):
    """K-Planes model config (defaults: NeRF-synthetic hybrid, see ``../shared/ANCHORS.md``)."""

    _target: Type = field(default_factory=lambda: KPlanesModel)
    """Target class to instantiate."""
    grid_base_resolution: Tuple[int, ...] = (128, 128, 128)
    """Base resolution per axis (x, y, z). A 4th entry sets the time resolution; ``dynamic`` without it derives
    T = half the number of distinct training times."""
    grid_feature_dim: int = 32
    """Features per plane (M)."""
    multiscale_res: Tuple[int, ...] = (1, 2, 4)
    """Spatial resolution multipliers, one scale each; features are concatenated over scales."""
    reduce: Reduce = "product"
    """How planes are combined: the Hadamard ``product`` (eq 5.2) or ``sum`` (the Table 5.1 ablation)."""
    decoder: Decoder = "hybrid"
    """``explicit`` linear colour basis (eqs 5.6-5.7) or ``hybrid`` MLP decoder (eq 5.8)."""
    explicit_layers: int = 1
    """Hidden layers of the explicit decoder's colour-basis MLP."""
    dynamic: bool = False
    """Hex-planes over (x, y, z, t); the data must carry per-frame times."""
    appearance_embedding_dim: int = 0
    """Per-image appearance code length (0 disables); feeds colour only."""
    is_contracted: Optional[bool] = None
    """Contract the unbounded scene into the [-2, 2] cube (``SceneContraction(order=inf)``: identity inside the unit
    cube). None decides from the data: contracted when at least half of the training cameras lie inside the scene
    box (an object-on-ground or unbounded capture such as auto-scaled nerfstudio-data) and the parser does not mark
    the scene bounded, else bounded (rays clipped to the scene box); one line says which was picked."""
    near_plane: float = 0.05
    """Near plane when contracted, as nerfacto (bounded scenes clip rays to the scene box instead). Auto-scaled
    nerfstudio-data puts the cameras about 1 unit from the object, so a near plane such as the NeRF-synthetic 2.0
    would cut the object away."""
    far_plane: float = 1000.0
    """Far plane when contracted (the contraction maps it close to the [-2, 2] cube's surface), as nerfacto."""
    num_proposal_samples: Tuple[int, ...] = (256, 128)
    """Samples per ray at each proposal level."""
    num_samples: int = 48
    """Samples per ray for the radiance field."""
    proposal_net_args_list: List[Dict] = field(
        default_factory=lambda: [
            {"num_output_coords": 8, "resolution": [64, 64, 64]},
            {"num_output_coords": 8, "resolution": [128, 128, 128]},
        ]
    )
    """Proposal k-planes fields: features and spatial resolution (time resolution is the field's)."""
    proposal_warmup: int = 5000
    """Iterations over which the proposal update interval grows to ``proposal_update_every``."""
    proposal_update_every: int = 5
    """Update the proposal networks every this many iterations after warm-up."""
    proposal_weights_anneal_slope: float = 10.0
    """Slope of the proposal weight annealing."""
    proposal_weights_anneal_max_num_iters: int = 1000
    """Iterations of the proposal weight annealing."""
    single_jitter: bool = False
    """One jitter per ray instead of per sample."""
    background_color: Literal["random", "last_sample", "black", "white"] = "random"
    """Training background. ``random`` (the reference's choice) blends prediction and RGBA ground truth on random
    colours; for data without alpha it falls back to ``eval_background_color``. On object scenes composited on
    white, the hybrid decoder otherwise tends to a degenerate fixed point (a uniform white fog: constant density and
    colour, no gradient to localise anything); random backgrounds make the fog wrong and break it."""
    eval_background_color: Literal["black", "white"] = "white"
    """Background for evaluation and rendering (RGBA ground truth is blended on it too)."""
    loss_coefficients: Dict[str, float] = field(default_factory=_default_loss_coefficients)
    """Weights of the loss terms, in our mean normalisation (see ``prob3d_plugins/kplanes/losses.py``)."""
    implementation: Literal["tcnn", "torch"] = "tcnn" if TCNN_EXISTS else "torch"
    """MLP/SH implementation: tinycudann when installed, else pure torch."""
    render_static: bool = True
    """At evaluation, dynamic models also render ``rgb_static`` (space-time planes set to 1) and
    ``rgb_dynamic_residual`` = |rgb - rgb_static| (costs one more field pass)."""


class KPlanesModel(Model):
    """K-Planes (see the module docstring)."""

    config: KPlanesModelConfig

    def populate_modules(self) -> None:
        super().populate_modules()
        cfg = self.config
        metadata = self.kwargs.get("metadata", {}) or {}
        resolution = list(cfg.grid_base_resolution)
        if cfg.dynamic:
            times = metadata.get("train_times")
            if times is None:
                raise ConfigError(
                    "kplanes-dynamic needs data with per-frame times (e.g. dnerf-data or prob3d-make-scene dynamic); "
                    "this dataset's cameras have none (use kplanes for static scenes)"
                )
            if len(resolution) == 3:
                resolution.append(max(1, len(times) // 2))
            CONSOLE.print(f"k-planes: time resolution {resolution[3]} ({len(times)} distinct training times)")
        elif len(resolution) != 3:
            raise ConfigError("a static k-planes model takes a 3-entry grid_base_resolution; set dynamic=True for 4D")
        self.time_resolution = resolution[3] if cfg.dynamic else None
        self.config = cfg = dataclasses.replace(cfg, is_contracted=self._pick_contraction(metadata))
        spatial = SceneContraction(order=float("inf")) if cfg.is_contracted else None
        aabb = self.scene_box.aabb
        self.field = self.make_field(resolution)
        self.proposal_networks = nn.ModuleList()
        for args in cfg.proposal_net_args_list:
            res = list(args["resolution"]) + ([self.time_resolution] if cfg.dynamic else [])
            self.proposal_networks.append(
                KPlanesDensityField(
                    aabb, res, args["num_output_coords"], spatial, reduce=cfg.reduce, linear=cfg.decoder == "explicit"
                )
            )

        def update_schedule(step: int) -> int:
            return int(
                np.clip(
                    np.interp(step, [0, cfg.proposal_warmup], [0, cfg.proposal_update_every]),
                    1,
                    cfg.proposal_update_every,
                )
            )

        initial_sampler = None if cfg.is_contracted else UniformSampler(single_jitter=cfg.single_jitter)
        self.proposal_sampler = ProposalNetworkSampler(
            num_nerf_samples_per_ray=cfg.num_samples,
            num_proposal_samples_per_ray=cfg.num_proposal_samples,
            num_proposal_network_iterations=len(cfg.proposal_net_args_list),
            single_jitter=cfg.single_jitter,
            update_sched=update_schedule,
            initial_sampler=initial_sampler,
        )
        if cfg.is_contracted:
            self.collider = NearFarCollider(near_plane=cfg.near_plane, far_plane=cfg.far_plane)
        else:
            self.collider = AABBBoxCollider(self.scene_box, near_plane=0.0)
        self.renderer_rgb = RGBRenderer(background_color=cfg.background_color)
        self.renderer_accumulation = AccumulationRenderer()
        self.renderer_depth = DepthRenderer(method="expected")
        self.rgb_loss = MSELoss()
        self.psnr = PeakSignalNoiseRatio(data_range=1.0)
        self.ssim = structural_similarity_index_measure
        self.lpips = compat.offline_lpips(normalize=True)
        self.lpips_available = compat.lpips_available()

    def make_field(self, resolution: List[int]) -> nn.Module:
        """The radiance field (k-planes with the config's settings at ``resolution``)."""
        cfg = self.config
        return KPlanesField(
            self.scene_box.aabb,
            num_images=self.num_train_data,
            resolution=resolution,
            num_components=cfg.grid_feature_dim,
            multiscale=cfg.multiscale_res,
            reduce=cfg.reduce,
            decoder=cfg.decoder,
            spatial_distortion=SceneContraction(order=float("inf")) if cfg.is_contracted else None,
            appearance_dim=cfg.appearance_embedding_dim,
            explicit_layers=cfg.explicit_layers,
            implementation=cfg.implementation,
        )

    def _pick_contraction(self, metadata: dict) -> bool:
        """``config.is_contracted``, or when it is None the choice made from the data; prints one line about it."""
        choice = self.config.is_contracted
        origins = metadata.get("train_camera_origins")
        inside = None
        if origins is not None:
            aabb = self.scene_box.aabb.to(origins)
            inside = float(((origins > aabb[0]) & (origins < aabb[1])).all(dim=-1).float().mean())
        unbounded = inside is not None and inside >= 0.5 and not metadata.get("bounded_scene", False)
        where = f"{100 * inside:.0f}% of the training cameras lie inside the scene box" if inside is not None else ""
        if choice is None:
            if unbounded:
                CONSOLE.print(
                    f"k-planes: {where}, so the capture is unbounded: contracting the scene (near "
                    f"{self.config.near_plane:g}, far {self.config.far_plane:g}); --pipeline.model.is-contracted False "
                    "keeps it bounded"
                )
            else:
                why = (
                    "the parser marks it bounded" if metadata.get("bounded_scene", False) else where or "no camera data"
                )
                CONSOLE.print(
                    f"k-planes: bounded scene ({why}): rays clipped to the scene box; "
                    "--pipeline.model.is-contracted True contracts it"
                )
            return unbounded
        if not choice and unbounded:
            CONSOLE.print(
                f"[yellow]k-planes: {where}, so the scene probably extends beyond it (unbounded capture); without "
                "contraction that content is lost. Leave --pipeline.model.is-contracted unset (or True) to contract it."
            )
        return bool(choice)

    def get_param_groups(self) -> Dict[str, List[nn.Parameter]]:
        return {"proposal_networks": list(self.proposal_networks.parameters()), "fields": list(self.field.parameters())}

    def get_training_callbacks(
        self, training_callback_attributes: TrainingCallbackAttributes
    ) -> List[TrainingCallback]:
        n = self.config.proposal_weights_anneal_max_num_iters
        slope = self.config.proposal_weights_anneal_slope

        def set_anneal(step: int) -> None:
            frac = np.clip(step / n, 0, 1)
            self.proposal_sampler.set_anneal(slope * frac / ((slope - 1) * frac + 1))

        return [
            TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], set_anneal, update_every_num_iters=1),
            TrainingCallback(
                [TrainingCallbackLocation.AFTER_TRAIN_ITERATION],
                self.proposal_sampler.step_cb,
                update_every_num_iters=1,
            ),
        ]

    def _density_fns(self, ray_bundle: RayBundle) -> list:
        """Proposal density functions that see the rays' times (nerfstudio's sampler passes positions only)."""
        times = ray_bundle.times
        if times is None:
            return [net.density_fn for net in self.proposal_networks]
        return [
            lambda x, net=net: net.density_fn(x, times[..., None, :].expand(*x.shape[:-1], 1))
            for net in self.proposal_networks
        ]

    def get_outputs(self, ray_bundle: RayBundle) -> Dict[str, Tensor | List]:
        if self.config.dynamic and ray_bundle.times is None:
            raise ConfigError("kplanes-dynamic: the rays carry no times (is the data dynamic?)")
        ray_samples, weights_list, ray_samples_list = self.proposal_sampler(
            ray_bundle, density_fns=self._density_fns(ray_bundle)
        )
        field_outputs = self.field(ray_samples)
        weights = ray_samples.get_weights(field_outputs[FieldHeadNames.DENSITY])
        weights_list.append(weights)
        ray_samples_list.append(ray_samples)
        self.renderer_rgb.background_color = (
            self.config.background_color if self.training else self.config.eval_background_color
        )
        rgb = self.renderer_rgb(rgb=field_outputs[FieldHeadNames.RGB], weights=weights)
        outputs: Dict[str, Tensor | List] = {
            "rgb": rgb,
            "accumulation": self.renderer_accumulation(weights=weights),
            "depth": self.renderer_depth(weights=weights, ray_samples=ray_samples),
        }
        if self.training:
            outputs["weights_list"] = weights_list
            outputs["ray_samples_list"] = ray_samples_list
        for i in range(len(self.proposal_networks)):
            outputs[f"prop_depth_{i}"] = self.renderer_depth(weights=weights_list[i], ray_samples=ray_samples_list[i])
        if self.config.dynamic and self.config.render_static and not self.training:
            static = self.field.forward_static(ray_samples)
            w_static = ray_samples.get_weights(static[FieldHeadNames.DENSITY])
            outputs["rgb_static"] = self.renderer_rgb(rgb=static[FieldHeadNames.RGB], weights=w_static)
            outputs["rgb_dynamic_residual"] = (rgb - outputs["rgb_static"]).abs()
        return outputs

    def regularisers(self) -> Dict[str, Tensor]:
        """The space/time regularisers of the field and the proposal networks (unweighted)."""
        enc = self.field.encoding
        terms = {"plane_tv": plane_tv(enc.space_planes(), enc.time_planes())}
        props = [net.encoding for net in self.proposal_networks]
        terms["plane_tv_proposal_net"] = (
            torch.stack([plane_tv(p.space_planes(), p.time_planes()) for p in props]).mean()
            if props
            else torch.zeros(())
        )
        if self.config.dynamic:
            terms["time_smoothness"] = time_smoothness(enc.time_planes())
            terms["l1_time_planes"] = sparse_transients(enc.time_planes())
            terms["time_smoothness_proposal_net"] = torch.stack(
                [time_smoothness(p.time_planes()) for p in props]
            ).mean()
            terms["l1_time_planes_proposal_net"] = torch.stack(
                [sparse_transients(p.time_planes()) for p in props]
            ).mean()
        return terms

    def _prediction_and_target(self, outputs, batch) -> tuple[Tensor, Tensor]:
        """Predicted and ground-truth RGB on a common background, as used by the photometric loss."""
        image = batch["image"].to(self.device)
        pred, acc = outputs["rgb"], outputs["accumulation"]
        if self.training and self.renderer_rgb.background_color == "random" and image.shape[-1] == 3:
            # no alpha to composite the ground truth with: use the evaluation background for both
            background = RGBRenderer.get_background_color(self.config.eval_background_color, pred.shape, pred.device)
            return pred + background * (1.0 - acc), image
        if not self.training:
            return pred, self.renderer_rgb.blend_background(image, self.config.eval_background_color)
        return self.renderer_rgb.blend_background_for_loss_computation(
            pred_image=pred, pred_accumulation=acc, gt_image=image
        )

    def get_metrics_dict(self, outputs, batch) -> Dict[str, Tensor]:
        pred, gt = self._prediction_and_target(outputs, batch)
        metrics = {"psnr": self.psnr(pred, gt)}
        if self.training:
            metrics["distortion"] = distortion_loss(outputs["weights_list"], outputs["ray_samples_list"])
            metrics.update(self.regularisers())
        return metrics

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        coef = self.config.loss_coefficients
        pred, gt = self._prediction_and_target(outputs, batch)
        losses = {"rgb": coef.get("img", 1.0) * self.rgb_loss(gt, pred)}
        if self.training:
            assert metrics_dict is not None
            losses["interlevel"] = coef.get("interlevel", 1.0) * interlevel_loss(
                outputs["weights_list"], outputs["ray_samples_list"]
            )
            losses["distortion"] = coef.get("distortion", 0.0) * metrics_dict["distortion"]
            for name in (
                "plane_tv",
                "plane_tv_proposal_net",
                "time_smoothness",
                "time_smoothness_proposal_net",
                "l1_time_planes",
                "l1_time_planes_proposal_net",
            ):
                if name in metrics_dict and coef.get(name, 0.0) > 0:
                    losses[name] = coef[name] * metrics_dict[name]
        return losses

    def get_image_metrics_and_images(
        self, outputs: Dict[str, Tensor], batch: Dict[str, Tensor]
    ) -> Tuple[Dict[str, float], Dict[str, Tensor]]:
        gt = self.renderer_rgb.blend_background(batch["image"].to(self.device), self.config.eval_background_color)
        pred = outputs["rgb"]
        images = {
            "img": torch.cat([gt, pred], dim=1),
            "accumulation": colormaps.apply_colormap(outputs["accumulation"]),
            "depth": colormaps.apply_depth_colormap(outputs["depth"], accumulation=outputs["accumulation"]),
        }
        if "rgb_static" in outputs:
            images["static_dynamic"] = torch.cat([outputs["rgb_static"], outputs["rgb_dynamic_residual"]], dim=1)
        gt_b = torch.moveaxis(gt, -1, 0)[None]
        pred_b = torch.moveaxis(pred, -1, 0)[None]
        metrics = {"psnr": float(self.psnr(gt_b, pred_b).item()), "ssim": float(self.ssim(gt_b, pred_b))}
        if self.lpips_available:
            metrics["lpips"] = float(self.lpips(gt_b, pred_b))
        return metrics, images


def time_plane_images(model: KPlanesModel, scale: int = 0) -> Dict[str, np.ndarray]:
    """Images of the space-time planes' deviation from 1 (mean |P - 1| over features), one per plane (xt, yt, zt).

    Values are normalised to [0, 1] by the largest deviation of the scale; rows are time, columns space.
    """
    planes = model.field.encoding.time_planes()
    if not planes:
        raise ConfigError("this k-planes model is static: it has no space-time planes")
    dev = (planes[scale].detach() - 1.0).abs().mean(dim=1).cpu().numpy()  # [3, T, W]
    top = max(float(dev.max()), 1e-12)
    return {name: dev[i] / top for i, name in enumerate(("xt", "yt", "zt"))}
