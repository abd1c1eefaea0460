"""Volumetric disentanglement: masks, the masked loss, volume mixing, transforms, the manipulations, evaluation."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from nerfstudio.cameras.rays import Frustums, RaySamples
from PIL import Image

from prob3d_plugins.disentangle.dataparser import MaskedSceneDataParserConfig, MaskError
from prob3d_plugins.disentangle.losses import masked_rgb_loss
from prob3d_plugins.disentangle.volume_mixing import (
    Similarity,
    Volume,
    foreground_volume,
    recombine,
    render_foreground,
    transform_ray_samples,
)


def _scene(root: Path, resolution: int = 24, num_train: int = 6, num_eval: int = 2) -> Path:
    from prob3d_plugins.scripts.make_scene import main as make_scene

    scene = root / "scene"
    argv = [
        "object-removal",
        "--output-dir",
        str(scene),
        "--resolution",
        str(resolution),
        "--num-train",
        str(num_train),
    ]
    assert make_scene([*argv, "--num-eval", str(num_eval), "--no-progress"]) == 0
    return scene


@pytest.fixture(scope="module")
def trained(tmp_path_factory, one_torch_thread, tiny_config):
    """A disentangled-nerf-small run of 40 steps on a 24 px object-removal scene (through nerfstudio's Trainer)."""
    root = tmp_path_factory.mktemp("dn")
    scene = _scene(root)
    config = tiny_config("disentangled-nerf-small", scene, root, 40)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    first = trainer.pipeline.get_train_loss_dict(0)[1]
    trainer.train()
    config.save_config()
    model = trainer.pipeline.model
    model.eval()
    cams = trainer.pipeline.datamanager.train_dataset.cameras
    return {
        "scene": scene,
        "root": root,
        "trainer": trainer,
        "model": model,
        "cams": cams,
        "first": first,
        "config": config.get_base_dir() / "config.yml",
    }


def _rays(model, cams, n: int = 256, seed: int = 0):
    from prob3d_plugins.disentangle.tasks import random_rays

    return model.collider(random_rays(cams, n, torch.Generator().manual_seed(seed), model.device))


# ---- masks ----------------------------------------------------------------------------------------------------------


def _edit_frames(scene: Path, fn) -> None:
    meta = json.loads((scene / "transforms.json").read_text())
    fn(meta["frames"])
    (scene / "transforms.json").write_text(json.dumps(meta))


def _parse(scene: Path, **opts):
    return MaskedSceneDataParserConfig(data=scene, **opts).setup().get_dataparser_outputs("train")


def test_masks_parse_and_scale_with_the_images(tmp_path):
    from prob3d_plugins.disentangle.foreground_masks import ForegroundMaskDataset

    scene = _scene(tmp_path)
    outputs = _parse(scene)
    masks = outputs.metadata["foreground_mask_filenames"]
    assert len(masks) == len(outputs.image_filenames) == 6
    assert all(m.stem == i.stem for m, i in zip(masks, outputs.image_filenames, strict=True))
    full = ForegroundMaskDataset(outputs)[0]["fg_mask"]
    assert full.shape == (24, 24, 1) and 0 < float(full.mean()) < 1
    half = ForegroundMaskDataset(outputs, scale_factor=0.5)[0]
    assert half["fg_mask"].shape[:2] == half["image"].shape[:2] == (12, 12)
    # a mask stored at twice the image size is scaled down to it
    big = np.array(Image.open(masks[0]).resize((48, 48), Image.NEAREST))
    Image.fromarray(big).save(masks[0])
    assert ForegroundMaskDataset(outputs)[0]["fg_mask"].shape == (24, 24, 1)


def test_bad_masks_name_the_frame(tmp_path):
    scene = _scene(tmp_path)
    name = "frame_train_00002.png"
    mask = scene / "masks" / name

    Image.fromarray(np.zeros((24, 30), np.uint8)).save(mask)  # other aspect ratio
    with pytest.raises(MaskError, match=f"frame {name}.*aspect"):
        _parse(scene)
    Image.fromarray(np.full((24, 24), 255, np.uint8)).save(mask)  # all object
    with pytest.raises(MaskError, match=f"frame {name}.*every pixel"):
        _parse(scene)
    Image.fromarray(np.zeros((24, 24), np.uint8)).save(mask)  # no object
    with pytest.raises(MaskError, match=f"frame {name}.*no object pixel"):
        _parse(scene)
    assert len(_parse(scene, allow_empty_masks=True).image_filenames) == 6
    _edit_frames(scene, lambda frames: frames[2].pop("foreground_mask_path"))
    with pytest.raises(MaskError, match=f"frame {name}: no foreground mask .*1 of 6"):
        _parse(scene)
    _edit_frames(scene, lambda frames: [f.pop("foreground_mask_path", None) for f in frames])
    with pytest.raises(MaskError, match="missing for any frames"):
        _parse(scene)
    (scene / "empty_masks").mkdir()
    with pytest.raises(MaskError, match="frame frame_train_00000.png: no mask frame_train_00000"):
        _parse(scene, mask_dir=Path("empty_masks"))


# ---- losses and volume mixing ---------------------------------------------------------------------------------------


def test_masked_loss_has_no_gradient_from_masked_pixels():
    pred = torch.rand(10, 3, requires_grad=True)
    target = torch.rand(10, 3)
    mask = torch.zeros(10, 1)
    mask[:4] = 1.0
    loss = masked_rgb_loss(pred, target, mask)
    loss.backward()
    loss = loss.detach()
    assert torch.all(pred.grad[:4] == 0)
    assert torch.all(pred.grad[4:].abs().sum(dim=-1) > 0)
    assert float(loss) == pytest.approx(float(((pred[4:] - target[4:]) ** 2).mean()), rel=1e-5)
    changed = target.clone()
    changed[:4] = 0.5
    assert float(masked_rgb_loss(pred, changed, mask)) == pytest.approx(float(loss))


def _samples(n_rays: int = 4, n: int = 256, near: float = 0.0, far: float = 4.0) -> RaySamples:
    origins = torch.tensor([[0.0, 0.0, -2.0]]).repeat(n_rays, 1)
    directions = torch.tensor([[0.0, 0.0, 1.0]]).repeat(n_rays, 1)
    bins = torch.linspace(near, far, n + 1)
    starts = bins[:-1].expand(n_rays, n)[..., None]
    ends = bins[1:].expand(n_rays, n)[..., None]
    fr = Frustums(
        origins=origins[:, None].expand(n_rays, n, 3),
        directions=directions[:, None].expand(n_rays, n, 3),
        starts=starts,
        ends=ends,
        pixel_area=torch.ones(n_rays, n, 1),
    )
    return RaySamples(frustums=fr, deltas=ends - starts)


def _sphere_and_wall(samples: RaySamples, with_sphere: bool = True) -> Volume:
    """Analytic volume: a dense sphere (r 0.2 at the origin, red) in front of a wall at z in [1, 1.1] (grey)."""
    p = samples.frustums.get_positions()
    sphere = (p.norm(dim=-1, keepdim=True) < 0.2).float() * (50.0 if with_sphere else 0.0)
    wall = ((p[..., 2:] > 1.0) & (p[..., 2:] < 1.1)).float() * 50.0
    density = sphere + wall
    colours = torch.where(sphere > 0, torch.tensor([1.0, 0.1, 0.1]), torch.tensor([0.5, 0.5, 0.5]))
    return Volume(samples.get_weights(density), colours)


def test_recombination_of_unedited_volumes_is_the_full_render():
    samples = _samples()
    full, bg = _sphere_and_wall(samples), _sphere_and_wall(samples, with_sphere=False)
    bg = Volume(bg.weights, torch.full_like(bg.colours, 0.2))  # the background volume sees a darker wall
    fg = foreground_volume(full, bg)
    assert float(fg.weights.min()) < -0.5  # the wall hidden behind the sphere: negative foreground weights
    torch.testing.assert_close(recombine(bg, fg.weights, fg.light, "signed"), full.light.sum(dim=-2))
    # the literal c_fg = c_full - c_bg would not give it back
    literal = (bg.light + fg.weights * (full.colours - bg.colours)).sum(dim=-2)
    assert float((literal - full.light.sum(dim=-2)).abs().max()) > 0.1


def test_foreground_plus_background_matches_full_where_weights_are_non_negative():
    torch.manual_seed(0)
    samples = _samples(n_rays=64, n=32)
    sigma_bg = torch.rand(64, 32, 1) * 2
    sigma_bg[:, 16:] = 0.0
    extra = torch.zeros(64, 32, 1)
    extra[:32, 16:] = torch.rand(32, 16, 1) * 2  # rays 0..31: an object behind all background mass
    extra[32:, :8] = torch.rand(32, 8, 1) * 2  # rays 32..63: an object in front of background mass
    full = Volume(samples.get_weights(sigma_bg + extra), torch.rand(64, 32, 3))
    bg = Volume(samples.get_weights(sigma_bg), torch.rand(64, 32, 3))
    fg = foreground_volume(full, bg)
    combined = bg.light.sum(dim=-2) + torch.where(fg.weights >= 0, fg.light, 0 * fg.light).sum(dim=-2)
    non_negative = (fg.weights >= 0).all(dim=-2).squeeze(-1)
    assert torch.equal(non_negative, torch.arange(64) < 32)
    torch.testing.assert_close(combined[:32], full.light.sum(dim=-2)[:32])
    assert float((combined[32:] - full.light.sum(dim=-2)[32:]).abs().max()) > 1e-3
    shown = render_foreground(fg)
    assert float(shown["accumulation"].min()) >= 0.0 and float(shown["rgb"].min()) >= 0.0


def test_identity_transform_is_a_no_op_and_translation_moves_the_depth():
    samples = _samples()
    ident = transform_ray_samples(samples, Similarity.from_params())
    torch.testing.assert_close(ident.frustums.get_positions(), samples.frustums.get_positions())
    shift = 0.3
    moved = transform_ray_samples(samples, Similarity.from_params(translation=(0.0, 0.0, shift)))
    torch.testing.assert_close(
        moved.frustums.get_positions() + torch.tensor([0.0, 0.0, shift]), samples.frustums.get_positions()
    )

    def fg_depth(s: RaySamples) -> torch.Tensor:
        fg = foreground_volume(_sphere_and_wall(s), _sphere_and_wall(s, with_sphere=False))
        w = render_foreground(fg)["weights"]
        mid = (samples.frustums.starts + samples.frustums.ends) / 2  # depth along the *rendered* ray
        return (w * mid).sum(dim=-2) / w.sum(dim=-2)

    before, after = fg_depth(samples), fg_depth(moved)
    assert float(before[0]) == pytest.approx(1.8, abs=0.04)
    torch.testing.assert_close(after - before, torch.full_like(before, shift), atol=0.02, rtol=0)
    # a scaled object keeps its optical thickness: density is integrated over the shrunk intervals
    scaled = transform_ray_samples(samples, Similarity.from_params(scale=2.0))
    assert float(fg_depth(scaled)[0]) == pytest.approx(2.0 - 0.4, abs=0.06)


def test_transform_outside_the_scene_box_warns(trained):
    from prob3d_plugins.disentangle.tasks import warn_if_outside

    model = trained["model"]
    bounds = torch.tensor([[-0.2, -0.2, -0.2], [0.2, 0.2, 0.2]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not warn_if_outside(model, Similarity.from_params(translation=(0.1, 0, 0)), bounds)
    with pytest.warns(UserWarning, match="outside the scene box"):
        assert warn_if_outside(model, Similarity.from_params(translation=(5.0, 0, 0)), bounds)


# ---- the method and the manipulations -------------------------------------------------------------------------------


def test_training_lowers_both_losses_and_names_outputs(trained):
    trainer = trained["trainer"]
    last = trainer.pipeline.get_train_loss_dict(40)[1]
    for key in ("rgb", "rgb_background"):
        assert float(last[key]) < float(trained["first"][key])
    model = trained["model"]
    outputs = model.get_outputs_for_camera(trained["cams"][0:1])
    for kind in ("rgb", "depth", "accumulation"):
        for vol in ("full", "background", "foreground"):
            assert f"{kind}_{vol}" in outputs and outputs[f"{kind}_{vol}"].shape[:2] == (24, 24)


def test_model_recombination_and_identity_transform_reproduce_the_full_render(trained):
    from prob3d_plugins.disentangle.tasks import recombination_renderer, transform_renderer

    model, cams = trained["model"], trained["cams"]
    rays = _rays(model, cams)
    with torch.no_grad():
        full = model.get_outputs(rays)["rgb_full"]
        recombined = recombination_renderer(model)(rays)["rgb"]
        ident = transform_renderer(model, Similarity.from_params(rotation_deg=(0, 0, 0)))(rays)["rgb"]
        moved = transform_renderer(model, Similarity.from_params(translation=(0.3, 0, 0)))(rays)["rgb"]
    torch.testing.assert_close(recombined, full, atol=1e-5, rtol=0)
    torch.testing.assert_close(ident, full, atol=1e-5, rtol=0)
    assert float((moved - full).abs().max()) > 1e-3


def _independent_recolour(model, rays, colours, background_colour):
    """Eq 6.3 with the foreground's weights as trained and its object samples recoloured, written out from the
    thesis and the module docstring of volume_mixing (not with our functions): on the shared samples,
    ``sum w_bg c_bg + sum_{w_fg >= 0} w_fg cbar + sum_{w_fg < 0} (w_full c_full - w_bg c_bg)``, then the background
    colour behind ``1 - clamp(sum w_full)``. Also returns the background render and the foreground's opacity."""
    from nerfstudio.field_components.field_heads import FieldHeadNames as H

    samples = model.sample(rays)[0]
    full, bg = model.field(samples), model.bg_field(samples)
    w_full, w_bg = samples.get_weights(full[H.DENSITY]), samples.get_weights(bg[H.DENSITY])
    c_full, c_bg = full[H.RGB], bg[H.RGB]
    w_fg = w_full - w_bg
    cbar = colours(samples.frustums.get_positions(), samples.frustums.directions)
    light = (w_bg * c_bg).sum(-2) + torch.where(w_fg >= 0, w_fg * cbar, w_full * c_full - w_bg * c_bg).sum(-2)
    composite = light + background_colour * (1 - w_full.clamp_min(0).sum(-2).clamp(0, 1))
    background = (w_bg * c_bg).sum(-2) + background_colour * (1 - w_bg.clamp_min(0).sum(-2).clamp(0, 1))
    return composite, background, w_fg.clamp_min(0).sum(-2).clamp(0, 1)


def test_camouflage_renders_eq_6_3_recoloured_and_keeps_the_foreground_depth(trained):
    from prob3d_plugins.disentangle.tasks import camouflage, removal_renderer, transform_renderer

    model, cams = trained["model"], trained["cams"]
    white = torch.ones(3)
    assert model.config.eval_background_color == "white"
    params = [p.detach().clone() for p in model.parameters()]
    rays = _rays(model, cams, seed=3)
    with torch.no_grad():
        shown = transform_renderer(model, Similarity.from_params())(rays)
        removed = removal_renderer(model)(rays)["rgb"]
    result = camouflage(model, cams, steps=25, num_rays=256, progress=False)
    assert np.mean(result.losses[-5:]) < np.mean(result.losses[:5])
    with torch.no_grad():
        after = result.renderer(rays)
        expected, background, opacity = _independent_recolour(model, rays, result.field, white)
    # the render is eq 6.3 recoloured, computed independently (a wrong composite would differ)
    torch.testing.assert_close(after["rgb"], expected.clamp(0, 1), atol=1e-5, rtol=0)
    torch.testing.assert_close(removed, background.clamp(0, 1), atol=1e-5, rtol=0)
    torch.testing.assert_close(after["depth_foreground"], shown["depth_foreground"])
    assert all(torch.equal(a, b.detach()) for a, b in zip(params, model.parameters(), strict=True))
    # on the short run's most opaque foreground rays, the camouflaged render moved towards the background render
    on_object = opacity[..., 0].topk(16).indices
    assert float(opacity[on_object].min()) > 0.0
    err_after = float((after["rgb"] - removed).abs()[on_object].mean())
    err_before = float((shown["rgb"] - removed).abs()[on_object].mean())
    assert err_after < err_before


def test_non_negative_residual_only_adds_light(trained):
    from prob3d_plugins.disentangle.edit_fields import ResidualField
    from prob3d_plugins.disentangle.tasks import non_negative

    model, cams = trained["model"], trained["cams"]
    result = non_negative(model, cams, steps=20, num_rays=256, progress=False)
    assert np.mean(result.losses[-5:]) < np.mean(result.losses[:5])
    with torch.no_grad():
        out = result.renderer(_rays(model, cams, seed=5))
    assert float(out["rgb_residual_raw"].min()) >= 0.0
    field = ResidualField(model.scene_box.aabb)
    density, colour = field(torch.randn(1000, 3) * 5)  # far outside the box too
    assert float(density.min()) >= 0 and float(colour.min()) >= 0 and float(colour.max()) <= 1


def test_semantic_objective_is_eqs_6_6_to_6_8_computed_independently(trained):
    """The three terms of eqs 6.6-6.8 on one rendered view, against the terms written out from the thesis with the
    independent composite of :func:`_independent_recolour` and the encoder called directly."""
    import torch.nn.functional as F

    from prob3d_plugins.disentangle.clip_model import tiny_clip
    from prob3d_plugins.disentangle.edit_fields import ColourField
    from prob3d_plugins.disentangle.tasks import _rescaled, sample_volumes, semantic, semantic_objective

    model, cams = trained["model"], trained["cams"]
    encoder = tiny_clip()
    text = encoder.encode_text(["a red apple"])
    torch.manual_seed(0)
    colours = ColourField(model.scene_box.aabb)
    small = _rescaled(cams, 16)
    bundle = small.generate_rays(camera_indices=0, keep_shape=True).to(model.device)
    h, w = bundle.shape
    rays = model.collider(bundle.flatten())
    white = torch.ones(3)
    with torch.no_grad():
        terms = semantic_objective(colours, sample_volumes(model, rays), (h, w), encoder.encode_image, text, white)
        comp, bg, m = _independent_recolour(model, rays, colours, white)

    def img(x):
        return x.reshape(h, w, -1).permute(2, 0, 1)[None]

    comp, bg, m = img(comp), img(bg), img(m)
    with torch.no_grad():
        blended = encoder.encode_image(comp * m + bg * (1 - m))
        expected = {
            "text": 1 - F.cosine_similarity(blended, text, dim=-1).mean(),
            "context": 1 - F.cosine_similarity(blended, encoder.encode_image(bg * (1 - m)), dim=-1).mean(),
            "keep": ((comp * (1 - m) - bg * (1 - m)) ** 2).mean(),
        }
    assert float(m.max()) > 0.0 and float(m.min()) < 1.0  # the view holds object and background
    assert float((comp - bg).abs().max()) > 1e-3  # the terms see a composite that is not the background
    for key, value in expected.items():
        torch.testing.assert_close(terms[key], value, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(terms["total"], sum(expected.values()), atol=1e-5, rtol=1e-4)
    result = semantic(model, cams, encoder, "a red apple", steps=2, resolution=16, progress=False)
    assert len(result.losses) == 2 and all(np.isfinite(result.losses))


def test_clip_weights_missing_says_how_to_provide_them(monkeypatch, tmp_path):
    from prob3d_plugins.disentangle.clip_model import ClipWeightsMissing, load_clip

    monkeypatch.delenv("PROB3D_CLIP_WEIGHTS", raising=False)
    with pytest.raises(ClipWeightsMissing, match="PROB3D_CLIP_WEIGHTS"):
        load_clip("ViT-B-32")
    monkeypatch.setenv("PROB3D_CLIP_WEIGHTS", str(tmp_path / "nope.bin"))
    with pytest.raises(ClipWeightsMissing, match="nope.bin do not exist"):
        load_clip("ViT-B-32")


def test_manipulate_cli_renders_every_task(trained, tmp_path, capsys, monkeypatch):
    from prob3d_plugins.scripts.manipulate import main

    config = trained["config"]
    tasks = {
        "remove": [],
        "transform": ["--translation", "0.1", "0", "0", "--composite", "occlusion"],
        "camouflage": ["--steps", "2", "--rays", "64"],
        "non-negative": ["--steps", "2", "--rays", "64"],
        "semantic": ["--prompt", "a red apple", "--clip-model", "tiny-random", "--steps", "1", "--resolution", "16"],
    }
    for task, extra in tasks.items():
        out = tmp_path / task
        argv = [
            task,
            "--load-config",
            str(config),
            *extra,
            "--max-frames",
            "2",
            "--output-dir",
            str(out),
            "--no-progress",
        ]
        assert main(argv) == 0, task
        assert sorted(p.name for p in (out / "rgb").iterdir()) == ["00000.png", "00001.png"]
        assert np.load(out / "depth" / "00000.npy").shape == (24, 24)
        report = json.loads((out / "manipulation.json").read_text())
        assert report["frames"] == 2 and report["seconds_per_frame"] > 0
    # scores against the exact ground truth of the scene: removal and the scene's own edit
    for task, extra in {
        "remove": [],
        "transform": ["--scene-edit"],
        "camouflage": ["--steps", "2", "--rays", "64"],
    }.items():
        out = tmp_path / f"{task}_eval"
        argv = [task, "--load-config", str(config), *extra, "--evaluate", "--max-frames", "2"]
        argv += ["--output-dir", str(out), "--no-progress"]
        assert main(argv) == 0, task
        ev = json.loads((out / "manipulation.json").read_text())["evaluation"]
        assert ev["against"] == ("edited" if task == "transform" else "background")
        assert len(ev["per_frame"]) == 2 and -1.0 <= ev["ssim"] <= 1.0
        # every frame's score against an independent one: the written PNG, the scene's exact render and its masks
        md = trained["trainer"].pipeline.datamanager.eval_dataset._dataparser_outputs.metadata
        for i, frame in enumerate(ev["per_frame"]):
            render = np.asarray(Image.open(out / "rgb" / f"{i:05d}.png").convert("RGB")) / 255.0
            region = np.asarray(Image.open(md["foreground_mask_filenames"][i])) > 127
            truth_key = "background_filenames"
            if task == "transform":
                region |= np.asarray(Image.open(md["edited_mask_filenames"][i])) > 127
                truth_key = "edited_filenames"
            truth = np.asarray(Image.open(md[truth_key][i]).convert("RGB")) / 255.0
            mse = ((render[region] - truth[region]) ** 2).mean(axis=0)
            assert frame["region_pixels"] == int(region.sum()) > 0
            assert frame["psnr"] == pytest.approx(float(np.mean(-10 * np.log10(mse))), abs=0.05), (task, i)
    report = json.loads((tmp_path / "transform_eval" / "manipulation.json").read_text())
    assert report["composite"] == "occlusion" and report["edit_sampling"]
    assert (
        main(
            [
                "transform",
                "--load-config",
                str(config),
                "--evaluate",
                "--output-dir",
                str(tmp_path / "t2"),
                "--no-progress",
            ]
        )
        == 2
    )
    assert "--scene-edit" in capsys.readouterr().err
    assert (
        main(["remove", "--load-config", str(config), "--output-dir", str(tmp_path / "remove"), "--no-progress"]) == 2
    )
    assert "--overwrite" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:  # tyro: an unknown subcommand is a usage error
        main(["explode", "--load-config", str(config)])
    assert exit_info.value.code == 2
    monkeypatch.delenv("PROB3D_CLIP_WEIGHTS", raising=False)
    assert main(["semantic", "--load-config", str(config), "--prompt", "x", "--output-dir", str(tmp_path / "s2")]) == 2
    assert "PROB3D_CLIP_WEIGHTS" in capsys.readouterr().err


# ---- evaluation -----------------------------------------------------------------------------------------------------


def test_inpainting_and_reprojection_consistency(tmp_path):
    from prob3d_plugins.disentangle.removal_metrics import inpaint_frames, region_metrics, sequence_reprojection_error

    scene = _scene(tmp_path, resolution=32, num_train=5, num_eval=1)
    meta = json.loads((scene / "transforms.json").read_text())
    frames = [f for f in meta["frames"] if f["split"] == "train"]

    def rgb(p):
        return np.asarray(Image.open(scene / p).convert("RGB")).astype(np.float32) / 255

    bgs = [rgb(f["background_file_path"]) for f in frames]
    masks = [np.asarray(Image.open(scene / f["foreground_mask_path"])) > 127 for f in frames]
    depths = [np.load(scene / f["background_depth_file_path"]) for f in frames]
    c2ws = [np.asarray(f["transform_matrix"]) for f in frames]
    intr = [(meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"])] * len(frames)
    images = [rgb(f["file_path"]) for f in frames]
    painted = inpaint_frames(images, masks, "telea", dilate=0)
    outside = ~masks[0]
    assert np.abs(painted[0][outside] - images[0][outside]).max() <= 1 / 255 + 1e-6
    assert np.abs(painted[0][masks[0]] - images[0][masks[0]]).mean() > 0.01
    assert region_metrics(bgs[0], bgs[0], masks[0])["psnr"] > 90
    truth = sequence_reprojection_error(bgs, masks, depths, c2ws, intr)
    rng = np.random.default_rng(0)
    noisy = [np.clip(b + rng.normal(0, 0.1, b.shape), 0, 1).astype(np.float32) for b in bgs]
    assert truth < 0.1 and sequence_reprojection_error(noisy, masks, depths, c2ws, intr) > truth + 0.03


def test_disentangled_nerf_with_the_nerfacto_field_trains_on_cpu(trained, tmp_path, tiny_config):
    config = tiny_config(
        "disentangled-nerf",
        trained["scene"],
        tmp_path,
        3,
        hash_log2_size=14,
        hash_max_res=256,
        num_proposal_samples=(32, 16),
        num_samples=16,
    )
    assert config.pipeline.model.field_type == "nerfacto"
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    losses = trainer.pipeline.get_train_loss_dict(3)[1]
    assert {"rgb", "rgb_background", "interlevel", "interlevel_background"} <= set(losses)
    assert type(trainer.pipeline.model.bg_field).__name__ == "NerfactoField"


def test_ns_eval_scores_the_removal_against_the_exact_background(trained):
    """``psnr_removal`` against an independent computation: the background volume's render of every evaluation
    camera, inside the object's mask, against the exact background render (per-channel PSNR, averaged). Scoring
    the full render instead (the object still there) would give another number."""
    pipeline = trained["trainer"].pipeline
    metrics = pipeline.get_average_eval_image_metrics()
    pipeline.eval()  # nerfstudio's evaluation leaves the pipeline in training mode (random background colours)
    assert {"psnr", "psnr_removal", "ssim_removal"} <= set(metrics)
    ours, with_object = [], []
    with torch.no_grad():
        for camera, batch in pipeline.datamanager.fixed_indices_eval_dataloader:
            out = pipeline.model.get_outputs_for_camera(camera)
            inside = batch["fg_mask"][..., 0].cpu().numpy() > 0.5
            truth = batch["background_image"].cpu().numpy()
            for key, acc in (("rgb_background", ours), ("rgb_full", with_object)):
                mse = ((out[key].cpu().numpy()[inside] - truth[inside]) ** 2).mean(axis=0)
                acc.append(float(np.mean(-10 * np.log10(mse))))
    assert metrics["psnr_removal"] == pytest.approx(float(np.mean(ours)), abs=1e-3)
    assert abs(float(np.mean(with_object)) - float(np.mean(ours))) > 0.1


# ---- exact ground truth of edits, shadows, mask noise ----------------------------------------------------------------


def test_object_removal_scene_renders_the_edit_and_shadows(tmp_path):
    from prob3d_plugins.scripts.make_scene import main as make_scene

    scene = _scene(tmp_path, resolution=32, num_train=3, num_eval=1)
    meta = json.loads((scene / "transforms.json").read_text())
    edit = meta["prob3d"]["edit"]
    assert meta["prob3d"]["shadows"] is True
    matrix = np.asarray(edit["matrix"])
    np.testing.assert_allclose(matrix[:3, 3], [0.4, 0.4, 0.0], atol=1e-9)  # default: 30 deg yaw about the origin
    np.testing.assert_allclose(np.rad2deg(np.arctan2(matrix[1, 0], matrix[0, 0])), 30.0, atol=1e-6)
    for f in meta["frames"]:
        old = np.asarray(Image.open(scene / f["foreground_mask_path"])) > 127
        new = np.asarray(Image.open(scene / f["edited_mask_path"])) > 127
        assert new.any() and (old != new).any()  # the object moved
        image = np.asarray(Image.open(scene / f["file_path"]).convert("RGB")).astype(float)
        edited = np.asarray(Image.open(scene / f["edited_file_path"]).convert("RGB")).astype(float)
        background = np.asarray(Image.open(scene / f["background_file_path"]).convert("RGB")).astype(float)
        outside = ~(old | new)
        # outside both masks the edited render differs from the photo only by the object's shadow
        assert np.abs(edited - image)[outside].max() > 0
        # the object's shadow falls outside its mask: darker floor there than in the render without the object
        darker = (background - image).mean(axis=-1)[~old]
        assert (darker > 20).sum() > 3
    plain = tmp_path / "plain"
    argv = ["object-removal", "--output-dir", str(plain), "--resolution", "32", "--num-train", "3", "--num-eval", "1"]
    assert make_scene([*argv, "--no-shadows", "--no-edit", "--no-progress"]) == 0
    meta = json.loads((plain / "transforms.json").read_text())
    assert "edit" not in meta["prob3d"] and "edited_file_path" not in meta["frames"][0]
    f = meta["frames"][0]
    old = np.asarray(Image.open(plain / f["foreground_mask_path"])) > 127
    image = np.asarray(Image.open(plain / f["file_path"]).convert("RGB")).astype(float)
    background = np.asarray(Image.open(plain / f["background_file_path"]).convert("RGB")).astype(float)
    assert np.abs(background - image)[~old].max() <= 1  # without shadows nothing changes outside the mask
    assert make_scene([*argv, "--output-dir", str(tmp_path / "x"), "--edit-scale", "0", "--no-progress"]) == 2


def test_scene_edit_maps_into_the_model_frame():
    from types import SimpleNamespace

    from prob3d_plugins.disentangle.removal_metrics import scene_edit_in_model_frame
    from prob3d_plugins.scenes.kinds import edit_matrix

    world = edit_matrix((0.4, -0.2, 0.1), 30.0, 1.3, (0.1, 0.2, 0.0))
    rot = torch.tensor([[0.0, -1.0, 0.0, 0.5], [1.0, 0.0, 0.0, -0.1], [0.0, 0.0, 1.0, 0.2]])
    outputs = SimpleNamespace(
        metadata={"scene_edit": {"matrix": world.tolist()}}, dataparser_transform=rot, dataparser_scale=0.37
    )
    t = scene_edit_in_model_frame(outputs)
    p = torch.rand(20, 3, dtype=torch.float64)
    to_model = lambda x: 0.37 * (x @ rot[:, :3].double().T + rot[:, 3].double())  # noqa: E731
    moved_world = p @ torch.from_numpy(world[:3, :3]).T + torch.from_numpy(world[:3, 3])
    torch.testing.assert_close(t.apply(to_model(p).float()), to_model(moved_world).float(), atol=1e-5, rtol=0)
    assert t.scale == pytest.approx(1.3, abs=1e-6)
    assert scene_edit_in_model_frame(SimpleNamespace(metadata={})) is None


@pytest.mark.parametrize("kind", ["dilate", "erode", "jitter"])
def test_noisy_masks(kind):
    from prob3d_plugins.disentangle.removal_metrics import noisy_mask

    mask = np.zeros((32, 32), bool)
    mask[10:20, 12:22] = True
    noisy = noisy_mask(mask, kind, 2, np.random.default_rng(1))
    assert noisy.shape == mask.shape and noisy.dtype == bool
    if kind == "dilate":
        assert noisy.sum() == 14 * 14 and noisy[mask].all()
    elif kind == "erode":
        assert noisy.sum() == 6 * 6 and mask[noisy].all()
    else:
        assert noisy.sum() <= mask.sum() and not np.array_equal(noisy, mask)
    assert np.array_equal(noisy_mask(mask, "none", 2, np.random.default_rng(0)), mask)
    with pytest.raises(ValueError, match="unknown mask noise"):
        noisy_mask(mask, "blur", 2, np.random.default_rng(0))  # type: ignore[arg-type]
