"""Disentanglement edits on an analytic scene (no training): a red sphere in front of a wall, with exact densities
and colours for the full and the background volumes, sampled by nerfstudio's own ProposalNetworkSampler.

These are the checks of issue 15: camouflage and semantic recolouring must change the object's own samples (and
nothing else), a moved object must keep its colour (occlusion composite), and a moved object must be sampled as
densely as in place."""

from __future__ import annotations

import pytest
import torch
from nerfstudio.cameras.rays import RayBundle, RaySamples
from nerfstudio.model_components.ray_samplers import ProposalNetworkSampler, UniformSampler

from prob3d_plugins.disentangle.edit_fields import ColourField
from prob3d_plugins.disentangle.tasks import (
    camouflage_objective,
    optimise,
    recoloured_outputs,
    sample_volumes,
    semantic_objective,
    transform_composite,
)
from prob3d_plugins.disentangle.volume_mixing import Similarity, Volume, default_composite, recoloured_light

RED = torch.tensor([1.0, 0.1, 0.1])
SPHERE_RADIUS = 0.2
WALL_Z = (1.0, 1.1)
DENSITY = 60.0


GREY = 0.2
"""The uniform wall's grey (away from the 0.5 a fresh colour field starts at)."""
WHITE = torch.ones(3)
"""The evaluation background colour (the wall is opaque on every ray here, so it is never seen)."""


def _wall_colour_uniform(p: torch.Tensor) -> torch.Tensor:
    return torch.full_like(p, GREY)


def _wall_colour_split(p: torch.Tensor) -> torch.Tensor:
    """Light on the left (x < 0), dark on the right."""
    light, dark = torch.tensor([0.9, 0.9, 0.85]), torch.tensor([0.1, 0.15, 0.3])
    return torch.where(p[..., :1] < 0, light.to(p), dark.to(p))


class AnalyticScene(torch.nn.Module):
    """Full volume: a red sphere (radius 0.2 at ``centre``) in front of a wall z in [1, 1.1]; background volume:
    the wall alone. Duck-types what the manipulations need of a DisentangledModel (``sample``, ``volumes``,
    ``proposal_density_fns``), with nerfstudio's ProposalNetworkSampler at the ``disentangled-nerf-small`` sample
    counts (64, 32 proposal samples, 24 final ones). Its proposal density is what the trained proposal networks
    learn from the interlevel loss on *both* volumes' weights: an envelope whose weights cover the sphere and the
    wall hidden behind it (a semi-transparent sphere, optical depth 0.8, in front of the wall)."""

    def __init__(self, centre=(0.0, 0.0, 0.0), wall_colour=_wall_colour_uniform):
        super().__init__()
        self.centre = torch.tensor(centre)
        self.wall_colour = wall_colour
        self.sampler = ProposalNetworkSampler(
            num_nerf_samples_per_ray=24,
            num_proposal_samples_per_ray=(64, 32),
            num_proposal_network_iterations=2,
            single_jitter=False,
            initial_sampler=UniformSampler(single_jitter=False),
        )
        self.sampler.eval()

    def sphere(self, p: torch.Tensor) -> torch.Tensor:
        return ((p - self.centre.to(p)).norm(dim=-1, keepdim=True) < SPHERE_RADIUS).float()

    def wall(self, p: torch.Tensor) -> torch.Tensor:
        return ((p[..., 2:] > WALL_Z[0]) & (p[..., 2:] < WALL_Z[1])).float()

    def full_density(self, p: torch.Tensor) -> torch.Tensor:
        return DENSITY * (self.sphere(p) + self.wall(p)).clamp(max=1.0)

    def proposal_density(self, p: torch.Tensor) -> torch.Tensor:
        return 2.0 * self.sphere(p) + 20.0 * self.wall(p)

    def proposal_density_fns(self, ray_bundle: RayBundle) -> list:
        return [self.proposal_density, self.proposal_density]

    def sample(self, ray_bundle: RayBundle, density_fns=None):
        fns = self.proposal_density_fns(ray_bundle) if density_fns is None else density_fns
        return self.sampler(ray_bundle, density_fns=fns)

    def volumes(self, samples: RaySamples):
        p = samples.frustums.get_positions()
        in_sphere = self.sphere(p) > 0
        colours = torch.where(in_sphere, RED.to(p), self.wall_colour(p))
        full = Volume(samples.get_weights(self.full_density(p)), colours)
        background = Volume(samples.get_weights(DENSITY * self.wall(p)), self.wall_colour(p))
        return full, background


