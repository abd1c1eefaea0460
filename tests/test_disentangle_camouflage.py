"""Camouflage against any background (issue 34): the objectives of eqs 6.4 and 6.6-6.8 compare the renders *as shown*,
with the evaluation background colour blended behind what is transparent, so an object in front of empty space takes
the background colour (white here) instead of going dark; and the two-part camouflage score (colour match, shape
kept) on the analytic scene of ``test_disentangled_edits.py``, where every number has an exact value."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from nerfstudio.model_components.renderers import DepthRenderer
from test_disentangled_edits import GREY, AnalyticScene, _grid, _inside

from prob3d_plugins.disentangle import tasks as T
from prob3d_plugins.disentangle.model import DisentangledModel

AABB = torch.tensor([[-1.0, -1.0, -2.5], [1.0, 1.0, 2.5]])


class HalfWallScene(AnalyticScene):
    """The red sphere in front of a wall that covers only the left half (x < 0): on the right there is nothing
    behind the sphere, so the background volume is empty there and removal shows the evaluation background colour."""

    def wall(self, p: torch.Tensor) -> torch.Tensor:
        return super().wall(p) * (p[..., :1] < 0).float()


def _shell(scene: AnalyticScene, background: str) -> DisentangledModel:
    """A DisentangledModel shell over the analytic scene with everything ``tasks.camouflage`` reads of a model."""
    model = DisentangledModel.__new__(DisentangledModel)
    torch.nn.Module.__init__(model)
    model.scene = scene
    model.bg_field = torch.nn.Identity()  # only checked for presence
    model.config = SimpleNamespace(eval_background_color=background)
    model.renderer_depth = DepthRenderer(method="expected")
    model.sample = scene.sample  # type: ignore[method-assign]
    model.volumes = scene.volumes  # type: ignore[method-assign]
    model.proposal_density_fns = scene.proposal_density_fns  # type: ignore[method-assign]
    model.collider = lambda rays: rays  # type: ignore[method-assign]
    model.scene_box = SimpleNamespace(aabb=AABB)
    model.device_indicator_param = torch.nn.Parameter(torch.empty(0))
    return model


@pytest.fixture(scope="module")
def fitted(one_torch_thread):
    """Camouflage fitted through ``tasks.camouflage`` on the half-wall scene, for a white and a black evaluation
    background (its random rays replaced by a fixed grid of rays along +z)."""
    rays, xs, ys = _grid(24, 24)
    saved = T.random_rays
    T.random_rays = lambda cams, n, gen, device: rays  # type: ignore[assignment]
    try:
        out = {}
        for colour in ("white", "black"):
            torch.manual_seed(0)
            model = _shell(HalfWallScene(), colour)
            out[colour] = (model, T.camouflage(model, None, steps=200, num_rays=len(rays), lr=3e-2, progress=False))
    finally:
        T.random_rays = saved  # type: ignore[assignment]
    return {"rays": rays, "xs": xs, "ys": ys, "runs": out}


@pytest.mark.parametrize("colour, value", [("white", 1.0), ("black", 0.0)])
def test_camouflage_in_front_of_empty_space_takes_the_background_colour(fitted, colour, value):
    rays, xs, ys = fitted["rays"], fitted["xs"], fitted["ys"]
    model, result = fitted["runs"][colour]
    with torch.no_grad():
        camouflaged = result.renderer(rays)
        removed = T.removal_renderer(model)(rays)
        unedited = T.recombination_renderer(model)(rays)
    inside = _inside(xs, ys, r=0.15)
    sky, wall = inside & (xs > 0.05), inside & (xs < -0.05)
    assert int(sky.sum()) > 5 and int(wall.sum()) > 5
    # exact values of the scene: removal shows the evaluation background where nothing is behind the sphere, the
    # wall's grey where the wall is; the unedited scene shows the red sphere on both sides
    torch.testing.assert_close(removed["rgb"][sky], torch.full((int(sky.sum()), 3), value), atol=1e-4, rtol=0)
    torch.testing.assert_close(removed["rgb"][wall], torch.full((int(wall.sum()), 3), GREY), atol=0.02, rtol=0)
    assert float(unedited["rgb"][inside, 0].min()) > 0.9 and float(unedited["rgb"][inside, 1].max()) < 0.2
    # camouflage shows what removal shows, on both sides (before issue 34 it went black in front of the white sky)
    torch.testing.assert_close(camouflaged["rgb"][sky], removed["rgb"][sky], atol=0.05, rtol=0)
    torch.testing.assert_close(camouflaged["rgb"][wall], removed["rgb"][wall], atol=0.05, rtol=0)
    # with the object's shape kept: the foreground's weights are fixed, so its accumulation and depth are unchanged
    torch.testing.assert_close(camouflaged["accumulation"], unedited["accumulation"])
    torch.testing.assert_close(camouflaged["depth"], unedited["depth"])


def test_the_camouflage_score_tells_camouflage_from_removal_and_the_identity(fitted):
    """Colour match (in-mask PSNR against the background render) and shape kept (accumulation and depth against
    the unedited scene's on the object's pixels) for camouflage, removal and the identity. Removal matches the background exactly
    and keeps no shape; the identity keeps the shape and matches nothing; camouflage does both."""
    from prob3d_plugins.disentangle.edit_scores import camouflage_score

    rays, xs, ys = fitted["rays"], fitted["xs"], fitted["ys"]
    model, result = fitted["runs"]["white"]
    mask = _inside(xs, ys, r=0.2)
    with torch.no_grad():
        unedited = T.transform_renderer(model, T.Similarity.identity())(rays)
        background = T.removal_renderer(model)(rays)
        scores = {
            "camouflage": camouflage_score(result.renderer(rays), unedited, background["rgb"], mask),
            "removal": camouflage_score(background, unedited, background["rgb"], mask),
            "identity": camouflage_score(unedited, unedited, background["rgb"], mask),
        }
    assert scores["camouflage"]["object_pixels"] > 20
    assert scores["camouflage"]["colour_match"] > 25.0 and scores["camouflage"]["shape_kept"] > 0.95
    assert scores["identity"]["colour_match"] < 10.0 and scores["identity"]["shape_kept"] > 0.95
    assert scores["removal"]["colour_match"] > 60.0  # the background render itself
    assert scores["removal"]["shape_kept"] < 0.05 and scores["removal"]["depth_error"] > 0.1
    # in front of empty space removal keeps no accumulation, in front of the wall its depth is the wall's
    sky = mask & (xs > 0.05)
    removal_sky = camouflage_score(background, unedited, background["rgb"], sky)
    assert removal_sky["accumulation_kept"] < 0.05


def test_shape_kept_against_hand_made_values():
    from prob3d_plugins.disentangle.edit_scores import shape_kept

    acc_fg = torch.tensor([[1.0], [0.8], [0.2], [1.0]])  # picks the object's pixels: 1 and 2 (4 is off the mask)
    acc_ref = torch.tensor([[1.0], [0.8], [1.0], [1.0]])
    depth_ref = torch.tensor([[2.0], [2.0], [9.0], [4.0]])
    mask = torch.tensor([True, True, True, False])
    acc = torch.tensor([[1.0], [0.4], [1.0], [0.0]])
    depth = torch.tensor([[2.05], [2.0], [1.0], [1.0]])
    out = shape_kept(acc, depth, acc_ref, depth_ref, acc_fg, mask)
    assert out["object_pixels"] == 2
    assert out["shape_kept"] == pytest.approx(0.5)  # pixel 2 lost half its accumulation
    assert out["accumulation_kept"] == pytest.approx((1.0 + 0.5) / 2)
    assert out["depth_error"] == pytest.approx((0.025 + 0.0) / 2)
