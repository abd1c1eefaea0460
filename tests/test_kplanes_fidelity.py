"""Fidelity to the original K-Planes repository (sarafridov/K-Planes at commit 67f9cd1), checked against small
re-implementations of its formulas written here from its source (``plenoxels/runners/regularization.py``,
``plenoxels/models/kplane_field.py``, ``plenoxels/models/density_fields.py``), never against our own functions."""

from __future__ import annotations

import copy
import itertools
import math

import pytest
import torch
from nerfstudio.cameras.rays import Frustums, RaySamples
from nerfstudio.data.scene_box import SceneBox

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# --- the original regularisers (re-implemented from plenoxels/runners/regularization.py) -----------------------------
def orig_compute_plane_tv(t: torch.Tensor) -> torch.Tensor:
    _, _, h, w = t.shape
    h_tv = torch.square(t[..., 1:, :] - t[..., : h - 1, :]).mean()
    w_tv = torch.square(t[..., :, 1:] - t[..., :, : w - 1]).mean()
    return 2 * (h_tv + w_tv)


def orig_compute_plane_smoothness(t: torch.Tensor) -> torch.Tensor:
    first = t[..., 1:, :] - t[..., :-1, :]
    second = first[..., 1:, :] - first[..., :-1, :]
    return torch.square(second).mean()


def orig_plane_tv(multi_res_grids) -> torch.Tensor:
    total = 0.0
    for grids in multi_res_grids:
        spatial = [0, 1, 2] if len(grids) == 3 else [0, 1, 3]
        for i in spatial:
            total = total + orig_compute_plane_tv(grids[i])
        for grid in grids:
            total = total + orig_compute_plane_tv(grid)
    return total


def orig_time_smoothness(multi_res_grids) -> torch.Tensor:
    total = 0.0
    for grids in multi_res_grids:
        for i in [] if len(grids) == 3 else [2, 4, 5]:
            total = total + orig_compute_plane_smoothness(grids[i])
    return total


def orig_l1_time_planes(multi_res_grids) -> torch.Tensor:
    total = 0.0
    for grids in multi_res_grids:
        if len(grids) == 3:
            continue
        for i in [2, 4, 5]:
            total = total + torch.abs(1 - grids[i]).mean()
    return total


def original_grids(encoding) -> list[list[torch.Tensor]]:
    """Our encoding's planes as the original's ``field.grids``: per scale, one ``[1, C, res[b], res[a]]`` tensor per
    coordinate pair (a, b) in ``itertools.combinations`` order."""
    out = []
    for groups in encoding.scales:
        by_pair = {}
        for group in groups.values():
            for p, pair in enumerate(group.pairs):
                by_pair[pair] = group.planes[p : p + 1]
        out.append([by_pair[pair] for pair in itertools.combinations(range(encoding.dims), 2)])
    return out


def _model(method: str, times: int = 10):
    """The registered method's model (resolution shrunk: the normalisation does not depend on it), planes random."""
    from nerfstudio.configs.method_configs import all_methods

    cfg = copy.deepcopy(all_methods[method].pipeline.model)
    dims = 4 if cfg.dynamic else 3
    cfg.grid_base_resolution = (8, 8, 8, 6)[:dims]
    cfg.proposal_net_args_list = [dict(a, resolution=[8, 8, 8]) for a in cfg.proposal_net_args_list]
    meta = {"train_times": torch.linspace(0, 1, times)} if cfg.dynamic else {}
    model = cfg.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3])), num_train_data=4, metadata=meta)
    torch.manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.rand_like(p) * 2 - 0.5)
    return model


@pytest.mark.parametrize(
    ("method", "original"),
    [
        ("kplanes", "ORIGINAL_STATIC"),
        ("kplanes-dynamic", "ORIGINAL_DYNAMIC"),
        ("kplanes-appearance", "ORIGINAL_APPEARANCE"),
        # the CPU presets run 2 scales: their weights must equal the original sums over those 2
        ("kplanes-small", "ORIGINAL_STATIC"),
        ("kplanes-dynamic-small", "ORIGINAL_DYNAMIC"),
        ("kplanes-appearance-small", "ORIGINAL_APPEARANCE"),
        ("nerfbusters-kplanes-small", "ORIGINAL_STATIC"),
    ],
)
def test_converted_regulariser_weights_equal_the_original_sums(method, original):
    import prob3d_plugins.method_configs.kplanes as presets

    weights = getattr(presets, original)
    model = _model(method)
    ours = model.regularisers()
    coef = model.config.loss_coefficients
    field = original_grids(model.field.encoding)
    props = [original_grids(net.encoding)[0] for net in model.proposal_networks]
    reference = {
        "plane_tv": orig_plane_tv(field),
        "plane_tv_proposal_net": orig_plane_tv(props),
        "time_smoothness": orig_time_smoothness(field),
        "time_smoothness_proposal_net": orig_time_smoothness(props),
        "l1_time_planes": orig_l1_time_planes(field),
        "l1_time_planes_proposal_net": orig_l1_time_planes(props),
    }
    assert set(weights) <= set(coef)
    for name, w in weights.items():
        expected = w * float(reference[name])
        assert expected > 0, name
        assert coef[name] * float(ours[name]) == pytest.approx(expected, rel=1e-5), name


def test_appearance_tv_factor_is_48_and_proposal_factor_24():
    """The issue's numbers: Phototourism field TV x48 (4 scales x 12), proposal TV x24 (2 networks x 12)."""
    import prob3d_plugins.method_configs.kplanes as presets

    assert presets.APPEARANCE_LOSSES["plane_tv"] == pytest.approx(48 * 2e-4)
    assert presets.APPEARANCE_LOSSES["plane_tv_proposal_net"] == pytest.approx(24 * 2e-4)
    assert presets.STATIC_LOSSES["plane_tv_proposal_net"] == pytest.approx(24 * 1e-4)
    assert presets.DYNAMIC_LOSSES["time_smoothness_proposal_net"] == pytest.approx(6 * 1e-3)


