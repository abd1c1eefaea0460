"""The scene renderer: multi-view consistency, depth/normal conventions, masks, determinism, layouts, bad input."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from prob3d_plugins.scenes import generate as gen
from prob3d_plugins.scenes import kinds
from prob3d_plugins.scenes.cameras import Camera
from prob3d_plugins.scenes.render import render
from prob3d_plugins.scripts.make_scene import main

RES = 48


def _camera(entry: dict) -> Camera:
    return Camera(
        np.array(entry["transform_matrix"]),
        entry["fl_x"],
        entry["fl_y"],
        entry["cx"],
        entry["cy"],
        entry["w"],
        entry["h"],
    )


@pytest.fixture(scope="module")
def static_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scenes") / "static"
    assert (
        main(
            [
                "static",
                "--output-dir",
                str(out),
                "--resolution",
                str(RES),
                "--num-train",
                "6",
                "--num-eval",
                "3",
                "--no-progress",
            ]
        )
        == 0
    )
    return out


@pytest.fixture(scope="module")
def frames(static_dir) -> list[dict]:
    return json.loads((static_dir / "transforms.json").read_text())["frames"]


def test_static_layout_and_names(static_dir, frames):
    names = [Path(f["file_path"]).name for f in frames]
    assert names[:6] == [f"frame_train_{i:05d}.png" for i in range(6)]
    assert names[6:] == [f"frame_eval_{i:05d}.png" for i in range(3)]
    for f in frames:
        assert np.load(static_dir / f["depth_file_path"]).dtype == np.float32
        assert np.load(static_dir / f["normal_file_path"]).shape == (RES, RES, 3)
        assert "mask_path" not in f  # nerfstudio would only sample inside it
    assert json.loads((static_dir / "prob3d_scene.json").read_text())["kind"] == "static"


def test_multiview_depth_consistency(static_dir, frames):
    """Back-project view i's depth into view j: where the point is visible in j, j's depth agrees."""
    cams = [_camera(f) for f in frames]
    depths = [np.load(static_dir / f["depth_file_path"]) for f in frames]
    matched, total, behind = 0, 0, 0
    for i, j in [(0, 1), (1, 3), (2, 5), (0, 6), (4, 7)]:
        hit = depths[i].reshape(-1) > 0
        pts = cams[i].backproject(depths[i])[hit]
        uv, z = cams[j].project(pts)
        px = np.floor(uv).astype(int)
        inside = (z > 0) & (px[:, 0] >= 0) & (px[:, 0] < RES) & (px[:, 1] >= 0) & (px[:, 1] < RES)
        dj = depths[j][px[inside, 1], px[inside, 0]]
        zi = z[inside]
        valid = dj > 0
        rel = np.abs(dj[valid] - zi[valid]) / zi[valid]
        matched += int((rel < 0.01).sum())
        total += int(valid.sum())
        behind += int((dj[valid] > zi[valid] * 1.05).sum())  # j sees *through* a surface i saw: impossible
    assert total > 2000
    assert matched / total > 0.6
    assert behind / total < 0.03


def test_depth_is_z_depth_on_the_surface(static_dir, frames):
    """Points back-projected with the z-depth convention lie on the main mesh's surface."""
    objects = kinds.static_scene("bunny", RES, 6, 3, 50.0, 0)[0].frames[0].objects
    bunny = objects[0]
    cam = _camera(frames[0])
    depth = np.load(static_dir / frames[0]["depth_file_path"])
    mask = np.array(Image.open(static_dir / frames[0]["foreground_mask_path"])) > 0
    pts = cam.backproject(depth)[mask.reshape(-1)]
    assert len(pts) > 50
    local = pts @ np.linalg.inv(bunny.pose)[:3, :3].T + np.linalg.inv(bunny.pose)[:3, 3]
    _, dist, _ = trimesh.proximity.closest_point(bunny.mesh, local[:200])
    assert np.max(dist) < 1e-4
    # The same points with depth read as ray distance would be off the surface.
    origins, dirs = cam.rays()
    as_ray = (origins + dirs * depth.reshape(-1, 1))[mask.reshape(-1)][:200]
    _, dist_ray, _ = trimesh.proximity.closest_point(bunny.mesh, as_ray @ np.linalg.inv(bunny.pose)[:3, :3].T)
    assert np.median(dist_ray) > 1e-3


