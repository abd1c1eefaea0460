"""Item 6 of issue 33: on a disentangled run the full and the background volume get posteriors of their own, and the
clean-up keeps the background hidden behind the object (a toy object-removal run)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch


@pytest.fixture(scope="module")
def removal_run(tmp_path_factory, one_torch_thread, tiny_config):
    """A disentangled-nerf-small run of 150 steps on a 24 px object-removal scene (8 training views), loaded."""
    from prob3d_plugins.laplace.methods import load_pipeline
    from prob3d_plugins.scripts.make_scene import main as make_scene

    root = tmp_path_factory.mktemp("laplace_dn")
    scene = root / "scene"
    argv = ["object-removal", "--output-dir", str(scene), "--resolution", "24", "--num-train", "8"]
    assert make_scene([*argv, "--num-eval", "2", "--no-progress"]) == 0
    config = tiny_config("disentangled-nerf-small", scene, root, 150, rays=256)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    config.save_config()
    path: Path = config.get_base_dir() / "config.yml"
    return load_pipeline(path)  # (config, pipeline, checkpoint)


def _renders(model, dataset) -> list[dict]:
    """Every evaluation camera's outputs (CPU) and the object's mask."""
    out = []
    for i in range(len(dataset)):
        with torch.no_grad():
            render = model.get_outputs_for_camera(dataset.cameras[i : i + 1])
        bundle = dataset.cameras[i : i + 1].generate_rays(camera_indices=0, keep_shape=True)
        inside = dataset.get_data(i)["fg_mask"][..., 0] > 0.5
        render = {k: v.cpu() for k, v in render.items() if isinstance(v, torch.Tensor)}
        truth = dataset.get_data(i)["background_image"][..., :3]
        out.append(
            {**render, "inside": inside, "origins": bundle.origins, "directions": bundle.directions, "truth": truth}
        )
    return out


def test_each_volume_has_its_own_posterior_and_the_clean_up_keeps_the_hidden_background(removal_run, tmp_path):
    """The background volume's own posterior (eq 6.1's rays, outside the object's mask) leaves the background hidden
    behind the object unconstrained: no ray of its likelihood sees it, so its std is high there, the more so than the
    full volume's. With a threshold that the background's own std reaches on half of those points, the clean-up keeps
    the background volume's density exactly on the hidden background (the region :func:`hidden_behind_object`
    marks, along the *training* rays, holds the points seen through the mask of the *evaluation* views), where
    masking the background volume with its own std alone empties a third or more of it; the removal render behind
    the object is not made worse against the exact background."""
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.laplace.cleanup import hidden_behind_object, write_cleaned_run
    from prob3d_plugins.laplace.posterior import LaplacePosterior, fit_laplace

    run_config, pipeline, checkpoint = removal_run
    model = pipeline.model
    posterior = fit_laplace(pipeline, resolution=16, num_batches=16, prior_precision=10.0)
    (background,) = posterior.backgrounds
    assert background.h.shape == posterior.h.shape and float(background.h.sum()) > 0
    assert float((background.h - posterior.h).abs().max()) > 0 and background.noise_var != posterior.noise_var
    laplace = tmp_path / "laplace.pt"
    posterior.save(laplace)
    torch.testing.assert_close(LaplacePosterior.load(laplace, model).volume(1).h, background.h)

    dataset = pipeline.datamanager.eval_dataset
    from prob3d_plugins.laplace.render import render_uncertainty

    full_map = render_uncertainty(model, dataset.cameras[0:1], posterior)["depth_std"]
    bg_map = render_uncertainty(model, dataset.cameras[0:1], posterior, volume=1)["depth_std"]
    assert torch.isfinite(bg_map).all() and float((bg_map - full_map).abs().max()) > 0
    before = _renders(model, dataset)
    hidden = torch.cat([(r["origins"] + r["directions"] * r["depth_background"])[r["inside"]] for r in before])
    assert len(hidden) > 20
    full_std = posterior.spatial_std(hidden, relative=True)
    bg_std = background.spatial_std(hidden, relative=True)
    assert float(bg_std.median()) > float(full_std.median())
    threshold = float(bg_std.median())
    region = hidden_behind_object(pipeline, posterior.geometry, 1)
    in_region = posterior.geometry.interpolate(region, hidden) > 0
    assert float(in_region.float().mean()) > 0.9 and 0 < float(region.mean()) < 0.5

    cleaned_config = write_cleaned_run(run_config, checkpoint, posterior, threshold, tmp_path / "out", "cleaned",
                                       hidden_background=region[None])  # fmt: skip
    _, cleaned, _, _ = eval_setup(cleaned_config, test_mode="test")
    cm = cleaned.model
    with torch.no_grad():
        density = model.bg_field.density_fn(hidden)[..., 0]
        with cm.mask():
            cleaned_density = cm.base.bg_field.density_fn(hidden)[..., 0]
    torch.testing.assert_close(cleaned_density[in_region], density[in_region])
    cm.config.keep_hidden_background = False  # the background volume masked with its own std only
    with torch.no_grad(), cm.mask():
        own_only = cm.base.bg_field.density_fn(hidden)[..., 0]
    emptied = (own_only == 0) & (density > 0)
    assert float(emptied.float().mean()) > 0.3  # what the exemption keeps
    cm.config.keep_hidden_background = True
    after = _renders(cm, dataset)

    def error(renders) -> float:  # mean abs error of the removal render behind the object, against the exact one
        return float(
            torch.cat([(r["rgb_background"] - r["truth"])[r["inside"]].abs().flatten() for r in renders]).mean()
        )

    assert error(after) < error(before) + 0.02  # the clean-up does not spoil the removal
