"""Edit sampling of a moved object (``transform --edit-sampling``) and the edit confined to the object's box
(``--confine``) on the analytic sphere-and-wall scene of ``test_disentangled_edits.py``, rendered through
``transform_renderer`` as the CLI does.

Edit sampling adds samples across the moved object's box and keeps the proposal samples of the scene as trained.
So pixels whose rays miss the moved box are exactly the render without it, and the wall behind the moved box keeps
its samples even when the box is loose and holds a slab of the wall (as a box found on a trained scene holds floor).
The edit sampling before (every proposal level saw ``max(density(p), density(T^-1 p))``, sample count fixed) moved
the wall's samples to the moved slab, so the wall behind it lost them.

Confined, only the foreground inside the object's box moves, and pixels whose rays cross neither the box nor the
moved box are the full render. Unconfined (as before), everything the full volume holds and the background does
not (a floater here) moves with the object."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from nerfstudio.model_components.renderers import DepthRenderer
from test_disentangled_edits import (
    GREY,
    RED,
    SPHERE_RADIUS,
    AnalyticScene,
    _grid,
    _inside,
    _sphere_box,
    _wall_colour_split,
)

from prob3d_plugins.disentangle.model import DisentangledModel
from prob3d_plugins.disentangle.tasks import (
    box_intervals,
    crosses_box,
    edited_ray_samples,
    sample_volumes,
    transform_renderer,
)
from prob3d_plugins.disentangle.volume_mixing import Similarity


def _as_model(scene: AnalyticScene) -> DisentangledModel:
    """A DisentangledModel shell that renders the analytic scene (what ``transform_renderer`` reads of a model)."""
    model = DisentangledModel.__new__(DisentangledModel)
    torch.nn.Module.__init__(model)
    model.scene = scene
    model.bg_field = torch.nn.Identity()  # only checked for presence
    model.config = SimpleNamespace(eval_background_color="black")
    model.renderer_depth = DepthRenderer(method="expected")
    model.sample = scene.sample  # type: ignore[method-assign]
    model.volumes = scene.volumes  # type: ignore[method-assign]
    model.proposal_density_fns = scene.proposal_density_fns  # type: ignore[method-assign]
    return model


def test_box_intervals_of_a_moved_box():
    box = torch.tensor([[-0.1, -0.1, -0.1], [0.1, 0.1, 0.1]])
    move = Similarity.from_params(translation=(0.5, 0.0, 0.0), rotation_deg=(0.0, 0.0, 45.0), scale=2.0)
    rays, xs, _ = _grid(1, 5, x0=0.0, x1=1.0, y0=0.0, y1=0.0)  # along +z from z = -2, at x = 0, .25, .5, .75, 1
    t_in, t_out = box_intervals(rays, move, box)
    hit = (t_out > t_in)[:, 0]
    # the moved box is 0.4 wide, turned 45 deg about z: it spans x in 0.5 -/+ 0.2 sqrt(2) and z in [-0.2, 0.2]
    assert hit.tolist() == [False, True, True, True, False]
    assert float(t_in[2]) == pytest.approx(1.8, abs=1e-5) and float(t_out[2]) == pytest.approx(2.2, abs=1e-5)


def _exact_move(xs, ys, centre=(0.6, 0.0), radius: float = SPHERE_RADIUS, rim: float = 0.03):
    """The exact image of the edit, by ray casting the edited scene itself (rays along +z, everything opaque): the
    moved sphere (red) where a ray meets it, else the split wall (light for x < 0, dark for x >= 0; the wall is back
    at the sphere's old place). Returns the image ``[N, 3]`` and the pixels farther than ``rim`` from the moved
    sphere's outline and from the wall's split (where a pixel's ray is not all one surface)."""
    d = ((xs - centre[0]) ** 2 + (ys - centre[1]) ** 2).sqrt()
    wall = _wall_colour_split(torch.stack([xs, ys, torch.ones_like(xs)], dim=-1))
    truth = torch.where((d < radius)[:, None], RED.expand(len(xs), 3), wall)
    clear = ((d - radius).abs() > rim) & (xs.abs() > rim)
    return truth, clear


@pytest.mark.parametrize("scale", [1.0, 1.5])
def test_the_moved_sphere_renders_as_the_exact_image_of_the_edit(scale):
    """Every pixel, through the moved box or not, against the exact image of the edited scene (the sphere moved in
    front of the split wall, the wall back at its old place), and the accumulation against the exact 1 (the wall is
    opaque). Without edit sampling the moved sphere has holes; with eq 6.3's signed composite it is not red."""
    scene = AnalyticScene(wall_colour=_wall_colour_split)
    model = _as_model(scene)
    move = Similarity.from_params(translation=(0.6, 0.0, 0.0), scale=scale)
    box = _sphere_box()
    rays, xs, ys = _grid(16, 32, x0=-0.4, x1=1.0, y0=-0.35, y1=0.35)
    with torch.no_grad():
        on = transform_renderer(model, move, bounds=box)(rays)
        off = transform_renderer(model, move, bounds=box, edit_sampling=False)(rays)
        signed = transform_renderer(model, move, composite="signed", bounds=box)(rays)
    truth, clear = _exact_move(xs, ys, radius=SPHERE_RADIUS * scale)
    hit = crosses_box(rays, move, box)
    assert 0 < int(hit.sum()) < len(hit) // 2 and int((clear & ~hit).sum()) > 100
    torch.testing.assert_close(on["rgb"][clear], truth[clear], atol=0.03, rtol=0)
    torch.testing.assert_close(on["accumulation"], torch.ones_like(on["accumulation"]), atol=0.02, rtol=0)
    new_place = clear & _inside(xs, ys, (0.6, 0.0), SPHERE_RADIUS * scale)
    assert float((signed["rgb"][new_place] - truth[new_place]).abs().max()) > 0.1  # a wrong composite fails
    # the moved sphere is whole with edit sampling and full of holes without it
    new_mask = _inside(xs, ys, (0.6, 0.0), 0.9 * SPHERE_RADIUS * scale)
    assert float(on["accumulation_foreground"][new_mask].min()) > 0.95
    assert float(off["accumulation_foreground"][new_mask].min()) < 0.5
    torch.testing.assert_close(on["rgb"][new_mask], RED.expand(int(new_mask.sum()), 3), atol=0.03, rtol=0)


def test_a_loose_box_does_not_take_the_samples_of_the_wall_behind_it():
    """The box also holds a slab of the wall (z up to 1.05); the sphere moves 0.6 towards the camera, so the moved
    slab floats at z <= 0.45 in front of the real wall. Where the moved sphere is not, the wall must render as
    without edit sampling (the foreground there is full - background = 0, so only the samples can differ)."""
    scene = AnalyticScene()
    model = _as_model(scene)
    move = Similarity.from_params(translation=(0.0, 0.0, -0.6))
    box = torch.tensor([[-0.3, -0.3, -0.3], [0.3, 0.3, 1.05]])
    rays, xs, ys = _grid(16, 16, x0=-0.5, x1=0.5, y0=-0.5, y1=0.5)
    with torch.no_grad():
        on = transform_renderer(model, move, bounds=box)(rays)
        off = transform_renderer(model, move, bounds=box, edit_sampling=False)(rays)
        samples = edited_ray_samples(model, rays, move, box, 32)
    t_in, t_out = box_intervals(rays, move, box)
    crossed = (t_out > t_in)[:, 0]
    wall_only = crossed & ~_inside(xs, ys, r=1.1 * SPHERE_RADIUS)
    assert int(wall_only.sum()) > 20
    assert float(off["accumulation"][wall_only].min()) > 0.99  # the wall, opaque, on the proposal samples
    torch.testing.assert_close(on["rgb"][wall_only], off["rgb"][wall_only], atol=1e-3, rtol=0)
    torch.testing.assert_close(on["accumulation"][wall_only], off["accumulation"][wall_only], atol=1e-3, rtol=0)
    # the samples were added, not moved: the proposal's 24 are still there, plus 32 + 1 edges across the box
    assert samples.frustums.starts.shape[-2] == 24 + 33
    assert float(on["accumulation_foreground"][_inside(xs, ys, r=0.8 * SPHERE_RADIUS)].min()) > 0.95


GREEN = torch.tensor([0.1, 0.8, 0.2])
FLOATER = (torch.tensor([-0.3, 0.3, 0.3]), 0.08)
"""A small green blob that only the full volume holds, away from the sphere (what a fitted full volume has and the
background volume does not: it is part of eq 6.2's foreground, not of the object)."""


class FloaterScene(AnalyticScene):
    """The analytic scene with :data:`FLOATER` in the full volume (and the proposal density) only."""

    def floater(self, p: torch.Tensor) -> torch.Tensor:
        centre, radius = FLOATER
        return ((p - centre.to(p)).norm(dim=-1, keepdim=True) < radius).float()

    def full_density(self, p: torch.Tensor) -> torch.Tensor:
        return (super().full_density(p) + 60.0 * self.floater(p)).clamp(max=60.0)

    def proposal_density(self, p: torch.Tensor) -> torch.Tensor:
        return super().proposal_density(p) + 20.0 * self.floater(p)

    def volumes(self, samples):
        full, background = super().volumes(samples)
        p = samples.frustums.get_positions()
        colours = torch.where(self.floater(p) > 0, GREEN.to(p), full.colours)
        return type(full)(samples.get_weights(self.full_density(p)), colours), background


def test_the_confined_edit_moves_the_object_and_leaves_the_rest_as_the_full_render():
    scene = FloaterScene()
    model = _as_model(scene)
    move = Similarity.from_params(translation=(0.6, 0.0, 0.0))
    box = _sphere_box()
    rays, xs, ys = _grid(20, 36, x0=-0.45, x1=1.0, y0=-0.35, y1=0.45)
    with torch.no_grad():
        confined = transform_renderer(model, move, bounds=box, confine=True)(rays)
        whole = transform_renderer(model, move, bounds=box, confine=False)(rays)
        full = sample_volumes(scene, rays).full.light.sum(dim=-2)
    untouched = ~(crosses_box(rays, move, box) | crosses_box(rays, Similarity.identity(), box))
    floater_here = _inside(xs, ys, (-0.3, 0.3), 0.05)
    floater_moved = _inside(xs, ys, (0.3, 0.3), 0.05)
    assert bool(untouched[floater_here].all()) and bool(untouched[floater_moved].all())
    # confined: every pixel against the exact image of the confined edit, by ray casting the edited scene (the
    # sphere moved, the wall back at its old place, the floater where it was and no copy of it)
    d_sphere = ((xs - 0.6) ** 2 + ys**2).sqrt()
    d_floater = ((xs + 0.3) ** 2 + (ys - 0.3) ** 2).sqrt()
    truth = torch.full((len(xs), 3), GREY)
    truth[d_floater < FLOATER[1]] = GREEN
    truth[d_sphere < SPHERE_RADIUS] = RED
    clear = ((d_sphere - SPHERE_RADIUS).abs() > 0.03) & ((d_floater - FLOATER[1]).abs() > 0.03)
    assert int((clear & untouched).sum()) > 100 and int((clear & ~untouched).sum()) > 100
    torch.testing.assert_close(confined["rgb"][clear], truth[clear], atol=0.03, rtol=0)
    torch.testing.assert_close(full[clear & untouched], truth[clear & untouched], atol=0.03, rtol=0)
    assert float(confined["accumulation_foreground"][untouched].abs().max()) == 0.0
    torch.testing.assert_close(
        confined["rgb"][floater_here], GREEN.expand(int(floater_here.sum()), 3), atol=0.03, rtol=0
    )
    # the whole foreground moved (before): the floater left its place with the sphere (its moved copy floats in
    # front of the wall where no sample of the unmoved scene sees it)
    left = (whole["rgb"][floater_here] - GREEN).abs().max(dim=-1).values
    assert float(left.min()) > 0.3
    # both move the sphere itself
    new_mask = _inside(xs, ys, (0.6, 0.0), 0.9 * SPHERE_RADIUS)
    for out in (confined, whole):
        torch.testing.assert_close(out["rgb"][new_mask], RED.expand(int(new_mask.sum()), 3), atol=0.03, rtol=0)