def test_normals_and_masks(static_dir, frames):
    cam = _camera(frames[2])
    normal = np.load(static_dir / frames[2]["normal_file_path"]).reshape(-1, 3)
    depth = np.load(static_dir / frames[2]["depth_file_path"]).reshape(-1)
    mask = np.array(Image.open(static_dir / frames[2]["foreground_mask_path"])).reshape(-1)
    hit = depth > 0
    np.testing.assert_allclose(np.linalg.norm(normal[hit], axis=1), 1.0, atol=1e-5)
    assert np.all(normal[~hit] == 0)
    _, dirs = cam.rays()
    assert np.all(np.einsum("nc,nc->n", normal[hit], dirs[hit]) <= 1e-6)  # facing the camera
    assert set(np.unique(mask)) <= {0, 255}
    assert 0.01 < (mask > 0).mean() < 0.9
    assert np.all(hit[mask > 0])
    # The floor seen from above has a normal close to +z somewhere in the image.
    assert (normal[hit][:, 2] > 0.99).sum() > 20


def test_render_matches_mask_definition():
    spec = kinds.static_scene("bunny", 32, 2, 1, 50.0, 3)[0]
    frame = spec.frames[0]
    out = render(frame.objects, frame.camera)
    mask = out.mask_of(frame.objects)
    np.testing.assert_array_equal(mask, out.object_id == 0)
    np.testing.assert_array_equal(out.alpha, out.depth > 0)
    np.testing.assert_array_equal(out.alpha, out.object_id >= 0)


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_deterministic_for_a_seed(tmp_path):
    args = ["appearance", "--resolution", "24", "--num-train", "3", "--num-eval", "2", "--no-progress"]
    assert main(args + ["--output-dir", str(tmp_path / "a")]) == 0
    assert main(args + ["--output-dir", str(tmp_path / "b")]) == 0
    assert main(args + ["--output-dir", str(tmp_path / "c"), "--seed", "1"]) == 0
    a, b, c = _digest(tmp_path / "a"), _digest(tmp_path / "b"), _digest(tmp_path / "c")
    assert a == b
    assert a["transforms.json"] != c["transforms.json"]
    exposures = {
        f["appearance"]["exposure"] for f in json.loads((tmp_path / "a" / "transforms.json").read_text())["frames"]
    }
    assert len(exposures) == 5


def test_object_removal_background(tmp_path):
    out = tmp_path / "removal"
    assert (
        main(
            [
                "object-removal",
                "--output-dir",
                str(out),
                "--resolution",
                "32",
                "--num-train",
                "3",
                "--num-eval",
                "1",
                "--no-shadows",  # with the default shadows the object also darkens the floor outside its mask
                "--no-progress",
            ]
        )
        == 0
    )
    for f in json.loads((out / "transforms.json").read_text())["frames"]:
        mask = np.array(Image.open(out / f["foreground_mask_path"])) > 0
        full = np.asarray(Image.open(out / f["file_path"]))
        bg = np.asarray(Image.open(out / f["background_file_path"]))
        d_full = np.load(out / f["depth_file_path"])
        d_bg = np.load(out / f["background_depth_file_path"])
        assert mask.any()
        np.testing.assert_array_equal(full[~mask], bg[~mask])
        np.testing.assert_array_equal(d_full[~mask], d_bg[~mask])
        # Without the object, each masked pixel sees something farther away (or nothing).
        assert np.all((d_bg[mask] > d_full[mask]) | (d_bg[mask] == 0))
    # nerfstudio-data (through our prob3d-scene subclass) reads it, with the background renders in the metadata
    from prob3d_plugins.scenes.dataparser import Prob3dSceneDataParserConfig

    outputs = Prob3dSceneDataParserConfig(data=out).setup().get_dataparser_outputs("train")
    assert len(outputs.image_filenames) == 3
    assert [p.name for p in outputs.metadata["background_filenames"]] == [p.name for p in outputs.image_filenames]


