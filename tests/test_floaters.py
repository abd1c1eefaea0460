"""3D floater metrics against the exact mesh (issue 30 item 3): known answers on hand-made density fields.

The density fields here are built without our metric code: a "perfect" field from its own k-d tree over another
set of surface samples, an opaque ball of known volume in free space, an empty field and one without the object.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from prob3d_plugins.protocol import floaters as F
from prob3d_plugins.protocol.dataparser import NerfbustersDataParserConfig

BAND = 0.1


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from prob3d_plugins.scripts.make_scene import main as make_scene

    root = tmp_path_factory.mktemp("floaters") / "scene"
    argv = ["static", "--output-dir", str(root), "--resolution", "32", "--num-train", "8", "--num-eval", "4"]
    assert make_scene([*argv, "--no-progress"]) == 0
    parser = NerfbustersDataParserConfig(data=root).setup()
    train, test = parser.get_dataparser_outputs("train"), parser.get_dataparser_outputs("test")
    truth = F.scene_truth(root, train.dataparser_transform, float(train.dataparser_scale))
    points, _ = trimesh.sample.sample_surface(truth.mesh, 300_000, seed=11)
    object_points, _ = trimesh.sample.sample_surface(truth.object_mesh, 50_000, seed=12)
    return {
        "root": root,
        "train": train,
        "test": test,
        "truth": truth,
        "tree": cKDTree(points),
        "object_tree": cKDTree(object_points),
    }


def _shell(tree, truth, half_width: float):
    def density(p: torch.Tensor) -> torch.Tensor:
        d, _ = tree.query(p.double().numpy(), k=1, distance_upper_bound=4 * half_width)
        return torch.from_numpy(np.where(d < half_width, 300.0, 0.0)).float()[:, None]

    return density


def _metrics(scene, density, grid: int = 64):
    return F.floater_metrics(
        density,
        scene["truth"],
        scene["train"].cameras,
        scene["test"].cameras,
        scene["train"].scene_box.aabb,
        band=BAND,
        grid=grid,
        samples_per_ray=128,
        surface_points=4000,
    )


def _ball_centre(scene) -> torch.Tensor:
    """A point of free space that every training camera looks through: 40% of the way from the first training
    camera to the object's centre (the object stands 1 world unit tall; the cameras are 3 units away)."""
    truth = scene["truth"]
    cam = scene["train"].cameras.camera_to_worlds[0, :3, 3].double()
    target = torch.from_numpy(truth.object_mesh.bounds.mean(axis=0))
    return cam + 0.4 * (target - cam)


def test_a_perfect_field_has_no_floaters_and_keeps_the_surface(scene):
    m = _metrics(scene, _shell(scene["tree"], scene["truth"], 0.5 * BAND * scene["truth"].scale))
    assert m["floater_weight_seen"] < 0.01 and m["floater_weight_all"] < 0.01
    assert m["floater_volume"] < 1e-3 and m["floater_opacity_mean"] < 1e-3
    assert m["surface_kept"] > 0.97 and m["surface_kept_object"] > 0.97


def test_an_opaque_ball_in_free_space_is_measured_with_its_volume(scene):
    truth = scene["truth"]
    radius_world = 0.3
    centre = _ball_centre(scene).float()
    shell = _shell(scene["tree"], truth, 0.5 * BAND * truth.scale)

    def density(p: torch.Tensor) -> torch.Tensor:
        ball = ((p - centre).norm(dim=-1) < radius_world * truth.scale).float()[:, None] * 300.0
        return shell(p) + ball

    m = _metrics(scene, density, grid=96)
    expected = 4.0 / 3.0 * math.pi * radius_world**3  # world units^3, the ball is opaque at every voxel
    assert m["floater_volume"] == pytest.approx(expected, rel=0.25)
    # the first training camera looks through the ball, so rendering weight sits on it from the evaluation views too
    assert m["floater_weight_all"] > 0.0
    assert m["floater_weight_seen"] <= m["floater_weight_all"] + 1e-9
    # the surface behind the ball is still there
    assert m["surface_kept"] > 0.9


def test_an_empty_field_keeps_nothing_and_a_field_without_the_object_loses_the_object(scene):
    truth = scene["truth"]
    empty = _metrics(scene, lambda p: torch.zeros(p.shape[0], 1))
    assert empty["surface_kept"] == 0.0 and empty["surface_kept_object"] == 0.0
    assert empty["floater_volume"] == 0.0 and empty["floater_weight_all"] == 0.0
    shell = _shell(scene["tree"], truth, 0.5 * BAND * truth.scale)
    half = 0.5 * BAND * truth.scale

    def no_object(p: torch.Tensor) -> torch.Tensor:
        d_obj, _ = scene["object_tree"].query(p.double().numpy(), k=1, distance_upper_bound=4 * half)
        return shell(p) * torch.from_numpy(d_obj >= half).float()[:, None]

    m = _metrics(scene, no_object)
    # only the object's foot is kept: it stands on the floor, whose shell lies within the band
    assert m["surface_kept_object"] < 0.2
    assert 0.5 < m["surface_kept"] < 1.0  # the room is kept; the object's share of the seen surface is lost


def test_the_mesh_lands_in_the_model_frame(scene):
    """In the model's frame the object is in every training frustum, and the depth maps ray-cast from the mapped
    mesh equal the z-depth files the scene generator rendered (``depths/*.npy``, world units), scaled."""
    truth, cams = scene["truth"], scene["train"].cameras
    centre = torch.from_numpy(truth.object_mesh.bounds.mean(axis=0)).float()
    frustums = F.FrustumCameras.from_cameras(cams)
    assert int(F.frustum_visibility_counts(centre[None], frustums)[0]) == len(cams)
    depths = F.truth_depth_maps(truth.mesh, cams[:3])
    for k, ours in enumerate(depths):
        rendered = np.load(scene["root"] / "depths" / f"{scene['train'].image_filenames[k].stem}.npy")
        assert ours.shape == rendered.shape
        assert float((ours > 0).float().mean()) > 0.5
        assert np.abs(ours.numpy() - rendered * truth.scale).max() < 1e-4


def test_a_scene_without_a_manifest_is_a_clear_error(tmp_path):
    from prob3d_plugins.common.errors import DataError

    with pytest.raises(DataError, match="prob3d_scene.json"):
        F.scene_meshes(Path(tmp_path))
