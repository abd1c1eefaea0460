"""Nerfbusters method specifications: ``nerfbusters`` (the paper's fine-tune, GPU) and ``nerfbusters-small`` (CPU)
fine-tune a nerfstudio ``nerfacto`` run: ``ns-train nerfbusters --pipeline.init-checkpoint RUN ... nerfbusters-data
--data DIR``; ``nerfbusters-kplanes`` and ``nerfbusters-kplanes-small`` fine-tune a ``kplanes`` / ``kplanes-small``
run the same way (same terms, optimiser and steps; the K-Planes model settings of the base preset).
Importing this module applies :mod:`prob3d_plugins.common.compat`.
"""

from __future__ import annotations

import dataclasses

from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManagerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.plugins.types import MethodSpecification
from prob3d_plugins.method_configs.kplanes import static_model

from prob3d_plugins.common import compat
from prob3d_plugins.common.camera_metadata import CameraMetadataDataManagerConfig
from prob3d_plugins.nerfbusters.kplanes_model import NerfbustersKPlanesModelConfig
from prob3d_plugins.nerfbusters.model import NerfbustersModelConfig
from prob3d_plugins.nerfbusters.pipeline import NerfbustersPipelineConfig
from prob3d_plugins.protocol.dataparser import NerfbustersDataParserConfig

compat.apply()


def _optimizers() -> dict:
    """Adam 1e-2 with no scheduler for both parameter groups (the reference's fine-tune)."""
    opt = {"optimizer": AdamOptimizerConfig(lr=1e-2, eps=1e-15), "scheduler": None}
    return {"proposal_networks": dict(opt), "fields": dict(opt)}


def nerfbusters_config(small: bool = False) -> TrainerConfig:
    """``nerfbusters``: 5k steps, 4096 rays, 40 cubes; ``-small``: 300 steps, 1024 rays, 4 cubes, regulariser weights
    x10, 2 RegNeRF patches of 8^2, torch field."""
    model = NerfbustersModelConfig(eval_num_rays_per_chunk=1 << 15, average_init_density=0.01)
    if small:
        model.implementation = "torch"
        # 4 cubes cost ~0.9x a base step on 2 cores; with 40 x 5000 cube-steps of the paper out of reach, the
        # visibility loss's and the regulariser's weights are raised 10x (at 1 cube and 0.1, DSDS barely moved a toy
        # scene in 150 steps).
        model.num_cubes = 4
        model.cube_chunk = 4
        model.regulariser_weight_scale = 10.0
        model.regnerf_num_patches = 2
        model.regnerf_patch_resolution = 8
        model.eval_num_rays_per_chunk = 4096
    iterations = 300 if small else 5001
    rays = 1024 if small else 4096
    return TrainerConfig(
        method_name="nerfbusters-small" if small else "nerfbusters",
        steps_per_eval_batch=1000 if not small else 100,
        steps_per_eval_image=1000 if not small else 10_000,
        steps_per_eval_all_images=0 if not small else 1_000_000,
        steps_per_save=5000 if not small else iterations,
        max_num_iterations=iterations,
        mixed_precision=not small,
        save_only_latest_checkpoint=False if not small else True,
        pipeline=NerfbustersPipelineConfig(
            datamanager=VanillaDataManagerConfig(
                dataparser=NerfbustersDataParserConfig(),
                train_num_rays_per_batch=rays,
                eval_num_rays_per_batch=rays,
            ),
            model=model,
        ),
        optimizers=_optimizers(),
        machine=MachineConfig(device_type=compat.default_device_type()),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer" if not small else "tensorboard",
    )


def nerfbusters_kplanes_config(small: bool = False) -> TrainerConfig:
    """``nerfbusters-kplanes``: the ``kplanes`` model + the Nerfbusters terms, fine-tuned as ``nerfbusters`` (5k steps,
    4096 rays, 40 cubes, Adam 1e-2, no schedule); ``-small``: the ``kplanes-small`` model, 1000 steps, 1024 rays,
    4 cubes, the visibility and regulariser weights x10 (as ``nerfbusters-small``)."""
    base = static_model(small=small)
    values = {f.name: getattr(base, f.name) for f in dataclasses.fields(base) if f.init and f.name != "_target"}
    model = NerfbustersKPlanesModelConfig(**values)
    if small:
        model.num_cubes = 4
        model.cube_chunk = 4
        model.regulariser_weight_scale = 10.0
        model.regnerf_num_patches = 2
        model.regnerf_patch_resolution = 8
    config = nerfbusters_config(small=small)
    config.method_name = "nerfbusters-kplanes-small" if small else "nerfbusters-kplanes"
    config.max_num_iterations = 1000 if small else 5001
    config.steps_per_save = config.max_num_iterations if small else config.steps_per_save
    config.pipeline.model = model
    config.pipeline.datamanager = CameraMetadataDataManagerConfig(
        dataparser=NerfbustersDataParserConfig(),
        train_num_rays_per_batch=config.pipeline.datamanager.train_num_rays_per_batch,
        eval_num_rays_per_batch=config.pipeline.datamanager.eval_num_rays_per_batch,
    )
    return config


nerfbusters_method = MethodSpecification(
    config=nerfbusters_config(),
    description="Nerfbusters: fine-tune a nerfacto run with the visibility loss and DSDS (local 3D diffusion prior)",
)
nerfbusters_small_method = MethodSpecification(
    config=nerfbusters_config(small=True),
    description="Nerfbusters CPU preset (300 steps, 1024 rays, 4 cubes per step, regulariser weights x10, torch nerfacto field)",
)
nerfbusters_kplanes_method = MethodSpecification(
    config=nerfbusters_kplanes_config(),
    description="Nerfbusters on a K-Planes base: fine-tune a kplanes run with the visibility loss and DSDS",
)
nerfbusters_kplanes_small_method = MethodSpecification(
    config=nerfbusters_kplanes_config(small=True),
    description="Nerfbusters on kplanes-small (CPU: 1000 steps, 1024 rays, 4 cubes per step, weights x10)",
)