def test_nerfstudio_parser_reads_static_and_depths_agree(static_dir):
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
    from nerfstudio.data.datasets.depth_dataset import DepthDataset

    parser = NerfstudioDataParserConfig(data=static_dir, eval_mode="filename", depth_unit_scale_factor=1.0).setup()
    train = parser.get_dataparser_outputs("train")
    test = parser.get_dataparser_outputs("test")
    assert len(train.image_filenames) == 6 and len(test.image_filenames) == 3
    assert all("eval" in p.name for p in test.image_filenames)
    dataset = DepthDataset(train)
    item = dataset[1]
    depth = item["depth_image"][..., 0].numpy()
    cameras = train.cameras
    rays = cameras.generate_rays(camera_indices=1)
    o = rays.origins.reshape(-1, 3).numpy()
    d = rays.directions.reshape(-1, 3).numpy()
    forward = -cameras.camera_to_worlds[1, :3, 2].numpy()
    hit = depth.reshape(-1) > 0
    pts = o + d * (depth.reshape(-1, 1) / (d @ forward)[:, None])
    # The same surface points in our world frame, mapped by the parser's transform and scale.
    frames = json.loads((static_dir / "transforms.json").read_text())["frames"]
    world = _camera(frames[1]).backproject(np.load(static_dir / frames[1]["depth_file_path"]))
    tf = train.dataparser_transform.numpy()
    mapped = train.dataparser_scale * (world @ tf[:3, :3].T + tf[:3, 3])
    np.testing.assert_allclose(pts[hit], mapped[hit], atol=2e-4)


