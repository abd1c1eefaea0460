"""K-Planes methods through nerfstudio's own machinery: registry, Trainer, ns-eval, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from nerfstudio.configs.method_configs import all_methods
from nerfstudio.data.dataparsers.dnerf_dataparser import DNeRFDataParserConfig
from nerfstudio.engine.trainer import TrainerConfig
from prob3d_plugins.method_configs import kplanes as kp

from prob3d_plugins.kplanes.model import KPlanesModelConfig, time_plane_images
from prob3d_plugins.scenes.dataparser import Prob3dSceneDataParserConfig
from prob3d_plugins.scripts.make_scene import main as make_scene


def test_methods_are_registered():
    for name in (
        "kplanes",
        "kplanes-dynamic",
        "kplanes-appearance",
        "kplanes-small",
        "kplanes-dynamic-small",
        "kplanes-appearance-small",
    ):
        assert name in all_methods, name
        assert isinstance(all_methods[name].pipeline.model, KPlanesModelConfig), name
    assert all_methods["kplanes"].pipeline.model.grid_base_resolution == (128, 128, 128)
    assert all_methods["kplanes-dynamic"].pipeline.model.multiscale_res == (1, 2, 4, 8)
    assert all_methods["kplanes-appearance"].pipeline.model.appearance_embedding_dim == 32


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("kp_scenes")
    out = {}
    for kind in ("static", "dynamic", "appearance"):
        out[kind] = root / kind
        assert (
            make_scene(
                [
                    kind,
                    "--output-dir",
                    str(out[kind]),
                    "--resolution",
                    "24",
                    "--num-train",
                    "6",
                    "--num-eval",
                    "2",
                    "--no-progress",
                ]
            )
            == 0
        )
    return out


KP = dict(eval_chunk=None, torch_implementation=False, mixed_precision=None, experiment_name=None)
"""Options of the tiny configs of this module: the presets' render chunk, implementation, precision and experiment name."""


def _shrink(config: TrainerConfig) -> TrainerConfig:
    """Smaller grids and fewer samples for the K-Planes models of these tests."""
    model = config.pipeline.model
    model.grid_base_resolution = tuple(16 for _ in model.grid_base_resolution[:3])
    model.proposal_net_args_list = [
        {"num_output_coords": 4, "resolution": [16, 16, 16]},
        {"num_output_coords": 4, "resolution": [32, 32, 32]},
    ]
    model.num_proposal_samples = (32, 16)
    model.num_samples = 16
    return config


@pytest.fixture
def tiny_kplanes(tiny_config):
    """``tiny_kplanes(method_config, data, dataparser, out, iterations)``: the shared tiny config, K-Planes sized."""

    def make(config: TrainerConfig, data: Path, dataparser, out: Path, iterations: int) -> TrainerConfig:
        return _shrink(tiny_config(config, data, out, iterations, dataparser=dataparser, **KP))

    return make


def _fixed_batch_loss(pipeline, batch_rays) -> float:
    bundle, batch = batch_rays
    pipeline.eval()
    with torch.no_grad():
        outputs = pipeline.model(bundle)
        loss = pipeline.model.get_loss_dict(outputs, batch)["rgb"]
    pipeline.train()
    return float(loss)


def test_static_training_lowers_loss_and_ns_eval_writes_psnr(scenes, tmp_path, tiny_kplanes):
    from nerfstudio.scripts.eval import ComputePSNR

    config = tiny_kplanes(
        kp.kplanes_small_method.config, scenes["static"], Prob3dSceneDataParserConfig(), tmp_path, iterations=40
    )
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    torch.manual_seed(0)
    fixed = trainer.pipeline.datamanager.next_train(0)
    before = _fixed_batch_loss(trainer.pipeline, fixed)
    trainer.train()
    after = _fixed_batch_loss(trainer.pipeline, fixed)
    assert after < 0.7 * before, (before, after)
    config.save_config()  # ns-train does this in its main()
    config_path = config.get_base_dir() / "config.yml"
    assert config_path.is_file()
    out_json = tmp_path / "eval.json"
    ComputePSNR(load_config=config_path, output_path=out_json).main()
    results = json.loads(out_json.read_text())
    assert results["method_name"] == "kplanes-small"
    assert 5.0 < results["results"]["psnr"] < 60.0
    assert "psnr_std" in results["results"] and "ssim" in results["results"]