def _rays(xs: torch.Tensor, ys: torch.Tensor) -> RayBundle:
    """Rays along +z from z = -2 through (x, y), near 0, far 4."""
    n = len(xs)
    origins = torch.stack([xs, ys, torch.full_like(xs, -2.0)], dim=-1)
    return RayBundle(
        origins=origins,
        directions=torch.tensor([[0.0, 0.0, 1.0]]).repeat(n, 1),
        pixel_area=torch.full((n, 1), 1e-4),
        camera_indices=torch.zeros(n, 1, dtype=torch.long),
        nears=torch.zeros(n, 1),
        fars=torch.full((n, 1), 4.0),
    )


def _grid(h: int = 16, w: int = 16, x0: float = -0.5, x1: float = 0.5, y0: float = -0.5, y1: float = 0.5):
    ys, xs = torch.meshgrid(torch.linspace(y0, y1, h), torch.linspace(x0, x1, w), indexing="ij")
    return _rays(xs.reshape(-1), ys.reshape(-1)), xs.reshape(-1), ys.reshape(-1)


def _inside(xs, ys, centre=(0.0, 0.0), r: float = SPHERE_RADIUS) -> torch.Tensor:
    return (xs - centre[0]) ** 2 + (ys - centre[1]) ** 2 < r**2


AABB = torch.tensor([[-1.0, -1.0, -2.5], [1.0, 1.0, 2.5]])


def _sphere_box(centre=(0.0, 0.0, 0.0)) -> torch.Tensor:
    """The sphere's axis-aligned box (the object's bounds that edit sampling needs)."""
    c = torch.tensor(centre)
    return torch.stack([c - SPHERE_RADIUS, c + SPHERE_RADIUS])


def test_recoloured_light_keeps_the_hidden_background_cancellation():
    scene = AnalyticScene()
    rays, xs, ys = _grid(8, 8)
    sv = sample_volumes(scene, rays)
    hidden = sv.foreground.weights.clamp(max=0.0).sum(dim=-2)  # the wall hidden behind the sphere
    assert float(hidden.min()) < -0.9
    own = torch.where(sv.foreground.weights.abs() > 1e-6, sv.foreground.light / sv.foreground.weights, RED)
    torch.testing.assert_close(recoloured_light(sv.foreground, own), sv.foreground.light)
    # a green object in place: the composite shows green where the sphere is, the wall elsewhere
    green = torch.tensor([0.1, 0.9, 0.1]).expand_as(sv.full.colours)
    comp = (sv.background.light + recoloured_light(sv.foreground, green)).sum(dim=-2)
    inside = _inside(xs, ys, r=0.15)
    torch.testing.assert_close(comp[inside], green[inside, 0], atol=0.02, rtol=0)


def test_camouflage_turns_the_sphere_into_the_wall():
    torch.manual_seed(0)
    scene = AnalyticScene()
    rays, xs, ys = _grid(16, 16)
    sv = sample_volumes(scene, rays)
    colours = ColourField(AABB)
    losses = optimise(colours, lambda step: camouflage_objective(colours, sv, WHITE), steps=150, lr=3e-2)
    assert losses[-1] < 1e-3 < losses[0]
    with torch.no_grad():
        out = recoloured_outputs(colours, sv)
        wall_render = sv.background.light.sum(dim=-2)
        # the sphere's own samples (positive foreground weight) took the wall's colour
        obj = sv.foreground.weights[..., 0] > 0.05
        positions = sv.ray_samples.frustums.get_positions()
        assert int(obj.sum()) > 20
        torch.testing.assert_close(colours(positions)[obj], torch.full_like(positions[obj], GREY), atol=0.05, rtol=0)
    # the composite equals the wall render, inside the sphere's mask too
    inside = _inside(xs, ys)
    assert int(inside.sum()) > 10
    torch.testing.assert_close(out["rgb"], wall_render, atol=0.03, rtol=0)
    # the foreground output shows the edit: the object is now grey, not red
    assert float((out["rgb_foreground"][_inside(xs, ys, r=0.15)] - GREY).abs().max()) < 0.06


def _greenness_encoder(images: torch.Tensor) -> torch.Tensor:
    """A stand-in image encoder: the mean colour, so sim(image, (0, 1, 0)) grows as the image gets greener."""
    return images.mean(dim=(2, 3))


def test_semantic_edit_changes_the_object_and_not_the_background():
    torch.manual_seed(0)
    scene = AnalyticScene()
    h = w = 16
    rays, xs, ys = _grid(h, w)
    sv = sample_volumes(scene, rays)
    colours = ColourField(AABB)
    with torch.no_grad():
        before = recoloured_outputs(colours, sv)
    text = torch.tensor([[0.0, 1.0, 0.0]])
    optimise(
        colours,
        lambda step: semantic_objective(colours, sv, (h, w), _greenness_encoder, text, WHITE)["total"],
        steps=60,
        lr=3e-2,
    )
    with torch.no_grad():
        after = recoloured_outputs(colours, sv)
        wall_render = sv.background.light.sum(dim=-2)
    inside, outside = _inside(xs, ys, r=0.15), ~_inside(xs, ys, r=0.25)
    # foreground pixels changed, towards the target (greener), in the composite and in the foreground output
    assert float((after["rgb"][inside] - before["rgb"][inside]).abs().mean()) > 0.1
    assert float(after["rgb"][inside, 1].mean()) > float(before["rgb"][inside, 1].mean()) + 0.1
    assert float((after["rgb_foreground"][inside] - before["rgb_foreground"][inside]).abs().mean()) > 0.1
    # background pixels unchanged: exactly the background render
    torch.testing.assert_close(after["rgb"][outside], wall_render[outside], atol=1e-5, rtol=0)
    torch.testing.assert_close(after["rgb"][outside], before["rgb"][outside], atol=1e-5, rtol=0)


