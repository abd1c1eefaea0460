"""The thesis' composition ablation for a moved object (Fig. 6.9 c1-c4): the alternatives to eq 6.3 against
hand-computed values, and against the exact image of the edit on the analytic scene, where only our occlusion
composite (the default for a move) gives it back."""

from __future__ import annotations

import pytest
import torch
from test_disentangled_edits import SPHERE_RADIUS, AnalyticScene, _grid, _sphere_box, _wall_colour_split
from test_edit_sampling import _as_model, _exact_move

from prob3d_plugins.disentangle.tasks import composition_alternative_renderer, transform_renderer
from prob3d_plugins.disentangle.volume_mixing import ALTERNATIVES, Similarity, Volume, composition_alternative


def test_alternatives_against_hand_computed_values():
    # one ray, two samples: background (0.5, 0.2) of grey 0.4 and 0.6; moved full (0.8, 0.1) of colours 1 and 0.3;
    # moved background (0.3, 0.4) of colours 0.2 and 0.5
    bg = Volume(torch.tensor([[[0.5], [0.2]]]), torch.tensor([[[0.4] * 3, [0.6] * 3]]))
    full = Volume(torch.tensor([[[0.8], [0.1]]]), torch.tensor([[[1.0] * 3, [0.3] * 3]]))
    bgm = Volume(torch.tensor([[[0.3], [0.4]]]), torch.tensor([[[0.2] * 3, [0.5] * 3]]))
    w_fg = [0.8 - 0.3, 0.1 - 0.4]
    c_fg = [(0.8 * 1.0 - 0.3 * 0.2) / w_fg[0], (0.1 * 0.3 - 0.4 * 0.5) / w_fg[1]]
    expected = {
        "c2-full-colour": 0.5 * 0.4 + 0.2 * 0.6 + w_fg[0] * 1.0 + w_fg[1] * 0.3,
        "c3-full-weights": 0.5 * 0.4 + 0.2 * 0.6 + 0.8 * c_fg[0] + 0.1 * c_fg[1],
        "c4-sum-product": (0.5 + w_fg[0]) * (0.4 + c_fg[0]) + (0.2 + w_fg[1]) * (0.6 + c_fg[1]),
    }
    for kind in ALTERNATIVES:
        light, _ = composition_alternative(bg, full, bgm, kind)
        assert float(light[0, 0]) == pytest.approx(expected[kind], abs=1e-6), kind
    with pytest.raises(ValueError, match="unknown composition alternative 'c5'"):
        composition_alternative(bg, full, bgm, "c5")  # type: ignore[arg-type]


def test_only_the_occlusion_composite_gives_back_the_exact_moved_sphere():
    scene = AnalyticScene(wall_colour=_wall_colour_split)
    model = _as_model(scene)
    move = Similarity.from_params(translation=(0.6, 0.0, 0.0))
    box = _sphere_box()
    rays, xs, ys = _grid(16, 32, x0=-0.4, x1=1.0, y0=-0.35, y1=0.35)
    truth, clear = _exact_move(xs, ys, radius=SPHERE_RADIUS)
    with torch.no_grad():
        ours = transform_renderer(model, move, bounds=box)(rays)["rgb"]
        errors = {
            kind: float(
                (composition_alternative_renderer(model, move, kind, box)(rays)["rgb"] - truth)[clear].abs().max()
            )
            for kind in ALTERNATIVES
        }
    assert float((ours - truth)[clear].abs().max()) < 0.03
    assert all(e > 0.1 for e in errors.values()), errors