@pytest.mark.parametrize("decoder", ["explicit", "hybrid"])
def test_decoders_train(scenes, tmp_path, decoder, tiny_kplanes):
    config = tiny_kplanes(
        kp.kplanes_small_method.config, scenes["static"], Prob3dSceneDataParserConfig(), tmp_path, iterations=3
    )
    config.pipeline.model.decoder = decoder
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    assert (config.get_checkpoint_dir() / "step-000000002.ckpt").is_file()


def test_dynamic_training_derives_time_resolution_and_renders_static_part(scenes, tmp_path, tiny_kplanes):
    config = tiny_kplanes(
        kp.kplanes_dynamic_small_method.config, scenes["dynamic"], DNeRFDataParserConfig(), tmp_path, iterations=3
    )
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    model = trainer.pipeline.model
    assert model.time_resolution == 3  # 6 distinct training times -> T = 3
    assert model.field.encoding.time_planes()[0].shape[-2] == 3
    trainer.train()
    camera = trainer.pipeline.datamanager.eval_dataset.cameras[0:1]
    model.eval()
    outputs = model.get_outputs_for_camera(camera)
    assert outputs["rgb_static"].shape == outputs["rgb"].shape == (24, 24, 3)
    assert torch.all(outputs["rgb_dynamic_residual"] >= 0)
    images = time_plane_images(model)
    assert set(images) == {"xt", "yt", "zt"} and images["xt"].shape[0] == 3

    from prob3d_plugins.kplanes.interpret import Decompose, TimePlanes, decompose, save_time_planes

    config.save_config()
    config_path = config.get_base_dir() / "config.yml"
    pngs = save_time_planes(TimePlanes(load_config=config_path, output_dir=tmp_path / "tp"))
    assert len(pngs) == 3 * len(config.pipeline.model.multiscale_res) and all(p.is_file() for p in pngs)
    parts = decompose(Decompose(load_config=config_path, output_dir=tmp_path / "dec", max_images=1, progress=False))
    assert sorted(p.name for p in parts) == ["0000_rgb.png", "0000_rgb_dynamic_residual.png", "0000_rgb_static.png"]


def test_dynamic_method_on_static_data_errors(scenes, tmp_path, tiny_kplanes):
    config = tiny_kplanes(
        kp.kplanes_dynamic_small_method.config, scenes["static"], Prob3dSceneDataParserConfig(), tmp_path, iterations=2
    )
    trainer = config.setup(local_rank=0, world_size=1)
    with pytest.raises(ValueError, match="needs data with per-frame times"):
        trainer.setup()


def test_appearance_training(scenes, tmp_path, tiny_kplanes):
    config = tiny_kplanes(
        kp.kplanes_appearance_small_method.config,
        scenes["appearance"],
        Prob3dSceneDataParserConfig(),
        tmp_path,
        iterations=3,
    )
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    field = trainer.pipeline.model.field
    assert field.appearance_embedding.weight.shape == (6, 32)
    assert trainer.pipeline.model.config.is_contracted


