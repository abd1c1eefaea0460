"""The nerfbusters-data parser: public layout, our toy layout, joint normalisation, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from prob3d_plugins.protocol.dataparser import (
    PSEUDO_GT_FRAME,
    NerfbustersDataParserConfig,
    TwoVideoDataError,
    video_index,
)

DEMO = Path(__file__).resolve().parents[1] / "data" / "demo"


def _pose(rng: np.random.Generator, centre: np.ndarray) -> list:
    eye = centre + rng.normal(size=3)
    forward = -eye / np.linalg.norm(eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, up, -forward], axis=1)
    c2w[:3, 3] = eye
    return c2w.tolist()


def write_public_fixture(root: Path, n_train: int = 5, n_eval: int = 3, eval_first: bool = False, seed: int = 0):
    """A dataset in the public Nerfbusters layout (ns-process-data's COLMAP transforms.json)."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    frames = []
    names = [f"frame_{i:05d}" for i in range(1, n_train + 1)]
    names += [f"frame_1_{i:05d}" for i in range(1, n_eval + 1)]
    for k, name in enumerate(names):
        Image.fromarray(np.full((6, 8, 3), 10 * k, np.uint8)).save(root / "images" / f"{name}.png")
        centre = np.array([0.0, 0.0, 0.0]) if name.startswith("frame_1_") else np.array([3.0, 0.0, 0.0])
        frames.append({"file_path": f"images/{name}.png", "transform_matrix": _pose(rng, centre), "colmap_im_id": k})
    if eval_first:
        frames = frames[n_train:] + frames[:n_train]
    meta = {
        "w": 8, "h": 6, "fl_x": 7.0, "fl_y": 7.0, "cx": 4.0, "cy": 3.0,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "camera_model": "OPENCV",
        "frames": frames,
        "applied_transform": [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, -1, 0]],
    }  # fmt: skip
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def _outputs(root: Path, split: str, **kwargs):
    return NerfbustersDataParserConfig(data=root, **kwargs).setup().get_dataparser_outputs(split)


def test_video_index_of_both_layouts():
    assert video_index("images/frame_00012.png") == 0
    assert video_index("frame_1_00003.jpg") == 1
    assert video_index("frame_2_00003.jpg") == 2
    assert video_index("frame_train_00001.png") == 0 and video_index("frame_eval_00004.png") == 1
    with pytest.raises(TwoVideoDataError, match="img_0001.png: frame name outside the two-video layout"):
        video_index("images/img_0001.png")


def test_public_layout_parses_and_splits_by_video(tmp_path):
    root = write_public_fixture(tmp_path / "scene")
    train, test = _outputs(root, "train"), _outputs(root, "test")
    assert [p.name for p in train.image_filenames] == [f"frame_{i:05d}.png" for i in range(1, 6)]
    assert [p.name for p in test.image_filenames] == [f"frame_1_{i:05d}.png" for i in range(1, 4)]
    assert train.metadata["training_video_mask"] == [True] * 5
    assert test.metadata["video_indices"] == [1, 1, 1]
    proto = test.metadata["two_video_protocol"]
    assert proto["source"] is None  # no pseudo-GT yet
    assert proto["training_cameras"].shape == (5,) and proto["depth_threshold"] == 2.0
    # the joint normalisation puts every camera of both videos in the unit box
    both = _outputs(root, "train", train_videos=(0, 1))
    assert both.metadata["training_video_mask"] == [True] * 5 + [False] * 3
    assert float(both.cameras.camera_to_worlds[:, :3, 3].abs().max()) == pytest.approx(1.0)
    # None -> 2 x the largest distance between camera origins of both videos
    computed = _outputs(root, "test", depth_threshold=None).metadata["two_video_protocol"]
    assert computed["depth_threshold"] == pytest.approx(2.0 * computed["camera_spread"])


def test_joint_normalisation_is_independent_of_frame_order_and_of_the_train_split(tmp_path):
    a = _outputs(write_public_fixture(tmp_path / "a"), "train")
    b = _outputs(write_public_fixture(tmp_path / "b", eval_first=True), "train")
    assert torch.allclose(a.cameras.camera_to_worlds, b.cameras.camera_to_worlds)
    # a model trained on both videos sees the training video's frames at exactly the same poses
    both = _outputs(tmp_path / "a", "train", train_videos=(0, 1))
    assert torch.allclose(both.cameras.camera_to_worlds[:5], a.cameras.camera_to_worlds)
    assert torch.allclose(both.dataparser_transform, a.dataparser_transform)
    # ...which normalising the training video alone would not give
    only0 = tmp_path / "only0"
    write_public_fixture(only0)
    meta = json.loads((only0 / "transforms.json").read_text())
    meta["frames"] = [f for f in meta["frames"] if not Path(f["file_path"]).name.startswith("frame_1_")]
    meta["frames"].append({**meta["frames"][0], "file_path": "images/frame_1_00001.png"})  # one dummy eval frame
    (only0 / "transforms.json").write_text(json.dumps(meta))
    alone = _outputs(only0, "train")
    assert not torch.allclose(alone.cameras.camera_to_worlds, a.cameras.camera_to_worlds, atol=1e-3)


