"""K-Planes methods: ``kplanes``, ``kplanes-dynamic``, ``kplanes-appearance`` (paper defaults, for a GPU) and their
``-small`` CPU presets (a laptop finishes the demo scene in minutes).

Regulariser weights are the paper's converted exactly to our mean normalisation (``prob3d_plugins/kplanes/
losses.py``): plane TV x 12 x scales (NeRF-synthetic 1e-4 -> 3.6e-3, D-NeRF and Phototourism x48), time
smoothness and L1-time x 3 x scales (D-NeRF 1e-2 -> 0.12, 1e-4 -> 1.2e-3), proposal TV x 24 and proposal time terms
x 6 (the original sums over its two proposal networks). The ``-small`` presets run 2 scales and convert for 2.
``kplanes`` and ``kplanes-dynamic`` read Blender / D-NeRF data with ``kplanes-blender-data`` / ``kplanes-dnerf-data``
(``prob3d_plugins/kplanes/dataparsers.py``): the reference's +-1.3 box and ``alpha_color=None``, so that they
train on random backgrounds against the RGBA ground truth and evaluate on white, as the reference does (nerfstudio's
parsers would composite on white first). Any other registered parser can be named on the command line.
Importing this module applies :mod:`prob3d_plugins.common.compat`.
"""

from __future__ import annotations

from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.data.dataparsers.phototourism_dataparser import PhototourismDataParserConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import CosineDecaySchedulerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig
from nerfstudio.plugins.types import MethodSpecification

from prob3d_plugins.common import compat
from prob3d_plugins.common.camera_metadata import CameraMetadataDataManagerConfig
from prob3d_plugins.common.schedule_trainer import ScheduleFollowingTrainerConfig
from prob3d_plugins.kplanes.appearance_eval import AppearanceEvalPipelineConfig
from prob3d_plugins.kplanes.dataparsers import KPlanesBlenderDataParserConfig, KPlanesDNeRFDataParserConfig
from prob3d_plugins.kplanes.losses import weight_from_original
from prob3d_plugins.kplanes.model import KPlanesModelConfig
from prob3d_plugins.protocol.pipeline import ProtocolPipelineConfig
from prob3d_plugins.scenes.dataparser import Prob3dSceneDataParserConfig

compat.apply()

# The original repository's regulariser weights (paper configs, see ../shared/ANCHORS.md), converted to our mean
# normalisation exactly by ``weight_from_original`` (field terms x scales, proposal terms x the two networks).
ORIGINAL_STATIC = {"plane_tv": 1e-4, "plane_tv_proposal_net": 1e-4}
ORIGINAL_DYNAMIC = {
    "plane_tv": 1e-4,
    "plane_tv_proposal_net": 1e-4,
    "l1_time_planes": 1e-4,
    "l1_time_planes_proposal_net": 1e-4,
    "time_smoothness": 1e-2,
    "time_smoothness_proposal_net": 1e-3,
}
ORIGINAL_APPEARANCE = {"plane_tv": 2e-4, "plane_tv_proposal_net": 2e-4}


def converted(original: dict[str, float], num_scales: int, num_proposal_networks: int = 2) -> dict[str, float]:
    """Original regulariser weights in our normalisation."""
    return {k: weight_from_original(k, w, num_scales, num_proposal_networks) for k, w in original.items()}


STATIC_LOSSES = {"img": 1.0, "interlevel": 1.0, "distortion": 0.001, **converted(ORIGINAL_STATIC, 3)}
DYNAMIC_LOSSES = {"img": 1.0, "interlevel": 1.0, "distortion": 0.0, **converted(ORIGINAL_DYNAMIC, 4)}
APPEARANCE_LOSSES = {"img": 1.0, "interlevel": 1.0, "distortion": 0.0, **converted(ORIGINAL_APPEARANCE, 4)}


def _optimizers(lr: float, max_steps: int, warm_up: int = 512) -> dict:
    """Adam + warm-up cosine decay for both parameter groups, as the reference trainer."""
    opt = {
        "optimizer": AdamOptimizerConfig(lr=lr, eps=1e-12),
        "scheduler": CosineDecaySchedulerConfig(warm_up_end=warm_up, learning_rate_alpha=0.0, max_steps=max_steps),
    }
    return {"proposal_networks": dict(opt), "fields": dict(opt)}