def test_dnerf_parser_reads_dynamic(tmp_path):
    from nerfstudio.data.dataparsers.dnerf_dataparser import DNeRFDataParserConfig

    out = tmp_path / "dyn"
    assert (
        main(
            [
                "dynamic",
                "--output-dir",
                str(out),
                "--resolution",
                "24",
                "--num-train",
                "5",
                "--num-eval",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    outputs = DNeRFDataParserConfig(data=out).setup().get_dataparser_outputs("train")
    times = outputs.cameras.times.reshape(-1).numpy()
    np.testing.assert_allclose(times, np.linspace(0, 1, 5), atol=1e-6)
    test = DNeRFDataParserConfig(data=out).setup().get_dataparser_outputs("test")
    assert len(test.image_filenames) == 2
    assert np.array(Image.open(outputs.image_filenames[0])).shape == (24, 24, 4)
    # The object moves: rendered from one fixed camera at t=0 and t=1 its footprint differs.
    from prob3d_plugins.scenes.kinds import dynamic_scene

    frames = dynamic_scene("bunny", 24, 5, 2, 40.0, 0)[0].frames
    first = render(frames[0].objects, frames[0].camera).mask_of(frames[0].objects)
    last = render(frames[-3].objects, frames[0].camera).mask_of(frames[-3].objects)
    assert first.any() and last.any() and (first != last).any()


def test_blender_parser_reads_collection(tmp_path):
    from nerfstudio.data.dataparsers.blender_dataparser import BlenderDataParserConfig

    out = tmp_path / "col"
    args = [
        "collection",
        "--output-dir",
        str(out),
        "--num-instances",
        "3",
        "--num-heldout",
        "1",
        "--num-train",
        "4",
        "--num-eval",
        "2",
    ]
    assert main(args + ["--resolution", "24", "--no-progress"]) == 0
    meta = json.loads((out / "collection.json").read_text())
    assert [i["split"] for i in meta["instances"]] == ["train", "train", "heldout"]
    for inst in meta["instances"]:
        outputs = BlenderDataParserConfig(data=out / inst["path"]).setup().get_dataparser_outputs("train")
        assert len(outputs.image_filenames) == 4


def test_rerun_recording(tmp_path):
    rrd = tmp_path / "scene.rrd"
    assert (
        main(
            [
                "static",
                "--output-dir",
                str(tmp_path / "s"),
                "--resolution",
                "16",
                "--num-train",
                "2",
                "--num-eval",
                "1",
                "--rerun",
                str(rrd),
                "--no-progress",
            ]
        )
        == 0
    )
    data = rrd.read_bytes()
    assert len(data) > 1000 and data[:3] == b"RRF"


@pytest.mark.parametrize(
    "args, message",
    [
        (["static", "--mesh", "teapot"], "unknown mesh name 'teapot'"),
        (["static", "--mesh", "/nonexistent/mesh.obj"], "mesh file not found"),
        (["static", "--resolution", "8"], "--resolution must be in"),
        (["static", "--num-train", "0"], "--num-train must be in"),
        (["collection", "--num-heldout", "9", "--num-instances", "3"], "--num-heldout"),
    ],
)
def test_bad_input_one_line_error(tmp_path, capsys, args, message):
    assert main(args + ["--output-dir", str(tmp_path / "x"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_unreadable_mesh(tmp_path, capsys):
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nformat nonsense\x00\x01")
    assert main(["static", "--mesh", str(bad), "--output-dir", str(tmp_path / "x"), "--no-progress"]) == 2
    assert "cannot read mesh" in capsys.readouterr().err


def test_existing_output_rules(tmp_path, capsys):
    out = tmp_path / "d"
    base = [
        "static",
        "--output-dir",
        str(out),
        "--resolution",
        "16",
        "--num-train",
        "2",
        "--num-eval",
        "1",
        "--no-progress",
    ]
    assert main(base) == 0
    assert main(base) == 0
    assert "nothing to do" in capsys.readouterr().out
    assert main(base + ["--seed", "5"]) == 2
    assert "already holds a different dataset" in capsys.readouterr().err
    assert main(base + ["--seed", "5", "--overwrite"]) == 0
    assert json.loads((out / "prob3d_scene.json").read_text())["params"]["seed"] == 5
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert main(["static", "--output-dir", str(other), "--resolution", "16", "--no-progress"]) == 2
    assert (other / "notes.txt").read_text() == "mine"


def test_a_stored_manifest_with_tuple_options_is_the_same_dataset(tmp_path):
    """Options held as tuples (an object-removal scene's, a collection's) are stored as JSON lists; the same dataset
    asked for again is reused, not refused as a different one."""
    from prob3d_plugins.scenes.writer import MANIFEST, check_output

    manifest = {"kind": "object-removal", "params": {"object_offset": (0.1, 0.0, 0.2), "seed": 0}}
    (tmp_path / MANIFEST).write_text(json.dumps(manifest))
    assert check_output(tmp_path, manifest, overwrite=False) is True
    other = {"kind": "object-removal", "params": {"object_offset": (0.1, 0.0, 0.3), "seed": 0}}
    with pytest.raises(Exception, match="already holds a different dataset"):
        check_output(tmp_path, other, overwrite=False)


def test_interrupted_run_leaves_nothing(tmp_path, monkeypatch):
    from prob3d_plugins.scenes import writer

    calls = {"n": 0}
    real = writer.render

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(writer, "render", flaky)
    out = tmp_path / "half"
    with pytest.raises(KeyboardInterrupt):
        gen.generate(gen.StaticOptions(out=out, resolution=16, num_train=4, num_eval=2, progress=False))
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_phototourism_parser_reads_the_appearance_scene(tmp_path):
    from nerfstudio.data.dataparsers.phototourism_dataparser import PhototourismDataParserConfig

    out = tmp_path / "app"
    assert (
        main(
            [
                "appearance",
                "--output-dir",
                str(out),
                "--resolution",
                "24",
                "--num-train",
                "8",
                "--num-eval",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    parser = PhototourismDataParserConfig(
        data=out, auto_scale_poses=False, orientation_method="none", center_method="none", scale_factor=1.0
    )
    outputs = parser.setup().get_dataparser_outputs("train")
    assert len(outputs.image_filenames) == 9  # nerfstudio's own 0.9 split of all 10 images
    assert all(p.is_file() for p in outputs.image_filenames)
    # the COLMAP round trip gives back our camera-to-world poses
    frames = json.loads((out / "transforms.json").read_text())["frames"]
    by_name = {Path(f["file_path"]).name: np.array(f["transform_matrix"]) for f in frames}
    for k, path in enumerate(outputs.image_filenames):
        np.testing.assert_allclose(outputs.cameras.camera_to_worlds[k].numpy(), by_name[path.name][:3], atol=1e-5)
