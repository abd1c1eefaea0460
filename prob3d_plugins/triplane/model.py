"""``triplane-latent``: a multi-scene auto-decoder (poster stage 1; SSDNeRF's "recons" stage with a compressed code).

Every training scene ``s`` owns a latent ``Z_s = tanh(W_s)`` of shape ``[C, r, r]`` (default 8 x 8 x 8: 512 numbers,
bounded to (-1, 1) so a diffusion prior can model it with ``clip_sample``), stored as one row of an embedding table.
The shared latent decoder D1 (:class:`~prob3d_plugins.triplane.field.LatentDecoder`) maps ``Z`` to a triplane
``[3, F, R, R]``, the shared triplane decoder D2 (:class:`~prob3d_plugins.triplane.field.TriplaneDecoder`)
maps bilinear plane features at each sample to (density, RGB), and nerfstudio's ``UniformSampler`` (stratified,
inside the collection's box via ``AABBBoxCollider``) and ``RGBRenderer`` / ``DepthRenderer`` /
``AccumulationRenderer`` volume-render them on a white background. The same rendering is available outside training
through :class:`LatentRenderer` / :func:`render_latent` (posterior sampling differentiates it with respect to Z).

Loss: ``rgb_loss_mult * MSE + latent_l2_mult * mean(Z^2) + latent_tv_mult * TV(Z)`` over the latents of the scenes in
the batch; the method config gives the ``latents`` and ``decoders`` parameter groups their own learning rates
(SSDNeRF: codes 1e-2, decoder 1e-3).

**Large collections (thousands of scenes) on several devices.** The table is a :class:`LatentTable` that holds only
the rows of the scenes its process owns: scene ``s`` belongs to rank ``s % world_size`` and is row ``s // world_size``
there. The collection datamanager passes the rank to the dataparser, which returns only that rank's cameras, so every
ray a rank sees belongs to one of its own scenes. Under nerfstudio's ``--machine.num-devices K`` the pipeline wraps
the model in DistributedDataParallel; the table's weight is registered as a parameter DDP ignores
(``_set_params_and_buffers_to_ignore_for_model``), so only D1/D2 gradients are all-reduced and each latent is updated
by exactly one rank. Memory per device is ``ceil(S / K)`` latents instead of ``S``. nerfstudio's trainer writes the
checkpoint on rank 0 only, so with ``K > 1`` every rank also writes its shard to
``nerfstudio_models/latents_shard{rank}of{K}.pt`` at each save (:func:`collect_latents` merges them back).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Type, Union

import torch
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.model_components.ray_samplers import UniformSampler
from nerfstudio.model_components.renderers import AccumulationRenderer, DepthRenderer, RGBRenderer
from nerfstudio.model_components.scene_colliders import AABBBoxCollider
from nerfstudio.models.base_model import Model, ModelConfig
from nerfstudio.utils import colormaps
from torch import Tensor, nn
from torchmetrics.functional import structural_similarity_index_measure

from prob3d_plugins.common.constants import SCENE_BOUND
from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.common.files import CheckpointError
from prob3d_plugins.common.image_metrics import psnr
from prob3d_plugins.triplane.field import (
    LatentDecoder,
    LatentDecoderConfig,
    TriplaneDecoder,
    TriplaneDecoderConfig,
)
from prob3d_plugins.triplane.losses import latent_l2, latent_tv


class LatentTable(nn.Module):
    """The rows of an ``S``-scene latent table owned by one rank (scene ``s`` -> rank ``s % world``, row
    ``s // world``). ``weight`` holds raw (unbounded) values; latents are ``tanh(weight)``."""

    def __init__(
        self, num_scenes: int, shape: Tuple[int, int, int], rank: int = 0, world_size: int = 1, init_scale: float = 1e-4
    ) -> None:
        super().__init__()
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        self.num_scenes, self.shape, self.rank, self.world_size = num_scenes, tuple(shape), rank, world_size
        rows = math.ceil(num_scenes / world_size)
        self.weight = nn.Parameter(torch.empty(rows, math.prod(shape)).uniform_(-init_scale, init_scale))

    def owned_scenes(self) -> Tensor:
        """Global indices of the scenes this rank holds, in row order."""
        return torch.arange(self.rank, self.num_scenes, self.world_size)

    def rows(self, scenes: Tensor) -> Tensor:
        """Local rows of global scene indices (all must be owned by this rank)."""
        if bool((scenes % self.world_size != self.rank).any()):
            raise ValueError(f"rank {self.rank} does not hold scenes {scenes[scenes % self.world_size != self.rank]}")
        return torch.div(scenes, self.world_size, rounding_mode="floor")

    def forward(self, scenes: Tensor) -> Tensor:
        """Bounded latents ``[B, C, r, r]`` of global scene indices ``[B]``."""
        return torch.tanh(self.weight[self.rows(scenes)]).reshape(-1, *self.shape)

    def all_latents(self) -> Tensor:
        """Bounded latents of every owned scene, ``[S_local, C, r, r]`` (row order = :meth:`owned_scenes`)."""
        n = len(self.owned_scenes())
        return torch.tanh(self.weight[:n]).reshape(n, *self.shape)


@dataclass
class LatentRendererConfig:
    """Sampling of the volume renderer shared by training and posterior sampling."""

    num_samples: int = 48
    """Stratified samples per ray inside the scene box."""
    scene_bound: float = SCENE_BOUND
    """Half side of the box the triplane spans (world coordinates divided by it lie in [-1, 1])."""


class LatentRenderer(nn.Module):
    """D1 + D2 + sampler + renderers: renders latents at rays (usable without a nerfstudio pipeline)."""

    def __init__(self, d1: LatentDecoder, d2: TriplaneDecoder, config: Optional[LatentRendererConfig] = None) -> None:
        super().__init__()
        self.d1, self.d2 = d1, d2
        self.config = config or LatentRendererConfig()
        b = self.config.scene_bound
        from nerfstudio.data.scene_box import SceneBox

        self.collider = AABBBoxCollider(SceneBox(aabb=torch.tensor([[-b, -b, -b], [b, b, b]])), near_plane=0.05)
        self.sampler = UniformSampler(num_samples=self.config.num_samples, single_jitter=False)
        self.renderer_rgb = RGBRenderer(background_color="white")
        self.renderer_depth = DepthRenderer(method="expected")
        self.renderer_accumulation = AccumulationRenderer()

    def planes(self, latents: Tensor) -> Tensor:
        """Triplanes ``[B, 3, F, R, R]`` of latents ``[B, C, r, r]`` (D1)."""
        return self.d1(latents)

    def render_planes(self, planes: Tensor, ray_bundle: RayBundle, ray_scene: Optional[Tensor] = None) -> Dict:
        """Render rays ``[N]``; ray ``i`` uses ``planes[ray_scene[i]]`` (all rays use ``planes[0]`` if None).

        Returns ``rgb [N, 3]``, ``accumulation [N, 1]``, ``depth [N, 1]`` (expected distance along the ray) and
        ``z_depth [N, 1]`` (along the camera's optical axis, the collection's depth convention).
        """
        ray_bundle = self.collider(ray_bundle)  # the box of the collection (rays that already have nears are kept)
        samples = self.sampler(ray_bundle)
        points = samples.frustums.get_positions() / self.config.scene_bound  # [N, S, 3]
        n, s = points.shape[:2]
        if ray_scene is None or planes.shape[0] == 1:
            density, rgb = self.d2(planes[0], points.reshape(-1, 3))
        else:
            density = points.new_zeros(n * s, 1)
            rgb = points.new_zeros(n * s, 3)
            flat_scene = ray_scene.reshape(-1, 1).expand(n, s).reshape(-1)
            flat_points = points.reshape(-1, 3)
            for u in torch.unique(ray_scene).tolist():
                mask = flat_scene == u
                d_u, c_u = self.d2(planes[u], flat_points[mask])
                density = density.index_put((mask,), d_u)
                rgb = rgb.index_put((mask,), c_u)
        density, rgb = density.reshape(n, s, 1), rgb.reshape(n, s, 3)
        weights = samples.get_weights(density)
        depth = self.renderer_depth(weights=weights, ray_samples=samples)
        norm = (ray_bundle.metadata or {}).get("directions_norm")
        return {
            "rgb": self.renderer_rgb(rgb=rgb, weights=weights),
            "accumulation": self.renderer_accumulation(weights=weights),
            "depth": depth,
            "z_depth": depth / norm if norm is not None else depth,
        }

    def forward(self, latents: Tensor, ray_bundle: RayBundle, ray_scene: Optional[Tensor] = None) -> Dict:
        """:meth:`render_planes` of ``D1(latents)``."""
        return self.render_planes(self.planes(latents), ray_bundle, ray_scene)


def render_latent(renderer: LatentRenderer, z: Tensor, ray_bundle: RayBundle, chunk: int = 4096) -> Dict[str, Tensor]:
    """Render one latent ``z [C, r, r]`` at every ray of ``ray_bundle`` (any leading shape, flattened), in chunks.
    Differentiable with respect to ``z`` (and the decoders)."""
    flat = ray_bundle.flatten() if len(ray_bundle.shape) != 1 else ray_bundle
    planes = renderer.planes(z[None] if z.dim() == 3 else z)
    parts = [renderer.render_planes(planes, flat[i : i + chunk]) for i in range(0, len(flat), chunk)]
    return {k: torch.cat([p[k] for p in parts]).reshape(*ray_bundle.shape, -1) for k in parts[0]}


@dataclass
class TriplaneLatentModelConfig(ModelConfig):
    """Config of the triplane-latent auto-decoder."""

    _target: Type = field(default_factory=lambda: TriplaneLatentModel)
    """Target class to instantiate."""
    enable_collider: bool = False
    """Off: nerfstudio's default NearFarCollider (near 2, far 6) would set every ray's near/far before the model's
    own ``AABBBoxCollider`` (which leaves rays with a near/far alone), and training would sample a different interval
    than :func:`render_latent` does outside training."""
    latent_resolution: int = 8
    """r: side of the latent grid."""
    latent_decoder: LatentDecoderConfig = field(default_factory=LatentDecoderConfig)
    """D1 (its ``latent_channels`` is C)."""
    triplane_decoder: TriplaneDecoderConfig = field(default_factory=TriplaneDecoderConfig)
    """D2."""
    num_samples: int = 48
    """Stratified samples per ray."""
    latent_init_scale: float = 1e-4
    """Latents start uniform in +-this (SSDNeRF)."""
    rgb_loss_mult: float = 1.0
    """Weight of the RGB MSE."""
    latent_l2_mult: float = 1e-3
    """Weight of mean(Z^2) over the batch's scenes (SSDNeRF ``RegLoss``: 3e-3 on sums over a 128^2 code)."""
    latent_tv_mult: float = 1e-2
    """Weight of TV(Z) over the batch's scenes."""


class TriplaneLatentModel(Model):
    """Auto-decoder over the scenes of a collection (see the module docstring)."""

    config: TriplaneLatentModelConfig

    def populate_modules(self) -> None:
        super().populate_modules()
        meta = self.kwargs.get("metadata") or {}
        if "num_scenes" not in meta:
            raise ConfigError("triplane-latent needs the prob3d-collection dataparser (scene indices per camera)")
        cfg = self.config
        if cfg.triplane_decoder.plane_features != cfg.latent_decoder.plane_features:
            raise ConfigError("latent_decoder.plane_features must equal triplane_decoder.plane_features")
        self.scene_names: List[str] = list(meta["scene_names"])
        rank, world = meta.get("scene_shard", (0, 1))
        shape = (cfg.latent_decoder.latent_channels, cfg.latent_resolution, cfg.latent_resolution)
        self.latents = LatentTable(int(meta["num_scenes"]), shape, rank, world, cfg.latent_init_scale)
        self.field = LatentRenderer(
            cfg.latent_decoder.setup(),
            cfg.triplane_decoder.setup(),
            LatentRendererConfig(num_samples=cfg.num_samples, scene_bound=float(self.scene_box.aabb.abs().max())),
        )
        if world > 1:
            from torch.nn.parallel import DistributedDataParallel

            DistributedDataParallel._set_params_and_buffers_to_ignore_for_model(self, ["latents.weight"])
        self._batch_latents: Optional[Tensor] = None

    @property
    def latent_shape(self) -> Tuple[int, int, int]:
        """``(C, r, r)``."""
        return self.latents.shape  # type: ignore[return-value]

    def get_param_groups(self) -> Dict[str, List[nn.Parameter]]:
        return {"latents": [self.latents.weight], "decoders": list(self.field.parameters())}

    def get_training_callbacks(
        self, training_callback_attributes: TrainingCallbackAttributes
    ) -> List[TrainingCallback]:
        if self.latents.world_size == 1:
            return []
        trainer = training_callback_attributes.trainer

        def save_shard(step: int) -> None:
            if trainer is None or step % trainer.config.steps_per_save:
                return
            path = Path(trainer.checkpoint_dir) / f"latents_shard{self.latents.rank}of{self.latents.world_size}.pt"
            path.parent.mkdir(parents=True, exist_ok=True)
            torch.save(
                {"scenes": self.latents.owned_scenes(), "latents": self.latents.all_latents().detach().cpu()}, path
            )

        return [
            TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], save_shard, update_every_num_iters=1)
        ]

    def get_outputs(self, ray_bundle: RayBundle) -> Dict[str, Union[Tensor, List]]:
        meta = ray_bundle.metadata or {}
        if "scene_index" not in meta:
            raise ConfigError("rays carry no scene_index (use the prob3d-collection dataparser)")
        scene = meta["scene_index"].reshape(-1).long()
        unique, inverse = torch.unique(scene, return_inverse=True)
        latents = self.latents(unique.cpu()).to(ray_bundle.origins.device)
        self._batch_latents = latents
        outputs = self.field(latents, ray_bundle, inverse)
        return outputs

    def get_metrics_dict(self, outputs, batch) -> Dict[str, Tensor]:
        image = batch["image"].to(self.device)[..., :3]
        return {"psnr": psnr(outputs["rgb"], image)}

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        image = batch["image"].to(self.device)[..., :3]
        loss = {"rgb_loss": self.config.rgb_loss_mult * torch.mean((outputs["rgb"] - image) ** 2)}
        if self.training and self._batch_latents is not None:
            loss["latent_l2"] = self.config.latent_l2_mult * latent_l2(self._batch_latents)
            loss["latent_tv"] = self.config.latent_tv_mult * latent_tv(self._batch_latents)
        return loss

    def get_image_metrics_and_images(self, outputs, batch) -> Tuple[Dict[str, float], Dict[str, Tensor]]:
        image = batch["image"].to(self.device)[..., :3]
        rgb = outputs["rgb"]
        a = torch.moveaxis(image, -1, 0)[None]
        b = torch.moveaxis(rgb, -1, 0)[None]
        metrics = {
            "psnr": float(psnr(rgb, image)),
            "ssim": float(structural_similarity_index_measure(b, a, data_range=1.0)),
        }
        images = {
            "img": torch.cat([image, rgb], dim=1),
            "accumulation": colormaps.apply_colormap(outputs["accumulation"]),
            "depth": colormaps.apply_depth_colormap(outputs["depth"], accumulation=outputs["accumulation"]),
        }
        return metrics, images


def collect_latents(model: TriplaneLatentModel, checkpoint_dir: Optional[Path] = None) -> Tensor:
    """Every scene's latent ``[S, C, r, r]``: the model's own table when it holds all scenes (one process), else the
    ``latents_shard*`` files of a multi-device run in ``checkpoint_dir`` merged by scene index."""
    table = model.latents
    if table.world_size == 1:
        return table.all_latents().detach().cpu()
    out = torch.full((table.num_scenes, *table.shape), float("nan"))
    for path in sorted(Path(checkpoint_dir or ".").glob(f"latents_shard*of{table.world_size}.pt")):
        shard = torch.load(path, map_location="cpu", weights_only=True)
        out[shard["scenes"]] = shard["latents"]
    if torch.isnan(out).any():
        raise CheckpointError(f"latent shards missing in {checkpoint_dir}")
    return out