def _trainer(
    name: str,
    model: KPlanesModelConfig,
    dataparser,
    iterations: int,
    rays: int,
    lr: float = 0.01,
    camera_res_scale_factor: float = 1.0,
    small: bool = False,
    pipeline: type[VanillaPipelineConfig] = ProtocolPipelineConfig,
) -> ScheduleFollowingTrainerConfig:
    """A trainer config for one K-Planes method (cosine schedules follow ``--max-num-iterations``)."""
    return ScheduleFollowingTrainerConfig(
        method_name=name,
        steps_per_eval_batch=500 if not small else 100,
        steps_per_eval_image=500 if not small else 10_000,
        steps_per_eval_all_images=iterations if not small else 1_000_000,
        steps_per_save=2000 if not small else iterations,
        max_num_iterations=iterations + 1 if not small else iterations,
        mixed_precision=not small,
        save_only_latest_checkpoint=True,
        pipeline=pipeline(
            datamanager=CameraMetadataDataManagerConfig(
                dataparser=dataparser,
                train_num_rays_per_batch=rays,
                eval_num_rays_per_batch=rays,
                camera_res_scale_factor=camera_res_scale_factor,
            ),
            model=model,
        ),
        optimizers=_optimizers(lr, iterations, warm_up=512 if not small else max(1, iterations // 20)),
        machine=MachineConfig(device_type=compat.default_device_type()),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer" if not small else "tensorboard",
    )


FIELD_TERMS = ("plane_tv", "time_smoothness", "l1_time_planes")
"""Regulariser weights of the field, which the conversion scales with the number of scales it sums."""


def _small(model: KPlanesModelConfig) -> KPlanesModelConfig:
    """Shrink a model for a 2-core CPU: coarser planes, fewer samples, short proposal warm-up, 2 scales.

    The field's regulariser weights are re-converted for the 2 scales the preset runs, so that they equal the
    original sums over those scales (``weight_from_original`` is linear in the number of scales)."""
    scales_before = len(model.multiscale_res)
    model.grid_base_resolution = (32, 32, 32)
    model.grid_feature_dim = 16
    model.multiscale_res = (1, 2)
    model.loss_coefficients = {
        k: (w * len(model.multiscale_res) / scales_before if k in FIELD_TERMS else w)
        for k, w in model.loss_coefficients.items()
    }
    model.num_proposal_samples = (64, 32)
    model.num_samples = 24
    model.proposal_net_args_list = [
        {"num_output_coords": 8, "resolution": [32, 32, 32]},
        {"num_output_coords": 8, "resolution": [64, 64, 64]},
    ]
    model.explicit_layers = 1
    model.proposal_warmup = 200
    model.proposal_weights_anneal_max_num_iters = 100
    model.eval_num_rays_per_chunk = 4096
    return model


def static_model(small: bool = False) -> KPlanesModelConfig:
    """``kplanes``: NeRF-synthetic hybrid, 32 features, base 128, scales [1, 2, 4]."""
    model = KPlanesModelConfig(
        loss_coefficients=dict(STATIC_LOSSES), explicit_layers=4, eval_num_rays_per_chunk=1 << 15
    )
    return _small(model) if small else model


def dynamic_model(small: bool = False) -> KPlanesModelConfig:
    """``kplanes-dynamic``: D-NeRF hybrid, base 64 x T (T = half the distinct times), scales [1, 2, 4, 8]."""
    model = KPlanesModelConfig(
        dynamic=True,
        grid_base_resolution=(64, 64, 64),
        multiscale_res=(1, 2, 4, 8),
        explicit_layers=4,
        loss_coefficients=dict(DYNAMIC_LOSSES),
        eval_num_rays_per_chunk=1 << 15,
    )
    return _small(model) if small else model


def appearance_model(small: bool = False) -> KPlanesModelConfig:
    """``kplanes-appearance``: Phototourism hybrid with scene contraction and 32-dim appearance codes."""
    model = KPlanesModelConfig(
        is_contracted=True,
        near_plane=0.05,
        far_plane=1000.0,
        appearance_embedding_dim=32,
        grid_base_resolution=(64, 64, 64),
        multiscale_res=(1, 2, 4, 8),
        proposal_net_args_list=[
            {"num_output_coords": 8, "resolution": [128, 128, 128]},
            {"num_output_coords": 8, "resolution": [256, 256, 256]},
        ],
        loss_coefficients=dict(APPEARANCE_LOSSES),
        eval_num_rays_per_chunk=1 << 15,
    )
    if small:
        _small(model)
        model.near_plane = 0.05
    return model


kplanes_method = MethodSpecification(
    config=_trainer("kplanes", static_model(), KPlanesBlenderDataParserConfig(), iterations=30000, rays=4096),
    description="K-Planes (static tri-planes, hybrid decoder; --pipeline.model.decoder explicit for the linear colour basis)",
)
kplanes_dynamic_method = MethodSpecification(
    config=_trainer(
        "kplanes-dynamic",
        dynamic_model(),
        KPlanesDNeRFDataParserConfig(),
        iterations=30000,
        rays=4096,
        camera_res_scale_factor=0.5,
    ),
    description="K-Planes hex-planes for dynamic scenes (D-NeRF data; time resolution from the data)",
)
kplanes_appearance_method = MethodSpecification(
    config=_trainer(
        "kplanes-appearance",
        appearance_model(),
        PhototourismDataParserConfig(),
        iterations=30000,
        rays=4096,
        pipeline=AppearanceEvalPipelineConfig,
    ),
    description="K-Planes with scene contraction and per-image appearance codes (Phototourism)",
)
kplanes_small_method = MethodSpecification(
    config=_trainer(
        "kplanes-small", static_model(small=True), Prob3dSceneDataParserConfig(), iterations=1000, rays=1024, small=True
    ),
    description="K-Planes CPU preset (coarse planes, few samples) for toy scenes such as data/demo",
)
kplanes_dynamic_small_method = MethodSpecification(
    config=_trainer(
        "kplanes-dynamic-small",
        dynamic_model(small=True),
        KPlanesDNeRFDataParserConfig(),
        iterations=1000,
        rays=1024,
        small=True,
    ),
    description="K-Planes dynamic CPU preset for prob3d-make-scene dynamic / small D-NeRF scenes",
)
kplanes_appearance_small_method = MethodSpecification(
    config=_trainer(
        "kplanes-appearance-small",
        appearance_model(small=True),
        Prob3dSceneDataParserConfig(),
        iterations=1000,
        rays=1024,
        small=True,
        pipeline=AppearanceEvalPipelineConfig,
    ),
    description="K-Planes appearance CPU preset for prob3d-make-scene appearance scenes",
)
