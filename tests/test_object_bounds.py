"""The object's box from its training masks (``disentangle/bounds.py``): the visual hull of analytic spheres seen by
pinhole cameras around them, with masks made by exact ray-sphere tests (no training, no renderer)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from nerfstudio.cameras.cameras import Cameras, CameraType

from prob3d_plugins.disentangle.bounds import mask_hull_bounds, other_masks, project_points, training_masks

AABB = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
SPHERES = {1: (torch.tensor([0.3, -0.2, 0.1]), 0.25), 2: (torch.tensor([-0.4, 0.35, -0.2]), 0.15)}


def _look_at(eye: torch.Tensor) -> torch.Tensor:
    """Camera-to-world ``[3, 4]`` looking at the origin (OpenGL axes: the camera looks along -z, y up)."""
    back = eye / eye.norm()
    right = torch.linalg.cross(torch.tensor([0.0, 0.0, 1.0]), back)
    right = right / right.norm()
    up = torch.linalg.cross(back, right)
    return torch.cat([torch.stack([right, up, back], dim=1), eye[:, None]], dim=1)


def _cameras(n: int = 12, size: int = 48) -> Cameras:
    poses = []
    for i in range(n):
        az, el = 2 * np.pi * i / n, (0.5 if i % 2 else -0.3)
        poses.append(
            _look_at(3.0 * torch.tensor([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]).float())
        )
    return Cameras(
        camera_to_worlds=torch.stack(poses).float(),
        fx=60.0,
        fy=60.0,
        cx=size / 2,
        cy=size / 2,
        width=size,
        height=size,
        camera_type=CameraType.PERSPECTIVE,
    )


def _masks(cameras: Cameras, centre: torch.Tensor, radius: float) -> list[np.ndarray]:
    """Exact masks: the pixels whose ray (through the pixel centre) meets the sphere."""
    out = []
    for i in range(len(cameras)):
        rays = cameras.generate_rays(camera_indices=i, keep_shape=True)
        oc = rays.origins - centre
        b = (oc * rays.directions).sum(dim=-1)
        disc = b**2 - ((oc * oc).sum(dim=-1) - radius**2)
        out.append(((disc > 0) & (-b > 0)).numpy())
    return out


def test_projection_inverts_nerfstudio_rays():
    cameras = _cameras(3)
    rays = cameras.generate_rays(camera_indices=1, keep_shape=True)
    points = (rays.origins + 2.5 * rays.directions).reshape(-1, 3)
    x, y, depth = project_points(cameras[1:2], points)
    cols, rows = torch.meshgrid(torch.arange(48.0), torch.arange(48.0), indexing="xy")
    torch.testing.assert_close(x[0], (cols + 0.5).reshape(-1), atol=1e-3, rtol=0)
    torch.testing.assert_close(y[0], (rows + 0.5).reshape(-1), atol=1e-3, rtol=0)
    assert bool((depth > 0).all())


def test_the_hull_box_holds_the_sphere_and_little_more():
    cameras = _cameras()
    centre, radius = SPHERES[1]
    resolution = 49
    cell = 2.0 / (resolution - 1)
    box = mask_hull_bounds(cameras, _masks(cameras, centre, radius), AABB, resolution=resolution)
    assert box is not None
    true = torch.stack([centre - radius, centre + radius])
    # it holds the sphere (the hull of exact masks is a superset; the grid may lose a part of a cell) ...
    assert bool((box[0] <= true[0] + 0.5 * cell).all()) and bool((box[1] >= true[1] - 0.5 * cell).all()), box
    # ... and is not much larger: 12 views all around carve it to within two cells and the outer cell added
    assert bool((box[0] >= true[0] - 3 * cell).all()) and bool((box[1] <= true[1] + 3 * cell).all()), box


def test_per_object_masks_give_each_object_its_own_box(tmp_path):
    from PIL import Image

    cameras = _cameras()
    sources = []
    for i, (one, two) in enumerate(zip(_masks(cameras, *SPHERES[1]), _masks(cameras, *SPHERES[2]), strict=True)):
        ids = np.zeros(one.shape, np.uint8)
        ids[one] = 1
        ids[two & ~one] = 2
        path = tmp_path / f"{i:03d}.png"
        Image.fromarray(ids).save(path)
        sources.append([(path, 1), (path, 2)])
    dataset = SimpleNamespace(metadata={"object_mask_sources": sources})
    for k, (centre, radius) in SPHERES.items():
        masks = training_masks(dataset, k)
        box = mask_hull_bounds(cameras, masks, AABB, resolution=41, occluders=other_masks(dataset, k))
        assert box is not None
        mid = box.mean(dim=0)
        assert float((mid - centre).abs().max()) < 0.1, (k, box)
        assert float((box[1] - box[0]).max()) < 2 * radius + 0.3, (k, box)
    with pytest.raises(ValueError, match="object 3 does not exist"):
        training_masks(dataset, 3)
    with pytest.raises(ValueError, match="2 masks for 12 cameras"):
        mask_hull_bounds(cameras, masks[:2], AABB)
