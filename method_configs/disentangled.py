"""Volumetric disentanglement methods: ``disentangled-nerf`` (nerfacto hash fields, for a GPU; it also runs on a CPU,
slowly) and ``disentangled-nerf-small`` (k-planes fields, a CPU preset for toy object-removal scenes).

Both read ``prob3d-masked`` data (per-frame foreground masks) through the ``ForegroundMaskDataManager``, so each
training ray carries its mask value. On several-object data (id masks or one mask folder per object) the model
trains one background volume per object (``--pipeline.model.num-objects`` overrides the data's count). Importing this module applies :mod:`prob3d_plugins.common.compat`.
"""

from __future__ import annotations

from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import CosineDecaySchedulerConfig, ExponentialDecaySchedulerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig
from nerfstudio.plugins.types import MethodSpecification
from prob3d_plugins.method_configs.kplanes import STATIC_LOSSES, _small

from prob3d_plugins.common import compat
from prob3d_plugins.disentangle.dataparser import MaskedSceneDataParserConfig
from prob3d_plugins.disentangle.foreground_masks import ForegroundMaskDataManagerConfig
from prob3d_plugins.disentangle.model import DisentangledModelConfig

compat.apply()


def disentangled_model(small: bool = False) -> DisentangledModelConfig:
    """Paper-like defaults: two nerfacto-style hash fields on one proposal sampler; ``small``: k-planes fields."""
    model = DisentangledModelConfig(
        field_type="nerfacto",
        loss_coefficients=dict(STATIC_LOSSES),
        num_proposal_samples=(256, 96),
        num_samples=48,
        eval_num_rays_per_chunk=1 << 15,
    )
    if small:
        _small(model)
        model.field_type = "kplanes"
        model.decoder = "explicit"
    return model


def _trainer(name: str, model: DisentangledModelConfig, iterations: int, rays: int, small: bool) -> TrainerConfig:
    if small:
        opt = {
            "optimizer": AdamOptimizerConfig(lr=0.01, eps=1e-12),
            "scheduler": CosineDecaySchedulerConfig(
                warm_up_end=max(1, iterations // 20), learning_rate_alpha=0.0, max_steps=iterations
            ),
        }
    else:  # nerfacto's optimiser settings
        opt = {
            "optimizer": AdamOptimizerConfig(lr=1e-2, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=iterations),
        }
    return TrainerConfig(
        method_name=name,
        steps_per_eval_batch=500 if not small else 100,
        steps_per_eval_image=500 if not small else 10_000,
        steps_per_eval_all_images=iterations if not small else 1_000_000,
        steps_per_save=2000 if not small else iterations,
        max_num_iterations=iterations,
        mixed_precision=not small,
        save_only_latest_checkpoint=True,
        pipeline=VanillaPipelineConfig(
            datamanager=ForegroundMaskDataManagerConfig(
                dataparser=MaskedSceneDataParserConfig(),
                train_num_rays_per_batch=rays,
                eval_num_rays_per_batch=rays,
            ),
            model=model,
        ),
        optimizers={"proposal_networks": dict(opt), "fields": dict(opt)},
        machine=MachineConfig(device_type=compat.default_device_type()),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer" if not small else "tensorboard",
    )


disentangled_nerf_method = MethodSpecification(
    config=_trainer("disentangled-nerf", disentangled_model(), iterations=30000, rays=4096, small=False),
    description="Volumetric disentanglement: full + background volumes (masked loss), foreground by subtraction",
)
disentangled_nerf_small_method = MethodSpecification(
    config=_trainer("disentangled-nerf-small", disentangled_model(small=True), iterations=1000, rays=1024, small=True),
    description="Volumetric disentanglement CPU preset (k-planes fields) for prob3d-make-scene object-removal scenes",
)
