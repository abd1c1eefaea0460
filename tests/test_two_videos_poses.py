"""The pip-only real-capture pieces: prob3d-make-scene two-videos, pycolmap poses of both videos in one model, and the
one-line failures (a video that does not decode, too few registered frames, separate reconstructions, no evaluation
frame registered) that leave no dataset behind."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import av
import numpy as np
import pytest

from prob3d_plugins.protocol.dataparser import TwoVideoDataError, video_index
from prob3d_plugins.protocol.pose_error import pose_errors
from prob3d_plugins.protocol.process_videos import check_intrinsics, choose_model, sequential_pairs
from prob3d_plugins.scenes.two_videos import encode_video
from prob3d_plugins.scripts.process_two_videos import main as process


def _decode(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from prob3d_plugins.scripts.make_scene import main as make_scene

    out = tmp_path_factory.mktemp("two_videos") / "capture"
    argv = ["two-videos", "--output-dir", str(out), "--resolution", "96", "--num-train", "36", "--num-eval", "24"]
    assert make_scene([*argv, "--blur-samples", "3", "--no-progress"]) == 0
    return out


def _no_leftovers(out: Path) -> bool:
    return not out.exists() and not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}_")]


# --- the scene kind ------------------------------------------------------------------------------------------------


def test_two_videos_scene_writes_videos_and_exact_truth_of_every_frame(scene):
    train, evals = _decode(scene / "train.mp4"), _decode(scene / "eval.mp4")
    assert len(train) == 36 and len(evals) == 24 and train[0].shape == (96, 96, 3)
    meta = json.loads((scene / "truth" / "transforms.json").read_text())
    names = [Path(f["file_path"]).stem for f in meta["frames"]]
    assert names[:2] == ["frame_train_00000", "frame_train_00001"] and names[36] == "frame_eval_00000"
    assert len(names) == 60
    depth = np.load(scene / "truth" / meta["frames"][40]["depth_file_path"])
    normals = np.load(scene / "truth" / meta["frames"][40]["normal_file_path"])
    assert depth.shape == (96, 96) and (depth > 0).mean() > 0.9  # the room fills most of the view
    assert np.allclose(np.linalg.norm(normals[depth > 0], axis=-1), 1.0, atol=1e-4)
    # the two paths differ: the evaluation video is closer to the target than the training video
    centres = np.array([f["transform_matrix"] for f in meta["frames"]])[:, :3, 3]
    target = np.array([0.0, 0.0, 0.45])
    assert np.linalg.norm(centres[36:] - target, axis=1).max() < np.linalg.norm(centres[:36] - target, axis=1).min()
    # video frames = blurred, exposure-changed renders; the truth images are the clean mid-exposure renders
    videos = json.loads((scene / "two_videos.json").read_text())["videos"]
    gains = np.array(videos["train.mp4"]["gain"])
    assert videos["train.mp4"]["shutter_samples"] == 3 and gains.std() > 0.02 and np.all(gains > 0)
    from PIL import Image

    clean = np.asarray(Image.open(scene / "truth" / "images" / "frame_train_00010.png"), np.float64)
    frame = train[10].astype(np.float64)
    assert np.abs(frame - np.clip(clean * gains[10], 0, 255)).mean() < 12.0  # same view (blur + codec differ)
    assert np.abs(frame - np.asarray(Image.open(scene / "truth" / "images" / "frame_train_00020.png"))).mean() > 15


def test_two_videos_scene_options_are_checked(tmp_path, capsys):
    from prob3d_plugins.scripts.make_scene import main as make_scene

    assert make_scene(["two-videos", "--output-dir", str(tmp_path / "x"), "--resolution", "33", "--no-progress"]) == 2
    assert "--resolution must be even" in capsys.readouterr().err
    assert make_scene(["two-videos", "--output-dir", str(tmp_path / "x"), "--motion-blur", "2", "--no-progress"]) == 2
    assert "--motion-blur must be in [0, 1]" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


# --- pieces ----------------------------------------------------------------------------------------------------------


def test_sequential_pairs_chain_each_video_and_tie_the_two():
    a, b = [f"a{i}" for i in range(6)], [f"b{i}" for i in range(4)]
    pairs = sequential_pairs([a, b], overlap=2, cross_stride=2)
    assert ("a0", "a1") in pairs and ("a0", "a2") in pairs and ("a0", "a3") not in pairs
    assert ("a0", "a4") not in pairs and ("a3", "a5") in pairs
    cross = [p for p in pairs if p[0][0] != p[1][0]]
    assert sorted(cross) == sorted((x, y) for x in ("a0", "a2", "a4") for y in ("b0", "b2"))
    assert len(pairs) == len(set(pairs))


def test_pose_errors_are_zero_up_to_a_similarity_and_see_a_known_rotation():
    rng = np.random.default_rng(0)
    exact = np.tile(np.eye(4), (8, 1, 1))
    for k in range(8):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        exact[k, :3, :3] = q * np.sign(np.linalg.det(q))
        exact[k, :3, 3] = rng.normal(size=3)
    world = np.eye(4)
    angle = 0.7
    world[:3, :3] = 2.5 * np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    world[:3, 3] = (1.0, -2.0, 0.5)
    estimated = world @ exact
    estimated[:, :3, :3] /= 2.5  # a similarity scales positions, not the camera axes
    errors = pose_errors(estimated, exact)
    assert np.allclose(errors["rotation_deg"], 0.0, atol=1e-4) and np.allclose(errors["position"], 0.0, atol=1e-8)
    assert errors["scale"] == pytest.approx(1 / 2.5)
    tilt = np.array([[1, 0, 0], [0, np.cos(0.1), -np.sin(0.1)], [0, np.sin(0.1), np.cos(0.1)]])
    estimated[3, :3, :3] = estimated[3, :3, :3] @ tilt  # one camera turned by 0.1 rad about its own x axis
    errors = pose_errors(estimated, exact)
    assert errors["rotation_deg"][3] == pytest.approx(np.degrees(0.1), abs=1e-4)
    # alignment-free: camera 3 is 0.1 rad off against every other camera, each other one only against camera 3
    assert errors["relative_rotation_deg"][3] == pytest.approx(np.degrees(0.1), abs=1e-4)
    assert np.allclose(np.delete(errors["relative_rotation_deg"], 3), 0.0, atol=1e-4)


def _fake_model(names: list[str]) -> SimpleNamespace:
    return SimpleNamespace(
        reg_image_ids=lambda: list(range(len(names))), image=lambda i: SimpleNamespace(name=names[i])
    )


def test_choose_model_says_what_went_wrong():
    train = [f"frame_{i:05d}.png" for i in range(1, 11)]
    evals = [f"frame_1_{i:05d}.png" for i in range(1, 6)]
    best, counts = choose_model({0: _fake_model(train[:3]), 1: _fake_model(train + evals[:4])}, [10, 5], 0.5)
    assert best == 1 and counts == [10, 4]
    with pytest.raises(TwoVideoDataError, match="separate reconstructions"):
        choose_model({0: _fake_model(train), 1: _fake_model(evals)}, [10, 5], 0.5)
    with pytest.raises(TwoVideoDataError, match="no frame of the evaluation video registered"):
        choose_model({0: _fake_model(train)}, [10, 5], 0.5)
    with pytest.raises(TwoVideoDataError, match=r"too few frames registered: 2/5 of the evaluation video"):
        choose_model({0: _fake_model(train + evals[:2])}, [10, 5], 0.5)
    with pytest.raises(TwoVideoDataError, match="reconstructed nothing"):
        choose_model({}, [10, 5], 0.5)


def test_unequal_focal_lengths_are_a_degenerate_model():
    import pycolmap

    def model(name: str, params: list[float]):
        camera = pycolmap.Camera(model=name, width=128, height=128, params=params)
        camera.camera_id = 1
        reconstruction = pycolmap.Reconstruction()
        reconstruction.add_camera(camera)
        return reconstruction

    check_intrinsics(model("SIMPLE_RADIAL", [134.3, 64, 64, 0.01]), 1.1)
    check_intrinsics(model("OPENCV", [136.3, 132.6, 64, 64, 0, 0, 0, 0]), 1.1)  # 1.03: fine
    # the OPENCV model of a 128 px two-video scene whose poses were 25 degrees off
    with pytest.raises(TwoVideoDataError, match=r"fx = 112.6 and fy = 74.4 px \(ratio 1.51 > --max-focal-ratio 1.1\)"):
        check_intrinsics(model("OPENCV", [112.6, 74.4, 64, 64, 0, 0, 0, 0]), 1.1)
    check_intrinsics(model("OPENCV", [112.6, 74.4, 64, 64, 0, 0, 0, 0]), float("inf"))


# --- pycolmap on the rendered videos ---------------------------------------------------------------------------------


@pytest.mark.slow  # pycolmap reconstructions
def test_sequential_matching_with_per_video_intrinsics_registers_both_videos(scene, tmp_path, capsys):
    out = tmp_path / "data"
    argv = [str(scene / "train.mp4"), str(scene / "eval.mp4"), "--output-dir", str(out), "--num-frames-target", "36"]
    argv += ["--eval-num-frames-target", "24", "--matching", "sequential", "--intrinsics", "per-video"]
    assert process([*argv, "--sequential-overlap", "4", "--cross-video-stride", "2", "--num-threads", "1"]) == 0
    printed = capsys.readouterr().out
    manifest = json.loads((out / "prob3d_two_videos.json").read_text())
    reg = manifest["poses"]["registered"]
    assert f"registered {reg[0]}/36 training and {reg[1]}/24 evaluation frames" in printed
    assert manifest["poses"]["matching"] == "sequential" and reg[0] >= 18 and reg[1] >= 12
    meta = json.loads((out / "transforms.json").read_text())
    assert "fl_x" not in meta and all("fl_x" in f for f in meta["frames"])  # one camera per video
    for video in (0, 1):
        focal = {f["fl_x"] for f in meta["frames"] if video_index(f["file_path"]) == video}
        exact = 48 / np.tan(np.deg2rad(25))
        assert len(focal) == 1 and abs(focal.pop() - exact) < 0.2 * exact  # weakly constrained at 96 px


def _write(path: Path, frames: list[np.ndarray]) -> Path:
    encode_video(path, frames, 10)
    return path


@pytest.mark.slow  # pycolmap reconstructions
def test_failures_are_one_line_and_leave_no_dataset(scene, tmp_path, capsys):
    train, evals = _decode(scene / "train.mp4"), _decode(scene / "eval.mp4")
    blank = [np.full_like(train[0], 128) for _ in range(4)]
    common = ["--matching", "exhaustive", "--mapping-attempts", "1"]

    def check(train_video: Path, eval_video: Path, message: str, *extra: str):
        out = tmp_path / f"out_{train_video.stem}_{eval_video.stem}"
        code = process([str(train_video), str(eval_video), "--output-dir", str(out), *common, *extra])
        printed = capsys.readouterr()
        assert code == 2 and message in printed.err and printed.err.count("\n") == 1, printed.err
        assert _no_leftovers(out)
        return printed

    good_train = _write(tmp_path / "train.mp4", train)
    good_eval = _write(tmp_path / "eval.mp4", evals)
    # too few registered frames: four blank frames cannot register
    check(
        _write(tmp_path / "train_blank.mp4", train + blank),
        good_eval,
        "too few frames registered: ",
        "--min-registered-fraction",
        "1.0",
        "--matching",
        "sequential",
        "--cross-video-stride",
        "2",
    )
    # an evaluation video that shows nothing
    # ... mapped again with the next seed before giving up, and the error says which seeds were tried
    printed = check(
        good_train,
        _write(tmp_path / "eval_blank.mp4", blank * 2),
        "no frame of the evaluation video registered",
        "--mapping-attempts",
        "2",
        "--seed",
        "3",
    )
    assert "mapping with seed 3 failed" in printed.out and "mapping again with seed 4" in printed.out
    assert printed.err.rstrip().endswith("; mapped with seeds 3-4")
    # a mirrored copy of the training video is a consistent scene of its own that matches nothing of the original
    half = _write(tmp_path / "half.mp4", train[::2])
    mirror = _write(tmp_path / "mirror.mp4", [np.ascontiguousarray(f[:, ::-1]) for f in train[::2]])
    check(half, mirror, "separate reconstructions")
    # a video that does not decode: a real mp4 cut short
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(good_eval.read_bytes()[: len(good_eval.read_bytes()) // 2])
    check(good_train, cut, "cut.mp4: ")
