"""prob3d-uncertainty / prob3d-uncertainty-render on 2-iteration runs of the four supported methods, and bad input."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from nerfstudio.configs.method_configs import all_methods

from prob3d_plugins.laplace.methods import SUPPORTED_METHODS
from prob3d_plugins.scripts.uncertainty import main, main_render


def _train(config) -> Path:
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    config.save_config()
    return config.get_base_dir() / "config.yml"


@pytest.fixture(scope="module")
def runs(tmp_path_factory, one_torch_thread, tiny_config) -> dict[str, Path]:
    from prob3d_plugins.nerfbusters.cube_prior import CubePrior, prior_preset
    from prob3d_plugins.protocol.dataparser import NerfbustersDataParserConfig
    from prob3d_plugins.scripts.make_scene import main as make_scene

    root = tmp_path_factory.mktemp("laplace_cli")
    static, removal = root / "static", root / "removal"
    small = ["--resolution", "16", "--num-train", "4", "--num-eval", "2", "--no-progress"]
    assert make_scene(["static", "--output-dir", str(static), *small]) == 0
    assert make_scene(["object-removal", "--output-dir", str(removal), *small]) == 0
    out = {}
    nb = dict(dataparser=NerfbustersDataParserConfig(), rays=128)
    out["nerfacto"] = _train(
        tiny_config("nerfacto", static, root / "a", 2, **nb, camera_optimizer=_off(), predict_normals=True)
    )
    out["kplanes-small"] = _train(tiny_config("kplanes-small", static, root / "b", 2, **nb))
    torch.manual_seed(0)
    prior = CubePrior(prior_preset("tiny")).save(root / "tiny_prior")
    config = tiny_config(
        "nerfbusters-small", static, root / "c", 3, **nb, prior_checkpoint=prior, num_cubes=2, camera_optimizer=_off()
    )
    config.pipeline.init_checkpoint = out["nerfacto"].parent
    out["nerfbusters-small"] = _train(config)
    out["disentangled-nerf-small"] = _train(tiny_config("disentangled-nerf-small", removal, root / "d", 2, rays=128))
    return out


def _off():
    from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig

    return CameraOptimizerConfig(mode="off")


@pytest.mark.parametrize("method", ["nerfacto", "kplanes-small", "nerfbusters-small", "disentangled-nerf-small"])
def test_fit_and_render_on_every_supported_method(runs, method, tmp_path):
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.laplace.posterior import LaplacePosterior

    laplace = tmp_path / "laplace.pt"
    argv = ["--load-config", str(runs[method]), "--output-path", str(laplace), "--resolution", "4"]
    assert main([*argv, "--num-batches", "2"]) == 0  # prior precision chosen on held-out eval image 0
    assert main([*argv, "--num-batches", "2"]) == 2  # refuses to overwrite
    _, pipeline, _, _ = eval_setup(runs[method], test_mode="test")
    posterior = LaplacePosterior.load(laplace, pipeline.model)
    assert posterior.h.shape == (5**3 * 3,) and float(posterior.h.sum()) > 0
    assert posterior.num_rays == 2 * 128 and posterior.info["heldout_train_images"] == [2]  # of 4 training views
    summary = json.loads(laplace.with_suffix(".json").read_text())  # the chosen lambda, reported per run
    assert summary["prior_precision"] == posterior.prior_precision and summary["heldout_train_images"] == [2]
    assert summary["prior_precision"] in summary["candidates"] and isinstance(summary["prior_precision_at_edge"], bool)
    assert summary["num_train_rays"] == 4 * 16 * 16 and summary["curvature"] == "random-subset"
    assert summary["map_gradient_norm"] > 0 and summary["map_newton_step_in_stds_max"] >= 0  # the MAP check
    out = tmp_path / "renders"
    r_argv = ["--load-config", str(runs[method]), "--laplace", str(laplace), "--output-dir", str(out)]
    assert main_render([*r_argv, "--indices", "1"]) == 0
    arrays = np.load(out / "test_0001.npz")
    assert arrays["depth_std"].shape == (16, 16, 1) and arrays["rgb_std"].shape == (16, 16, 3)
    assert np.isfinite(arrays["depth_std"]).all() and (arrays["depth_std"] > 0).any()
    i50, i90 = arrays["depth_interval_50"], arrays["depth_interval_90"]
    assert i50.shape == i90.shape == (16, 16, 2) and np.isfinite(i90).all()
    assert (i90[..., 0] <= i50[..., 0] + 1e-6).all() and (i50[..., 0] <= i50[..., 1]).all()
    assert (i50[..., 1] <= i90[..., 1] + 1e-6).all()  # the 50% interval lies inside the 90% one
    plain = arrays["depth_interval_90_no_laplace"]  # the ablation: the mixture without the Laplace term
    assert plain.shape == (16, 16, 2) and np.isfinite(plain).all() and (plain[..., 0] <= plain[..., 1]).all()
    br = arrays["bayes_rays_log_std"]
    assert br.shape == (16, 16, 1) and np.isfinite(br).all() and br.min() >= -3 and br.max() <= 6
    assert (out / "test_0001_depth_std.png").is_file() and (out / "test_0001_depth_interval90.png").is_file()
    from PIL import Image

    width, height = Image.open(out / "test_0001_depth_std.png").size
    assert width > height  # a 16 x 16 map with its colour bar beside it


def test_every_ray_curvature_is_additive_over_views_and_the_random_estimate_is_unbiased(runs):
    """Item 1 of issue 33 on a 4-view 16 x 16 run: with ``num_batches=None`` the curvature sums every training ray
    once (1024 rays), so the curvature leaving out views A plus the one leaving out the other views is the full one;
    the estimate from 24 random batches of 128 rays scaled to the 1024 agrees with it within its Monte-Carlo error
    (per-parameter z-scores), and its reported error is not zero. The MAP check's gradient is autograd's."""
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.laplace.curvature import accumulate_curvature
    from prob3d_plugins.laplace.perturbation_grid import grid_geometry_for

    _, pipeline, _, _ = eval_setup(runs["kplanes-small"], test_mode="test")
    geometry = grid_geometry_for(pipeline.model, 4)
    full = accumulate_curvature(pipeline, geometry, None)
    assert full.mode == "every-ray" and full.num_rays == full.num_train_rays == 4 * 16 * 16
    assert float(full.h_stderr.abs().max()) == 0 and float(full.h.sum()) > 0
    views_a = accumulate_curvature(pipeline, geometry, None, heldout_images=(0, 3))
    views_b = accumulate_curvature(pipeline, geometry, None, heldout_images=(1, 2))
    torch.testing.assert_close(views_a.h, full.h)
    scale = full.noise_var / views_a.noise_var
    torch.testing.assert_close((views_a.h_fit + views_b.h_fit) * scale, full.h, rtol=1e-9, atol=1e-12)
    assert float((views_a.h_fit - full.h).abs().max()) > 0
    # the MAP check's gradient: autograd of the colour loss sum_r ||c_r - f_r(theta)||^2 / (2 sigma_n^2) with respect
    # to real grid parameters theta (offsets = trilinear(theta) at every sample), over every training ray
    from prob3d_plugins.laplace.curvature import training_rays
    from prob3d_plugins.laplace.jacobians import SamplePerturbation

    theta = torch.zeros(geometry.num_vertices, 3, dtype=torch.float32, requires_grad=True)
    dataset = pipeline.datamanager.train_dataset
    loss = 0.0
    for i in range(len(dataset)):
        with SamplePerturbation(pipeline.model, offsets_fn=lambda p: geometry.interpolate(theta, p)):
            rgb = pipeline.model(training_rays(dataset, i, "cpu").flatten())["rgb"]
        loss = loss + ((rgb - dataset.get_image_float32(i)[..., :3].reshape(-1, 3)) ** 2).sum() / (2 * full.noise_var)
    (grad,) = torch.autograd.grad(loss, theta)
    torch.testing.assert_close(full.gradient, grad.reshape(-1).double(), rtol=1e-3, atol=1e-6 * float(grad.abs().max()))
    assert float(grad.abs().max()) > 0
    sampled = accumulate_curvature(pipeline, geometry, 24)
    assert sampled.mode == "random-subset" and sampled.num_rays == 24 * 128 and sampled.num_train_rays == 1024
    h_exact = full.h * full.noise_var / sampled.noise_var  # the same sum over the sampled noise variance
    data = (h_exact > 0.01 * float(h_exact.max())) & (sampled.h_stderr > 0)
    assert int(data.sum()) > 20
    z = (sampled.h - h_exact)[data] / sampled.h_stderr[data]
    assert float(z.abs().median()) < 1.5 and float((z.abs() > 3.5).float().mean()) < 0.1


def test_unsupported_method_gives_one_line_error_naming_the_supported_ones(tmp_path, capsys):
    config = copy.deepcopy(all_methods["tensorf"])
    path = tmp_path / "config.yml"
    path.write_text(yaml.dump(config))
    assert main(["--load-config", str(path), "--output-path", str(tmp_path / "l.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'tensorf' is not supported" in err
    assert all(m in err for m in SUPPORTED_METHODS)
    assert main(["--load-config", str(tmp_path / "missing.yml"), "--output-path", str(tmp_path / "l.pt")]) == 2
    assert "no such config file" in capsys.readouterr().err
    path.write_text("just: text\n")
    assert main(["--load-config", str(path), "--output-path", str(tmp_path / "l.pt")]) == 2
    assert "not a nerfstudio run config" in capsys.readouterr().err


def test_clean_without_a_laplace_file_fits_it_and_keeps_it_beside_the_cleaned_run(runs, tmp_path):
    from prob3d_plugins.laplace.posterior import LaplacePosterior
    from prob3d_plugins.scripts.uncertainty_cleanup import main as clean_main

    argv = ["--load-config", str(runs["kplanes-small"]), "--output-dir", str(tmp_path / "out"), "--threshold", "0.5"]
    assert clean_main(argv) == 0
    config = next((tmp_path / "out").rglob("config.yml"))
    from nerfstudio.utils.eval_utils import eval_setup

    _, cleaned, _, _ = eval_setup(config, test_mode="test")
    posterior = LaplacePosterior.load(config.parent / "laplace.pt", cleaned.model.base)
    assert posterior.num_rays == 50 * 128 and posterior.info["heldout_train_images"] == [2]
    torch.testing.assert_close(cleaned.model.relative_std.float(), posterior.relative_std().float())