def test_bad_input_names_the_file(tmp_path):
    root = write_public_fixture(tmp_path / "noeval", n_eval=0)
    with pytest.raises(TwoVideoDataError, match=r"transforms.json: no frames of the evaluation video 1"):
        _outputs(root, "train")
    root = write_public_fixture(tmp_path / "badname")
    shutil.copy(root / "images" / "frame_00001.png", root / "images" / "IMG_7.png")
    meta = json.loads((root / "transforms.json").read_text())
    meta["frames"].append({**meta["frames"][0], "file_path": "images/IMG_7.png"})
    (root / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(TwoVideoDataError, match="IMG_7.png: frame name outside"):
        _outputs(root, "train")
    with pytest.raises(TwoVideoDataError, match="not found"):
        _outputs(tmp_path / "missing", "train")


def test_pseudo_gt_is_found_and_size_checked(tmp_path):
    root = write_public_fixture(tmp_path / "scene")
    pgt = root / "pseudo_gt"
    for sub in ("depths", "normals", "visibility"):
        (pgt / sub).mkdir(parents=True)
    for i in range(1, 4):
        np.save(pgt / "depths" / f"frame_1_{i:05d}.npy", np.ones((6, 8), np.float32))
        np.save(pgt / "normals" / f"frame_1_{i:05d}.npy", np.ones((6, 8, 3), np.float32))
        np.save(pgt / "visibility" / f"frame_1_{i:05d}.npy", np.ones((6, 8), np.uint16))
    (pgt / "pseudo_gt.json").write_text(json.dumps({"model": "nerfacto"}))
    test = _outputs(root, "test")
    proto = test.metadata["two_video_protocol"]
    assert proto["source"] == "pseudo (nerfacto)" and len(proto["visibility_filenames"]) == 3
    # a manifest without "frame" predates the dataset frame: its normals are read in dataparser_transform's frame
    assert torch.equal(proto["gt_rotation"], test.dataparser_transform[:3, :3].float())
    (pgt / "pseudo_gt.json").write_text(json.dumps({"model": "nerfacto", "frame": PSEUDO_GT_FRAME}))
    proto = _outputs(root, "test").metadata["two_video_protocol"]
    assert torch.equal(proto["gt_rotation"], proto["dataset_rotation"])
    assert not torch.allclose(proto["gt_rotation"], test.dataparser_transform[:3, :3].float())
    np.save(pgt / "normals" / "frame_1_00002.npy", np.ones((3, 4, 3), np.float32))
    with pytest.raises(TwoVideoDataError, match=r"frame_1_00002.npy: map is 4x3 but its image is 8x6"):
        _outputs(root, "test")


def test_toy_scene_uses_exact_ground_truth():
    test = _outputs(DEMO, "test")
    proto = test.metadata["two_video_protocol"]
    assert proto["source"] == "exact" and len(proto["depth_filenames"]) == 8
    assert all(Path(p).name.startswith("frame_eval_") for p in proto["depth_filenames"])
    assert proto["training_cameras"].shape == (32,)
    occl = _outputs(DEMO, "test", occlusion_aware_visibility=True).metadata["two_video_protocol"]
    assert len(occl["training_depth_filenames"]) == 32


def _gt_normal_agreement(root: Path) -> float:
    """Median cosine between the protocol's GT normals and the normals of its GT depth, both in the parser's frame."""
    from nerfstudio.data.datasets.base_dataset import InputDataset

    from prob3d_plugins.protocol.evaluate import ProtocolEvaluator, depth_normals

    evaluator = ProtocolEvaluator(InputDataset(_outputs(root, "test")), "cpu", use_lpips=False)
    cosines = []
    for index in (0, 3):
        gt = evaluator.ground_truth(index)
        surface = gt["depth"][..., 0] > 0
        from_depth = depth_normals(gt["depth"], gt["origins"], gt["directions"])
        cosines.append((from_depth * gt["normals"]).sum(-1)[surface])
    return float(torch.cat(cosines).median())


def test_exact_normals_stay_right_through_an_applied_transform(tmp_path):
    """colmap_to_json records ``applied_transform`` (COLMAP world -> file world) and nerfstudio folds it into
    ``dataparser_transform``; GT stored in the file's world must be rotated without it. The demo's poses are kept as
    the file's world and the scene is read as a real capture (orientation ``up``, centring ``poses``)."""
    root = tmp_path / "capture"
    shutil.copytree(DEMO, root)
    (root / "prob3d_scene.json").unlink()
    assert _gt_normal_agreement(root) > 0.99  # no applied_transform: the reference
    meta = json.loads((root / "transforms.json").read_text())
    meta["applied_transform"] = [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, -1, 0]]  # nerfstudio's colmap_to_json
    (root / "transforms.json").write_text(json.dumps(meta))
    proto = _outputs(root, "test").metadata["two_video_protocol"]
    assert not torch.allclose(proto["gt_rotation"], _outputs(root, "test").dataparser_transform[:3, :3].float())
    assert _gt_normal_agreement(root) > 0.99
