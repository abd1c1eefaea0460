"""Triplane-latent auto-decoder methods: ``triplane-latent`` (GPU-sized) and ``triplane-latent-small`` (CPU preset for
64^2 toy collections). Train with ``ns-train triplane-latent-small --data COLLECTION_DIR``.

Two parameter groups with their own learning rates, as SSDNeRF: ``latents`` (Adam 1e-2) and ``decoders``
(Adam 1e-3). Importing this module applies :mod:`prob3d_plugins.common.compat`.
"""

from __future__ import annotations

from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.plugins.types import MethodSpecification

from prob3d_plugins.common import compat
from prob3d_plugins.triplane.datamanager import CollectionDataManagerConfig
from prob3d_plugins.triplane.dataparser import CollectionDataParserConfig
from prob3d_plugins.triplane.field import LatentDecoderConfig, TriplaneDecoderConfig
from prob3d_plugins.triplane.model import TriplaneLatentModelConfig
from prob3d_plugins.triplane.pipeline import CollectionPipelineConfig

compat.apply()


def _trainer(name: str, model: TriplaneLatentModelConfig, iterations: int, rays: int, small: bool) -> TrainerConfig:
    """A TrainerConfig for one triplane-latent method."""
    return TrainerConfig(
        method_name=name,
        steps_per_eval_batch=500,
        steps_per_eval_image=1000 if not small else 100_000,
        steps_per_eval_all_images=iterations if not small else 1_000_000,
        steps_per_save=2000 if not small else 500,
        max_num_iterations=iterations,
        mixed_precision=not small,
        save_only_latest_checkpoint=True,
        pipeline=CollectionPipelineConfig(
            datamanager=CollectionDataManagerConfig(
                dataparser=CollectionDataParserConfig(),
                train_num_rays_per_batch=rays,
                eval_num_rays_per_batch=rays,
            ),
            model=model,
        ),
        optimizers={
            "latents": {
                "optimizer": AdamOptimizerConfig(lr=1e-2, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-3, max_steps=iterations),
            },
            "decoders": {
                "optimizer": AdamOptimizerConfig(lr=1e-3 if not small else 3e-3, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=iterations),
            },
        },
        machine=MachineConfig(device_type=compat.default_device_type()),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 14),
        vis="viewer" if not small else "tensorboard",
    )


triplane_latent_method = MethodSpecification(
    config=_trainer(
        "triplane-latent",
        TriplaneLatentModelConfig(
            latent_resolution=16,
            latent_decoder=LatentDecoderConfig(
                latent_channels=8, hidden_channels=128, num_upsamples=3, plane_features=16
            ),
            triplane_decoder=TriplaneDecoderConfig(plane_features=16, hidden_dim=64),
            num_samples=96,
        ),
        iterations=80_000,
        rays=4096,
        small=False,
    ),
    description="Triplane-latent auto-decoder (compressed latent -> D1 -> triplane -> D2), multi-scene",
)

triplane_latent_small_method = MethodSpecification(
    config=_trainer(
        "triplane-latent-small",
        TriplaneLatentModelConfig(
            latent_resolution=8,
            latent_decoder=LatentDecoderConfig(
                latent_channels=8, hidden_channels=32, num_upsamples=2, plane_features=8
            ),
            triplane_decoder=TriplaneDecoderConfig(plane_features=8, hidden_dim=64),
            num_samples=32,
        ),
        iterations=2000,
        rays=2048,
        small=True,
    ),
    description="Triplane-latent auto-decoder, CPU preset (8x8x8 latents, 32^2 planes)",
)
