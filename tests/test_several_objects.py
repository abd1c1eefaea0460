"""Several objects (thesis Fig. 6.8): per-object masks, one background volume per object, ``--object ID`` edits."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from prob3d_plugins.disentangle.dataparser import MaskedSceneDataParserConfig, MaskError


def _make(out: Path, *extra: str, resolution: int = 32, num_train: int = 4, num_eval: int = 1) -> Path:
    from prob3d_plugins.scripts.make_scene import main as make_scene

    argv = ["object-removal", "--output-dir", str(out), "--resolution", str(resolution)]
    argv += ["--num-train", str(num_train), "--num-eval", str(num_eval), "--no-progress", *extra]
    assert make_scene(argv) == 0
    return out


@pytest.fixture(scope="module")
def scene2(tmp_path_factory) -> Path:
    """A 32 px object-removal scene with two foreground objects (4 training views, 1 evaluation view); its edit (the
    default move) is of object 2."""
    return _make(tmp_path_factory.mktemp("two") / "scene", "--num-objects", "2", "--no-shadows", "--edit-object", "2")


def _copy(scene: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "scene"
    shutil.copytree(scene, dst)
    return dst


def _parse(scene: Path, split: str = "train", **opts):
    return MaskedSceneDataParserConfig(data=scene, **opts).setup().get_dataparser_outputs(split)


def _dataset(outputs):
    from prob3d_plugins.disentangle.foreground_masks import ForegroundMaskDataset

    return ForegroundMaskDataset(outputs)


def _frames(scene: Path) -> list:
    return json.loads((scene / "transforms.json").read_text())["frames"]


# ---- scene --------------------------------------------------------------------------------------------------------


def test_two_object_scene_writes_id_masks_and_renders_without_each_object(scene2):
    meta = json.loads((scene2 / "transforms.json").read_text())
    assert meta["prob3d"]["num_objects"] == 2 and meta["prob3d"]["objects"] == ["object", "object_2"]
    for frame in meta["frames"]:
        ids = np.asarray(Image.open(scene2 / frame["object_mask_path"]))
        union = np.asarray(Image.open(scene2 / frame["foreground_mask_path"])) > 127
        assert ids.dtype == np.uint8 and set(np.unique(ids)) <= {0, 1, 2}
        assert np.array_equal(ids > 0, union)  # the id mask splits the union mask
        assert (ids == 1).any() and (ids == 2).any()
        full = np.asarray(Image.open(scene2 / frame["file_path"]).convert("RGB")).astype(int)
        for k, rel in enumerate(frame["object_background_file_paths"], start=1):
            without = np.asarray(Image.open(scene2 / rel).convert("RGB")).astype(int)
            changed = np.abs(full - without).sum(-1) > 0
            # removing object k changes its own pixels (and what it occluded), not the other object's
            assert changed[ids == k].mean() > 0.5, k
            assert not changed[ids == 3 - k].any(), k


def test_the_edit_of_object_2_moves_it_alone_and_its_edited_masks_hold_it_alone(scene2):
    meta = json.loads((scene2 / "transforms.json").read_text())
    assert meta["prob3d"]["edit"]["object_ids"] == [2] and meta["prob3d"]["edit"]["objects"] == ["object_2"]
    for frame in meta["frames"]:
        ids = np.asarray(Image.open(scene2 / frame["object_mask_path"]))
        edited = np.asarray(Image.open(scene2 / frame["edited_file_path"]).convert("RGB")).astype(int)
        full = np.asarray(Image.open(scene2 / frame["file_path"]).convert("RGB")).astype(int)
        new_mask = np.asarray(Image.open(scene2 / frame["edited_mask_path"])) > 127
        changed = np.abs(full - edited).sum(-1) > 0
        assert changed[ids == 2].mean() > 0.5  # object 2 left its place
        assert not (changed & (ids == 1) & ~new_mask).any()  # object 1 stays unless object 2 now hides it
        assert not (new_mask & (ids == 1) & ~changed).any()  # the edited mask is object 2's, not object 1's


def test_num_objects_is_checked_and_the_default_manifest_has_no_new_key(tmp_path):
    from prob3d_plugins.scenes.errors import SceneError
    from prob3d_plugins.scenes.generate import ObjectRemovalOptions, generate

    with pytest.raises(SceneError, match=r"--num-objects must be in \[1, 3\], got 4"):
        generate(ObjectRemovalOptions(out=tmp_path / "x", num_objects=4))
    with pytest.raises(SceneError, match=r"--edit-object must be in \[1, 2\] \(--num-objects\), got 3"):
        generate(ObjectRemovalOptions(out=tmp_path / "y", num_objects=2, edit_object=3))
    assert "num_objects" not in ObjectRemovalOptions().manifest()["params"]
    assert "edit_object" not in ObjectRemovalOptions(num_objects=2).manifest()["params"]
    assert ObjectRemovalOptions(num_objects=2).manifest()["params"]["num_objects"] == 2


# ---- parser and dataset ---------------------------------------------------------------------------------------------


def test_id_masks_give_one_mask_channel_per_object(scene2):
    outputs = _parse(scene2)
    assert outputs.metadata["num_objects"] == 2
    assert len(outputs.metadata["object_background_filenames"][0]) == 2
    ds = _dataset(outputs)
    assert ds.num_objects == 2
    for i in range(len(ds)):
        mask = ds[i]["fg_mask"]
        ids = np.asarray(Image.open(outputs.metadata["object_mask_sources"][i][0][0]))
        assert mask.shape == (32, 32, 2) and mask.dtype == torch.float32
        for k in (1, 2):
            assert torch.equal(mask[..., k - 1], torch.from_numpy((ids == k).astype(np.float32)))


def test_one_folder_per_object_gives_the_same_tensors(scene2, tmp_path):
    outputs = _parse(scene2)
    for k in (1, 2):
        (tmp_path / f"obj{k}").mkdir()
    for image, sources in zip(outputs.image_filenames, outputs.metadata["object_mask_sources"], strict=True):
        ids = np.asarray(Image.open(sources[0][0]))
        for k in (1, 2):
            Image.fromarray(((ids == k) * 255).astype(np.uint8)).save(tmp_path / f"obj{k}" / f"{image.stem}.png")
    dirs = (tmp_path / "obj1", tmp_path / "obj2")
    a, b = _dataset(outputs), _dataset(_parse(scene2, object_mask_dirs=dirs))
    for i in range(len(a)):
        assert torch.equal(a[i]["fg_mask"], b[i]["fg_mask"])


def test_one_object_reads_exactly_as_before(tmp_path):
    scene = _make(tmp_path / "one", "--no-shadows", "--no-edit", resolution=24, num_train=2)
    outputs = _parse(scene)
    assert "num_objects" not in outputs.metadata and "object_mask_sources" not in outputs.metadata
    mask = _dataset(outputs)[0]["fg_mask"]
    truth = np.asarray(Image.open(outputs.metadata["foreground_mask_filenames"][0])) > 127
    assert mask.shape == (24, 24, 1) and torch.equal(mask[..., 0], torch.from_numpy(truth.astype(np.float32)))


def test_an_empty_id_mask_key_reads_the_union_as_one_object(scene2):
    outputs = _parse(scene2, id_mask_key="")
    assert "num_objects" not in outputs.metadata and _dataset(outputs)[0]["fg_mask"].shape == (32, 32, 1)


def test_inconsistent_object_masks_are_one_line_errors(scene2, tmp_path):
    # a frame without an id mask while the others have one
    scene = _copy(scene2, tmp_path)
    meta = json.loads((scene / "transforms.json").read_text())
    del meta["frames"][1]["object_mask_path"]
    (scene / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(MaskError, match=r"frame frame_train_00001.png: no id mask .*1 of 4 frames") as err:
        _parse(scene)
    assert "\n" not in str(err.value)
    # more ids than objects
    with pytest.raises(MaskError, match="holds id 2 but the scene has 1 objects"):
        _parse(scene2, num_objects=1)
    # an object missing from a frame
    with pytest.raises(MaskError, match="object 3 has no pixel"):
        _parse(scene2, num_objects=3)
    # one folder per object: a missing frame, and masks of different sizes
    outputs = _parse(scene2)
    for k in (1, 2):
        (tmp_path / f"o{k}").mkdir()
    for i, image in enumerate(outputs.image_filenames):
        ids = np.asarray(Image.open(outputs.metadata["object_mask_sources"][i][0][0]))
        Image.fromarray(((ids == 1) * 255).astype(np.uint8)).save(tmp_path / "o1" / f"{image.stem}.png")
        other = Image.fromarray(((ids == 2) * 255).astype(np.uint8))
        if i == 2:
            other = other.resize((16, 16))
        if i != 3:
            other.save(tmp_path / "o2" / f"{image.stem}.png")
    dirs = (tmp_path / "o1", tmp_path / "o2")
    with pytest.raises(MaskError, match=r"frame frame_train_00003.png: no mask frame_train_00003"):
        _parse(scene2, object_mask_dirs=dirs)
    Image.fromarray(np.zeros((32, 32), np.uint8)).save(tmp_path / "o2" / "frame_train_00003.png")
    with pytest.raises(MaskError, match=r"frame frame_train_00002.png: object 2's mask .* is 16x16 but object 1's"):
        _parse(scene2, object_mask_dirs=dirs)


@pytest.mark.parametrize("kind", ["dilate", "erode", "jitter"])
def test_noisy_training_masks_of_a_two_object_scene(scene2, tmp_path, kind):
    """``make_noisy_mask_scene`` (``disentangle_benchmark.py noisy-masks``) on a two-object scene corrupts each
    object's training mask on its own, keeps the union masks in step and leaves the evaluation masks alone; the parser
    reads the copy."""
    from prob3d_plugins.disentangle.scene_copies import make_noisy_mask_scene

    noisy = make_noisy_mask_scene(scene2, tmp_path / kind, kind, 1)
    clean_frames, noisy_frames = _frames(scene2), _frames(noisy)
    changed = 0
    for a, b in zip(clean_frames, noisy_frames, strict=True):
        ids = np.asarray(Image.open(scene2 / a["object_mask_path"]))
        new = np.asarray(Image.open(noisy / b["object_mask_path"]))
        union = np.asarray(Image.open(noisy / b["foreground_mask_path"])) > 127
        assert np.array_equal(union, new > 0)
        if a["split"] != "train":
            assert np.array_equal(ids, new)
            continue
        for k in (1, 2):
            assert (new == k).any()
            if kind == "dilate":
                assert (new == k).sum() >= (ids == k).sum() and not ((ids == k) & (new == 0)).any()
            if kind == "erode":
                assert not ((new == k) & (ids != k)).any()
        changed += int((ids != new).sum())
    assert changed > 0
    ds = _dataset(_parse(noisy))
    assert ds.num_objects == 2 and ds[0]["fg_mask"].shape == (32, 32, 2)


# ---- model ------------------------------------------------------------------------------------------------------


def _model(num_objects: int):
    from nerfstudio.data.scene_box import SceneBox
    from prob3d_plugins.method_configs.disentangled import disentangled_model

    torch.manual_seed(0)
    config = disentangled_model(small=True)
    box = SceneBox(aabb=torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    return config.setup(scene_box=box, num_train_data=4, metadata={"num_objects": num_objects})


def _bundle(n: int = 64):
    from nerfstudio.cameras.rays import RayBundle

    g = torch.Generator().manual_seed(1)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g) * 0.2 + torch.tensor([0.0, 0.0, -1.0]), dim=-1)
    return RayBundle(
        origins=torch.tensor([0.0, 0.0, 2.5]).expand(n, 3).clone(),
        directions=d,
        pixel_area=torch.full((n, 1), 1e-4),
        camera_indices=torch.zeros(n, 1, dtype=torch.long),
    )


def test_one_object_keeps_the_modules_and_names_and_k_objects_add_backgrounds(one_torch_thread):
    one = _model(1)
    assert one.num_objects == 1 and len(one.more_bg_fields) == 0
    assert not any(k.startswith("more_bg_fields") for k in one.state_dict())
    assert one.background_field() is one.bg_field
    two = _model(2)
    assert two.num_objects == 2 and two.background_field(2) is two.more_bg_fields[0]
    with pytest.raises(ValueError, match=r"object 3 does not exist: this model disentangles 2 object\(s\)"):
        two.set_active_object(3)
    two.train()
    out = two(_bundle())
    for key in ("rgb_background", "rgb_background_2", "rgb_foreground", "rgb_foreground_2", "depth_background_2"):
        assert out[key].shape[0] == 64, key
    assert "rgb_background_3" not in out


def test_background_k_gets_no_gradient_from_object_k_pixels(one_torch_thread):
    """Eq 6.1 per object: background k's loss ignores the rays inside object k's mask, and only moves background k."""
    model = _model(2)
    model.train()
    out = model(_bundle())
    for key in ("rgb_background", "rgb_background_2"):
        out[key].retain_grad()
    g = torch.Generator().manual_seed(2)
    masks = (torch.rand(64, 2, generator=g) > 0.6).float()
    batch = {"image": torch.rand(64, 3, generator=g), "fg_mask": masks}
    metrics = model.get_metrics_dict(out, batch)
    losses = model.get_loss_dict(out, batch, metrics)
    assert {"rgb_background", "rgb_background_2", "interlevel_background_2"} <= set(losses)
    with pytest.raises(ValueError, match="fg_mask has 1 channel"):
        model.get_loss_dict(out, {**batch, "fg_mask": masks[:, :1]}, metrics)
    losses["rgb_background_2"].backward(retain_graph=True)
    grad2 = out["rgb_background_2"].grad.abs().sum(-1)
    assert float(grad2[masks[:, 1] > 0].abs().max()) == 0.0
    assert bool((grad2[masks[:, 1] == 0] > 0).all())
    assert out["rgb_background"].grad is None  # object 2's loss does not reach object 1's background
    assert all(p.grad is None or float(p.grad.abs().max()) == 0.0 for p in model.bg_field.parameters())
    losses["rgb_background"].backward()
    grad1 = out["rgb_background"].grad.abs().sum(-1)
    assert float(grad1[masks[:, 0] > 0].max()) == 0.0 and bool((grad1[masks[:, 0] == 0] > 0).all())


# ---- trained two-object scene -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained2(scene2, tmp_path_factory, one_torch_thread, tiny_config):
    """disentangled-nerf-small on the two-object scene, 150 steps (through nerfstudio's Trainer)."""
    root = tmp_path_factory.mktemp("dn2")
    config = tiny_config("disentangled-nerf-small", scene2, root, 150)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    config.save_config()
    model = trainer.pipeline.model
    model.eval()
    return {"trainer": trainer, "model": model, "config": config.get_base_dir() / "config.yml", "root": root}


def _psnr(pred: torch.Tensor, truth: torch.Tensor) -> float:
    """Per-channel PSNR over the given pixels ``[N, 3]``, averaged over channels (written out here, not ours)."""
    mse = ((pred - truth) ** 2).mean(dim=0)
    return float((-10 * torch.log10(mse)).mean())


def test_removing_object_k_approaches_the_exact_render_without_it(trained2):
    """Against the scene's exact renders without object k: inside object k's mask the removal of k is closer to
    them than the unedited render is (it invents what lies behind k), and inside the other object's mask, where
    those renders are the photo, it is as close as the unedited render (object j stays). Removing with the wrong
    object's background fails the first."""
    from prob3d_plugins.disentangle.tasks import recombination_renderer, removal_renderer, render_image

    model = trained2["model"]
    assert model.num_objects == 2
    ds = trained2["trainer"].pipeline.datamanager.train_dataset
    cams = ds.cameras.to(model.device)
    scores = {}
    with torch.no_grad():
        for k in (1, 2):
            model.set_active_object(k)
            got: dict = {"removed": [[], []], "unedited": [[], []], "truth": [[], []]}
            for i in range(len(cams)):
                item = ds[i]
                without = ds.metadata["object_background_filenames"][i][k - 1]
                truth = torch.from_numpy(np.asarray(Image.open(without).convert("RGB")) / 255.0).float()
                images = {
                    "removed": render_image(removal_renderer(model), model, cams, i)["rgb"].cpu(),
                    "unedited": render_image(recombination_renderer(model), model, cams, i)["rgb"].cpu(),
                    "truth": truth,
                }
                for j in (0, 1):
                    inside = item["fg_mask"][..., j] > 0.5
                    for key, image in images.items():
                        got[key][j].append(image[inside])
            cat = {key: [torch.cat(v) for v in vs] for key, vs in got.items()}
            scores[k] = {key: [_psnr(cat[key][j], cat["truth"][j]) for j in (0, 1)] for key in ("removed", "unedited")}
    model.set_active_object(1)
    print(scores)
    for k in (1, 2):
        own, other = k - 1, 2 - k
        assert scores[k]["removed"][own] > scores[k]["unedited"][own] + 1.0, scores
        assert scores[k]["removed"][other] > scores[k]["unedited"][other] - 1.0, scores


def test_manipulate_object_option(trained2, tmp_path, capsys):
    from prob3d_plugins.scripts.manipulate import main

    out = tmp_path / "remove2"
    argv = ["remove", "--load-config", str(trained2["config"]), "--output-dir", str(out), "--no-progress"]
    assert main([*argv, "--object", "2", "--evaluate"]) == 0
    report = json.loads((out / "manipulation.json").read_text())
    assert report["parameters"]["object"] == 2
    assert report["evaluation"]["region"] == "the object's mask"
    assert len(list((out / "rgb").glob("*.png"))) == 1
    # the score against an independent one: the written PNG against the exact render without object 2, inside
    # object 2's mask (the evaluation camera's dataset item)
    item = trained2["trainer"].pipeline.datamanager.eval_dataset[0]
    render = torch.from_numpy(np.asarray(Image.open(out / "rgb" / "00000.png").convert("RGB")) / 255.0).float()
    inside = item["fg_mask"][..., 1] > 0.5
    expected = _psnr(render[inside], item["object_background_image_2"][inside])
    assert report["evaluation"]["per_frame"][0]["region_pixels"] == int(inside.sum()) > 0
    assert report["evaluation"]["psnr"] == pytest.approx(expected, abs=0.05)
    capsys.readouterr()
    assert main([*argv, "--object", "3", "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert "--object 3: object 3 does not exist" in err and len(err.strip().splitlines()) == 1


def test_transform_scene_edit_of_object_2_is_scored_inside_object_2s_masks(trained2, tmp_path, capsys):
    from prob3d_plugins.scripts.manipulate import main

    out = tmp_path / "move2"
    argv = ["transform", "--load-config", str(trained2["config"]), "--scene-edit", "--evaluate", "--no-progress"]
    argv += ["--cameras", "train", "--max-frames", "2", "--output-dir", str(out)]
    assert main([*argv, "--object", "2"]) == 0
    report = json.loads((out / "manipulation.json").read_text())
    ev = report["evaluation"]
    assert ev["against"] == "edited" and ev["region"] == "union of the object's old and new masks"
    assert np.isfinite(ev["psnr"]) and np.isfinite(ev["psnr_image"]) and len(ev["per_frame"]) == 2
    # the region is object 2's old and new masks (not object 1's)
    ds = trained2["trainer"].pipeline.datamanager.train_dataset
    for i, frame in enumerate(ev["per_frame"]):
        old = ds[i]["fg_mask"][..., 1].numpy() > 0.5
        new = np.asarray(Image.open(ds.metadata["edited_mask_filenames"][i])) > 127
        assert frame["region_pixels"] == int((old | new).sum()) > 0
    assert report["object_bounds_from"] == "mask hull" and not report["confine"]  # the thesis' move by default
    capsys.readouterr()
    assert main([*argv, "--object", "1", "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert "the scene's edit moves object(s) 2" in err and len(err.strip().splitlines()) == 1


def test_a_moved_object_changes_only_the_pixels_through_its_boxes(trained2):
    """Confined to the object's box (its masks' visual hull), a move leaves every pixel whose ray crosses neither
    the box nor the moved box as the full render; moving all of eq 6.2's foreground (before) changed them too."""
    from prob3d_plugins.disentangle.bounds import object_bounds
    from prob3d_plugins.disentangle.tasks import crosses_box, recombination_renderer, render_image, transform_renderer
    from prob3d_plugins.disentangle.volume_mixing import Similarity

    model = trained2["model"]
    ds = trained2["trainer"].pipeline.datamanager.train_dataset
    cams = ds.cameras.to(model.device)
    lift = Similarity.from_params(translation=(0.0, 0.0, 0.25))
    with torch.no_grad():
        for k in (1, 2):
            model.set_active_object(k)
            box, source = object_bounds(model, ds, k)
            assert source == "mask hull"
            confined, whole = (
                transform_renderer(model, lift, bounds=box, confine=True),
                transform_renderer(model, lift, bounds=box, confine=False),
            )
            untouched_pixels, changed_before = 0, 0.0
            for i in range(len(cams)):
                rays = cams.generate_rays(camera_indices=i, keep_shape=True).to(model.device)
                hit = crosses_box(model.collider(rays.flatten()), lift, box) | crosses_box(
                    model.collider(rays.flatten()), Similarity.identity(), box
                )
                untouched = ~hit.reshape(rays.shape)
                full = render_image(recombination_renderer(model), model, cams, i)["rgb"]
                torch.testing.assert_close(
                    render_image(confined, model, cams, i)["rgb"][untouched], full[untouched], atol=1e-5, rtol=0
                )
                diff = (render_image(whole, model, cams, i)["rgb"] - full).abs().max(dim=-1).values
                changed_before = max(changed_before, float(diff[untouched].max()))
                untouched_pixels += int(untouched.sum())
            assert untouched_pixels > 150, k  # the hull of 4 training views is loose: most pixels cross a box
            assert changed_before > 0.05, k
    model.set_active_object(1)


def test_moving_object_2_approaches_the_exact_edit_and_leaves_object_1(trained2):
    """Fig. 6.8: objects are edited separately. The scene's own edit of object 2 (its exact renders) scored inside
    object 2's old and new masks: the move is closer to them than the unedited render; inside object 1's mask (off
    object 2's new place), where those renders are the photo, it is as close as the unedited render."""
    from prob3d_plugins.disentangle.bounds import object_bounds
    from prob3d_plugins.disentangle.removal_metrics import scene_edit_in_model_frame
    from prob3d_plugins.disentangle.tasks import recombination_renderer, render_image, transform_renderer

    model = trained2["model"]
    dm = trained2["trainer"].pipeline.datamanager
    ds = dm.train_dataset
    cams = ds.cameras.to(model.device)
    edit = scene_edit_in_model_frame(dm.train_dataparser_outputs)
    assert edit is not None and not edit.is_identity()
    model.set_active_object(2)
    got: dict = {"moved": [[], []], "unedited": [[], []], "truth": [[], []]}
    with torch.no_grad():
        box, _ = object_bounds(model, ds, 2)
        renderer = transform_renderer(model, edit, bounds=box)
        for i in range(len(cams)):
            item = ds[i]
            new = torch.from_numpy(np.asarray(Image.open(ds.metadata["edited_mask_filenames"][i])) > 127)
            regions = [(item["fg_mask"][..., 1] > 0.5) | new, (item["fg_mask"][..., 0] > 0.5) & ~new]
            images = {
                "moved": render_image(renderer, model, cams, i)["rgb"].cpu(),
                "unedited": render_image(recombination_renderer(model), model, cams, i)["rgb"].cpu(),
                "truth": torch.from_numpy(
                    np.asarray(Image.open(ds.metadata["edited_filenames"][i]).convert("RGB")) / 255.0
                ).float(),
            }
            for j, region in enumerate(regions):
                for key, image in images.items():
                    got[key][j].append(image[region])
    model.set_active_object(1)
    cat = {key: [torch.cat(v) for v in vs] for key, vs in got.items()}
    scores = {key: [_psnr(cat[key][j], cat["truth"][j]) for j in (0, 1)] for key in ("moved", "unedited")}
    print(scores)
    assert scores["moved"][0] > scores["unedited"][0] + 0.3, scores
    assert scores["moved"][1] > scores["unedited"][1] - 0.5, scores


def test_the_perturbation_reaches_every_background(one_torch_thread):
    """Bayes' Rays' perturbation (``laplace/jacobians.py``) moves the samples of every volume the model
    evaluates, so with two objects object 2's background too."""
    from prob3d_plugins.laplace.jacobians import SamplePerturbation, perturbed_fields

    model = _model(2)
    model.eval()
    assert perturbed_fields(model) == [model.field, model.bg_field, model.more_bg_fields[0]]
    with torch.no_grad(), SamplePerturbation(model, offsets_fn=torch.zeros_like) as pert:
        model(_bundle(8))
    assert [len(calls) for calls in pert.calls] == [1, 1, 1]