# --- the original explicit decoder (re-implemented from plenoxels/models/kplane_field.py) ----------------------------
def _samples(n: int) -> RaySamples:
    g = torch.Generator().manual_seed(1)
    pos = torch.rand(n, 1, 3, generator=g) * 1.6 - 0.8
    d = torch.nn.functional.normalize(torch.randn(n, 1, 3, generator=g), dim=-1)
    z = torch.zeros(n, 1, 1)
    frustums = Frustums(origins=pos, directions=d, starts=z, ends=z + 1e-3, pixel_area=torch.ones(n, 1, 1))
    return RaySamples(frustums=frustums, camera_indices=torch.zeros(n, 1, 1, dtype=torch.long))


def test_explicit_decoder_matches_the_original_formula():
    from prob3d_plugins.kplanes.field import KPlanesField

    torch.manual_seed(0)
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    field = KPlanesField(aabb, 4, (8, 8, 8), 4, (1, 2), decoder="explicit", explicit_layers=1)
    samples = _samples(64)
    density, feats = field.get_density(samples)
    rgb = field.get_outputs(samples, feats)[FieldHeadNamesRGB()]

    # the original: features of the normalised points, density_activation = trunc_exp(x - 1) of a bias-free linear
    # map; colour basis = MLP(raw direction) -> [3, F]; rgb = sigmoid(sum_f feat_f * basis_cf)
    pts = (samples.frustums.get_positions() - aabb[0]) * (2.0 / (aabb[1] - aabb[0])) - 1.0
    f = field.encoding(pts.reshape(-1, 3))
    w_sigma = field.sigma_basis.weight  # [1, F]
    assert field.sigma_basis.bias is None
    expected_density = torch.exp(f @ w_sigma.T - 1.0)
    layers = [m for m in field.color_basis if isinstance(m, torch.nn.Linear)]
    assert layers[0].in_features == 3  # the raw direction, no SH encoding
    h = samples.frustums.directions.reshape(-1, 3)
    for i, layer in enumerate(layers):
        h = h @ layer.weight.T
        if i < len(layers) - 1:
            h = torch.relu(h)
    basis = h.view(-1, 3, f.shape[-1])
    expected_rgb = torch.sigmoid((f[:, None, :] * basis).sum(-1))
    assert torch.allclose(density.reshape(-1, 1), expected_density, rtol=1e-5, atol=1e-6)
    assert torch.allclose(rgb.reshape(-1, 3), expected_rgb, rtol=1e-5, atol=1e-6)


def FieldHeadNamesRGB():
    from nerfstudio.field_components.field_heads import FieldHeadNames

    return FieldHeadNames.RGB


@pytest.mark.parametrize("decoder", ["explicit", "hybrid"])
def test_proposal_networks_as_the_original(decoder):
    """density_fields.py: planes U(0.1, 0.15), 64-wide MLP with one hidden layer, activation None when the model is
    explicit (linear_decoder) and ReLU otherwise, density trunc_exp(x - 1)."""
    from prob3d_plugins.kplanes.field import KPlanesDensityField

    torch.manual_seed(0)
    net = KPlanesDensityField(torch.tensor([[-1.0] * 3, [1.0] * 3]), [8, 8, 8], 8, linear=decoder == "explicit")
    planes = net.encoding.space_planes()[0]
    assert float(planes.min()) >= 0.1 and float(planes.max()) <= 0.15
    x = torch.rand(32, 3) * 1.6 - 0.8
    f = net.encoding(x)
    w1, w2 = [m.weight for m in net.sigma_net if isinstance(m, torch.nn.Linear)]
    hidden = f @ w1.T
    if decoder == "hybrid":
        hidden = torch.relu(hidden)
    expected = torch.exp(hidden @ w2.T - 1.0)
    assert torch.allclose(net.density_at(x), expected, rtol=1e-5, atol=1e-7)


def test_model_builds_linear_proposals_for_the_explicit_decoder():
    from nerfstudio.configs.method_configs import all_methods

    for decoder, relus in (("explicit", 0), ("hybrid", 1)):
        cfg = copy.deepcopy(all_methods["kplanes-small"].pipeline.model)
        cfg.decoder = decoder
        model = cfg.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3])), num_train_data=2, metadata={})
        for net in model.proposal_networks:
            assert sum(isinstance(m, torch.nn.ReLU) for m in net.sigma_net) == relus


# --- the reference's scene boxes -----------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["kplanes", "kplanes-dynamic", "kplanes-dynamic-small"])
def test_synthetic_presets_use_the_reference_box(method, tmp_path):
    from nerfstudio.configs.method_configs import all_methods

    from prob3d_plugins.scripts.make_scene import main as make_scene

    data = tmp_path / "dyn"
    assert (
        make_scene(
            [
                "dynamic",
                "--output-dir",
                str(data),
                "--resolution",
                "16",
                "--num-train",
                "2",
                "--num-eval",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    parser_cfg = copy.deepcopy(all_methods[method].pipeline.datamanager.dataparser)
    parser_cfg.data = data
    outputs = parser_cfg.setup().get_dataparser_outputs("train")
    assert torch.allclose(outputs.scene_box.aabb, torch.tensor([[-1.3] * 3, [1.3] * 3]))
    assert outputs.alpha_color is None  # RGBA kept: random-background training, as the reference
    assert math.isclose(parser_cfg.scene_bound, 1.3)