def test_moved_red_object_keeps_its_colour_in_front_of_another_wall():
    scene = AnalyticScene(centre=(-0.35, 0.0, 0.0), wall_colour=_wall_colour_split)  # in front of the light half
    move = Similarity.from_params(translation=(0.7, 0.0, 0.0))  # to the front of the dark half
    assert default_composite(move) == "occlusion"
    box = _sphere_box((-0.35, 0.0, 0.0))
    rays, xs, ys = _grid(12, 24, x0=-0.7, x1=0.7, y0=-0.3, y1=0.3)
    with torch.no_grad():
        occ = transform_composite(scene, rays, move, bounds=box)
        signed = transform_composite(scene, rays, move, composite="signed", bounds=box, confine=False)
        wall = sample_volumes(scene, rays).background.light.sum(dim=-2)
    new_place, old_place = _inside(xs, ys, (0.35, 0.0), 0.15), _inside(xs, ys, (-0.35, 0.0), 0.15)
    assert occ["composite"] == "occlusion"
    torch.testing.assert_close(occ["rgb"][new_place], RED.expand(int(new_place.sum()), 3), atol=0.03, rtol=0)
    torch.testing.assert_close(occ["rgb"][old_place], wall[old_place], atol=0.03, rtol=0)  # the wall is back
    # eq 6.3 as written adds the dark wall and removes the light one: no longer red
    assert float((signed["rgb"][new_place] - RED).abs().max()) > 0.3


def test_identity_with_the_occlusion_composite_gives_back_the_full_render():
    scene = AnalyticScene()
    rays, xs, ys = _grid(16, 16)
    ident = Similarity.from_params()
    assert default_composite(ident) == "signed"
    with torch.no_grad():
        sv = sample_volumes(scene, rays)
        full = sv.full.light.sum(dim=-2)
        occ = transform_composite(scene, rays, ident, composite="occlusion")
        signed = transform_composite(scene, rays, ident)
    torch.testing.assert_close(signed["rgb"], full, atol=1e-5, rtol=0)
    torch.testing.assert_close(occ["rgb"], full, atol=1e-3, rtol=0)
    torch.testing.assert_close(occ["weights"].sum(dim=-2), sv.full.weights.sum(dim=-2), atol=1e-3, rtol=0)


@pytest.mark.parametrize("scale", [1.0, 1.5])
def test_moved_object_is_sampled_as_densely_as_in_place(scale):
    """The sphere moved 0.6 to the side (into free space in front of the wall): with the edited proposal densities
    its accumulation inside its new mask matches the in-place one; with the unmoved scene's samples it has holes."""
    scene = AnalyticScene()
    move = Similarity.from_params(translation=(0.6, 0.0, 0.0), scale=scale)
    bounds = _sphere_box()
    rays, xs, ys = _grid(16, 32, x0=-0.4, x1=1.0, y0=-0.35, y1=0.35)
    with torch.no_grad():
        in_place = transform_composite(scene, rays, Similarity.from_params())
        edited = transform_composite(scene, rays, move, bounds=bounds)
        plain = transform_composite(scene, rays, move, bounds=bounds, edit_sampling=False)
    new_mask = _inside(xs, ys, (0.6, 0.0), 0.9 * SPHERE_RADIUS * scale)
    old_mask = _inside(xs, ys, (0.0, 0.0), 0.9 * SPHERE_RADIUS)

    def fg_acc(res) -> torch.Tensor:
        return res["foreground"].positive_weights.sum(dim=-2)[..., 0]

    acc_in_place = fg_acc(in_place)[old_mask]
    acc_edited = fg_acc(edited)[new_mask]
    acc_plain = fg_acc(plain)[new_mask]
    assert float(acc_in_place.min()) > 0.95
    assert float(acc_edited.min()) >= float(acc_in_place.min()) - 0.02  # no more holes than in place
    assert float(acc_plain.min()) < 0.5  # the unmoved scene's samples miss it
    torch.testing.assert_close(edited["rgb"][new_mask], RED.expand(int(new_mask.sum()), 3), atol=0.03, rtol=0)
