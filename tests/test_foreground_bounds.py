"""``foreground_bounds``: the box of what the full volume holds and the background does not, on analytic volumes.

The two volumes are written down by hand (a floor that both hold with different densities, an object only the
full volume holds, one floater), so the expected box is known exactly; no training is involved.
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from nerfstudio.data.scene_box import SceneBox

from prob3d_plugins.disentangle.model import DisentangledModel
from prob3d_plugins.disentangle.tasks import ManipulationError, foreground_bounds

BOX = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
OBJECT = torch.tensor([[-0.2, 0.1, -0.7], [0.4, 0.5, -0.1]])  # an off-centre box standing on the floor
FLOOR_TOP = -0.75


def _inside(p: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    return ((p >= box[0]) & (p <= box[1])).all(dim=-1)


def _full(p: torch.Tensor) -> torch.Tensor:
    floor = (p[:, 2] < FLOOR_TOP).float() * 100.0
    obj = _inside(p, OBJECT).float() * 50.0
    floater = ((p - torch.tensor([0.8, -0.8, 0.8])).norm(dim=-1) < 0.03).float() * 50.0
    return (floor + obj + floater)[:, None]


def _background(p: torch.Tensor) -> torch.Tensor:
    return (p[:, 2] < FLOOR_TOP).float()[:, None] * 60.0  # the floor, 40 below the full volume's density


def _model(full, background) -> DisentangledModel:
    """A DisentangledModel shell holding only what ``foreground_bounds`` reads: scene box, device, two density fns."""
    model = DisentangledModel.__new__(DisentangledModel)
    torch.nn.Module.__init__(model)
    model.device_indicator_param = torch.nn.Parameter(torch.empty(0))
    model.scene_box = SceneBox(aabb=BOX.clone())
    model.field = SimpleNamespace(density_fn=full)
    model.bg_field = SimpleNamespace(density_fn=background)
    return model


def test_bounds_hold_the_object_and_leave_out_the_shared_floor_and_a_floater():
    resolution = 49
    cell = 2.0 / (resolution - 1)
    bounds = foreground_bounds(_model(_full, _background), resolution=resolution)
    assert bounds is not None and bounds.shape == (2, 3)
    # the object's box, widened by one cell on each side, to within one more grid cell
    assert torch.allclose(bounds, OBJECT + torch.tensor([[-cell], [cell]]), atol=cell + 1e-6), bounds
    assert float(bounds[0, 2]) > FLOOR_TOP  # the floor (held by both volumes) is not foreground
    assert float(bounds[1, 0]) < 0.6  # the floater at x = 0.8 is cut by the quantile


def test_a_floor_the_full_volume_holds_mostly_alone_counts_as_foreground():
    """The ``own`` rule is relative: a floor whose background density is below half the full one's is foreground."""
    bounds = foreground_bounds(_model(_full, lambda p: _background(p) / 3.0), resolution=33)
    assert bounds is not None and float(bounds[0, 2]) < FLOOR_TOP


def test_no_foreground_gives_none_and_a_plain_model_is_refused():
    assert foreground_bounds(_model(_background, _background), resolution=17) is None
    with pytest.raises(ManipulationError, match="background volume"):
        foreground_bounds(torch.nn.Linear(1, 1), resolution=8)  # type: ignore[arg-type]
