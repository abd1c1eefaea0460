"""Item 7 of issue 33: the Laplace uncertainty on nerfacto-big, nerfacto-huge and mip-NeRF (tiny 2-step runs of a
16 x 16 toy scene; the nerfacto presets with small hash tables), and instant-ngp refused with its reason."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from nerfstudio.configs.method_configs import all_methods

from prob3d_plugins.scripts.uncertainty import main, main_render

SMALL_HASH = dict(log2_hashmap_size=12, max_res=128, implementation="torch")
"""A tiny model of the nerfacto-big / -huge presets: their networks, samplers and losses with a small hash table."""


def _train(config) -> Path:
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    config.save_config()
    return config.get_base_dir() / "config.yml"


@pytest.fixture(scope="module")
def runs(tmp_path_factory, one_torch_thread, tiny_config) -> dict[str, Path]:
    from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig

    from prob3d_plugins.protocol.dataparser import NerfbustersDataParserConfig
    from prob3d_plugins.scripts.make_scene import main as make_scene

    root = tmp_path_factory.mktemp("laplace_methods")
    static = root / "static"
    small = ["--resolution", "16", "--num-train", "4", "--num-eval", "2", "--no-progress"]
    assert make_scene(["static", "--output-dir", str(static), *small]) == 0
    nb = dict(dataparser=NerfbustersDataParserConfig(), rays=128)
    out = {}
    for method in ("nerfacto-big", "nerfacto-huge"):
        off = CameraOptimizerConfig(mode="off")
        out[method] = _train(tiny_config(method, static, root / method, 2, **nb, camera_optimizer=off, **SMALL_HASH))
    out["mipnerf"] = _train(
        tiny_config("mipnerf", static, root / "mipnerf", 2, **nb, num_coarse_samples=16, num_importance_samples=16)
    )
    return out


@pytest.mark.parametrize("method", ["nerfacto-big", "nerfacto-huge", "mipnerf"])
def test_fit_and_render_on_the_bigger_nerfacto_presets_and_mipnerf(runs, method, tmp_path):
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.laplace.posterior import LaplacePosterior

    laplace = tmp_path / "laplace.pt"
    argv = ["--load-config", str(runs[method]), "--output-path", str(laplace), "--resolution", "4"]
    assert main([*argv, "--num-batches", "2"]) == 0
    _, pipeline, _, _ = eval_setup(runs[method], test_mode="test")
    posterior = LaplacePosterior.load(laplace, pipeline.model)
    assert posterior.h.shape == (5**3 * 3,) and float(posterior.h.sum()) > 0 and np.isfinite(posterior.prior_precision)
    out = tmp_path / "renders"
    r_argv = ["--load-config", str(runs[method]), "--laplace", str(laplace), "--output-dir", str(out)]
    assert main_render([*r_argv, "--indices", "1", "--no-progress"]) == 0
    arrays = np.load(out / "test_0001.npz")
    assert arrays["depth_std"].shape == (16, 16, 1) and arrays["rgb_std"].shape == (16, 16, 3)
    assert np.isfinite(arrays["depth_std"]).all() and (arrays["depth_std"] > 0).any()
    assert np.isfinite(arrays["rgb_std"]).all() and (arrays["rgb_std"] > 0).any()


def test_mipnerf_gaussian_means_move_with_the_offsets_like_shifted_rays(runs):
    """mip-NeRF reads its samples as Gaussians, which nerfstudio refuses to offset; inside the perturbation a constant
    offset d on every sample must render exactly what the same rays with their origins moved by d render (both
    passes use the one field, the covariances do not depend on the origin; checked on a field with random weights,
    as a 2-step run is nearly uniform). The Jacobian of the trained run is not zero."""
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.laplace.jacobians import SamplePerturbation, ray_jacobians
    from prob3d_plugins.laplace.perturbation_grid import grid_geometry_for

    _, pipeline, _, _ = eval_setup(runs["mipnerf"], test_mode="test")
    model = pipeline.model
    model.eval()
    rays = pipeline.datamanager.eval_dataset.cameras[0:1].generate_rays(camera_indices=0, keep_shape=True).flatten()
    jac = ray_jacobians(model, rays[100:140], grid_geometry_for(model, 4))
    assert float(jac.values[:, :3].abs().sum()) > 0 and float(jac.values[:, 3].abs().sum()) > 0
    torch.manual_seed(0)
    with torch.no_grad():  # a 2-step mip-NeRF is nearly uniform: random weights give a field that varies in space
        for parameter in model.field.parameters():
            parameter.normal_(0.0, 0.5)
    rays = rays[100:140]
    delta = torch.tensor([0.03, -0.02, 0.05])
    with torch.no_grad(), SamplePerturbation(model, offsets_fn=lambda p: delta.expand_as(p).clone()):
        moved = model(rays)["rgb_fine"]
    shifted = copy.deepcopy(rays)
    shifted.origins = shifted.origins + delta
    with torch.no_grad():
        reference = model(shifted)["rgb_fine"]
        unmoved = model(rays)["rgb_fine"]
    torch.testing.assert_close(moved, reference, rtol=1e-4, atol=1e-5)
    assert float((reference - unmoved).abs().max()) > 1e-2  # the shift does change the render


def test_instant_ngp_is_refused_with_the_reason_in_one_line(tmp_path, capsys):
    config = copy.deepcopy(all_methods["instant-ngp"])
    path = tmp_path / "config.yml"
    path.write_text(yaml.dump(config))
    assert main(["--load-config", str(path), "--output-path", str(tmp_path / "l.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'instant-ngp' is not supported: " in err and "[rays, samples]" in err