def test_left_half_appearance_protocol_fits_the_test_exposure(scenes, tmp_path, tiny_kplanes):
    """The test image's code is fitted on its left half: it lowers the left-half error against the mean code."""
    config = tiny_kplanes(
        kp.kplanes_appearance_small_method.config,
        scenes["appearance"],
        Prob3dSceneDataParserConfig(),
        tmp_path,
        iterations=15,
    )
    config.pipeline.appearance_steps = 10
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    pipeline = trainer.pipeline
    fitted = pipeline.get_average_eval_image_metrics(get_std=True)
    assert set(fitted) >= {"psnr", "psnr_std", "ssim"} and "lpips" not in fitted

    camera, batch = next(iter(pipeline.datamanager.fixed_indices_eval_dataloader))
    image = batch["image"][..., :3]
    half = image.shape[1] // 2
    model = pipeline.model
    model.zero_grad(set_to_none=True)
    code = pipeline.fit_appearance(camera, batch["image"])
    assert code.shape == (32,)
    assert all(p.grad is None for p in model.parameters())  # the model stays frozen

    def left_mse(test_code):
        model.eval()
        model.field.set_test_appearance(test_code)
        with torch.no_grad():
            rgb = model.get_outputs_for_camera(camera)["rgb"]
        model.field.set_test_appearance(None)
        return float(((rgb[:, :half] - image[:, :half]) ** 2).mean())

    assert left_mse(code) < left_mse(None)


def test_unbounded_data_is_contracted_by_default_and_said(scenes, tmp_path, capsys, tiny_kplanes):
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    # nerfstudio-data scales the cameras into the unit box, as for a real (unbounded) capture
    parser = NerfstudioDataParserConfig(eval_mode="filename")
    config = tiny_kplanes(kp.kplanes_small_method.config, scenes["static"], parser, tmp_path, iterations=1)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    out = " ".join(capsys.readouterr().out.split())
    assert trainer.pipeline.model.config.is_contracted and "contracting the scene" in out
    ours = tiny_kplanes(
        kp.kplanes_small_method.config, scenes["static"], Prob3dSceneDataParserConfig(), tmp_path, iterations=1
    )
    trainer = ours.setup(local_rank=0, world_size=1)
    trainer.setup()
    assert not trainer.pipeline.model.config.is_contracted
    assert "bounded scene (the parser marks it bounded)" in " ".join(capsys.readouterr().out.split())


def test_appearance_method_on_phototourism_data(scenes, tmp_path, tiny_kplanes):
    from nerfstudio.data.dataparsers.phototourism_dataparser import PhototourismDataParserConfig

    config = tiny_kplanes(
        kp.kplanes_appearance_small_method.config,
        scenes["appearance"],
        PhototourismDataParserConfig(),
        tmp_path,
        iterations=2,
    )
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    assert trainer.pipeline.model.field.appearance_embedding.weight.shape[0] == len(
        trainer.pipeline.datamanager.train_dataset
    )


def test_rgba_blender_data_trains_on_random_background_and_evaluates_on_white(tmp_path, tiny_kplanes):
    from nerfstudio.data.dataparsers.blender_dataparser import BlenderDataParserConfig

    out = tmp_path / "col"
    args = [
        "collection",
        "--output-dir",
        str(out),
        "--num-instances",
        "1",
        "--num-heldout",
        "0",
        "--num-train",
        "4",
        "--num-eval",
        "1",
    ]
    assert make_scene(args + ["--resolution", "24", "--no-progress"]) == 0
    config = tiny_kplanes(
        kp.kplanes_method.config,
        out / "instance_00000",
        BlenderDataParserConfig(alpha_color=None),
        tmp_path,
        iterations=2,
    )
    config.pipeline.model.multiscale_res = (1,)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    pipeline = trainer.pipeline
    assert pipeline.datamanager.train_dataset[0]["image"].shape[-1] == 4
    trainer.train()
    model = pipeline.model
    bundle, batch = pipeline.datamanager.next_train(0)
    model.train()
    outputs = model(bundle)
    losses = [
        float(model.get_loss_dict(outputs, batch, model.get_metrics_dict(outputs, batch))["rgb"]) for _ in range(2)
    ]
    assert losses[0] != losses[1]  # a fresh random background each time
    metrics = pipeline.get_average_eval_image_metrics()
    assert model.renderer_rgb.background_color == "white" and metrics["psnr"] > 0
