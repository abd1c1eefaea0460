"""Frustum visibility counts on hand-made cameras, and the occlusion-aware option on a toy scene."""

from __future__ import annotations

import pytest
import torch

from prob3d_plugins.protocol.visibility import FrustumCameras, frustum_visibility_counts


def _two_cameras(depths=None) -> FrustumCameras:
    """A at the origin and B at x = 1, both looking along -z; 10x10 px, f = 10, principal point (5, 5)."""
    c2w = torch.eye(4)[None, :3].repeat(2, 1, 1)
    c2w[1, 0, 3] = 1.0
    return FrustumCameras.from_c2w(c2w, 10.0, 10.0, 5.0, 5.0, 10, 10, depths)


def test_two_camera_counts_known_by_hand():
    # (0,0,-5): u_A = 5, u_B = 10*(-1)/5+5 = 3 -> both.  (3,0,-5): u_A = 11 (out), u_B = 9 -> 1.
    # (-2,0,-5): u_A = 1, u_B = -1 (out) -> 1.  (0,3,-5): v = 5 - 10*3/5 = -1 (out) for both -> 0.
    # (0,0,5): behind both -> 0.  (0,-2.4,-5): v = 5 + 4.8 = 9.8 (inside the last row) -> 2.
    points = torch.tensor(
        [[0.0, 0, -5], [3, 0, -5], [-2, 0, -5], [0, 3, -5], [0, 0, 5], [0, -2.4, -5]], dtype=torch.float32
    )
    counts = frustum_visibility_counts(points, _two_cameras())
    assert counts.tolist() == [2, 1, 1, 0, 0, 2]
    assert counts.dtype == torch.int32


def test_occlusion_aware_counts_drop_behind_a_wall():
    # A saw a wall at z-depth 2 everywhere; B saw nothing (depth 0 occludes nothing).
    depths = [torch.full((10, 10), 2.0), torch.zeros(10, 10)]
    cams = _two_cameras(depths)
    points = torch.tensor([[0.0, 0, -5], [0.5, 0, -1.5], [0.5, 0, -2.0]])
    frustum = frustum_visibility_counts(points, cams)
    occl = frustum_visibility_counts(points, cams, occlusion=True)
    assert frustum.tolist() == [2, 2, 2]
    assert occl.tolist() == [1, 2, 2]  # behind A's wall, in front of it, on it
    assert torch.all(occl <= frustum)


def test_occlusion_needs_depths():
    with pytest.raises(ValueError, match="depth maps"):
        frustum_visibility_counts(torch.zeros(1, 3), _two_cameras(), occlusion=True)


def test_chunking_does_not_change_counts():
    gen = torch.Generator().manual_seed(0)
    c2w = torch.eye(4)[None, :3].repeat(7, 1, 1)
    c2w[:, :, 3] = torch.rand(7, 3, generator=gen) - 0.5
    cams = FrustumCameras.from_c2w(c2w, 8.0, 8.0, 6.0, 4.0, 12, 8)
    points = (torch.rand(1000, 3, generator=gen) - 0.5) * 6 - torch.tensor([0, 0, 3.0])
    big = frustum_visibility_counts(points, cams)
    small = frustum_visibility_counts(points.reshape(10, 100, 3), cams, point_chunk=37, camera_chunk=3)
    assert small.shape == (10, 100)
    assert torch.equal(big, small.reshape(-1))
    assert 0 < int(big.sum()) < 7 * 1000


def test_origins_and_shape_checks():
    cams = _two_cameras()
    assert torch.allclose(cams.origins, torch.tensor([[0.0, 0, 0], [1, 0, 0]]))
    with pytest.raises(ValueError, match="shape"):
        frustum_visibility_counts(torch.zeros(4, 2), cams)
    with pytest.raises(ValueError, match="depth map 1"):
        _two_cameras([torch.zeros(10, 10), torch.zeros(5, 5)])


def test_toy_scene_occlusion_aware_is_stricter(demo_protocol):
    """On a real toy scene: occlusion-aware counts never exceed frustum counts, and some pixels lose views."""
    from conftest import demo_evaluator

    frustum_eval, _ = demo_protocol
    occlusion_eval, _ = demo_evaluator(occlusion_aware_visibility=True)
    for index in range(2):
        frustum = frustum_eval.ground_truth(index)["visibility"]
        occl = occlusion_eval.ground_truth(index)["visibility"]
        assert torch.all(occl <= frustum)
        assert int((occl < frustum).sum()) > 0
        assert float((occl > 0).float().mean()) > 0.3  # surfaces the training arc saw stay visible
