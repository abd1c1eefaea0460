"""K-Planes components: encoding shapes, the product's selection property, regularisers on hand-made planes, field."""

from __future__ import annotations

import itertools

import pytest
import torch
from nerfstudio.cameras.rays import Frustums, RaySamples
from nerfstudio.field_components.field_heads import FieldHeadNames

from prob3d_plugins.kplanes.encoding import KPlanesEncoding
from prob3d_plugins.kplanes.field import KPlanesDensityField, KPlanesField
from prob3d_plugins.kplanes.losses import plane_tv, sparse_transients, time_smoothness


@pytest.mark.parametrize("resolution", [(8, 8, 8), (8, 8, 8, 5)])
def test_encoding_shapes_and_init(resolution):
    enc = KPlanesEncoding(resolution, num_components=4, multiscale=(1, 2))
    x = torch.rand(7, 3, len(resolution)) * 2 - 1
    assert enc(x).shape == (7, 3, 8)
    assert len(enc.space_planes()) == 2 and enc.space_planes()[1].shape == (3, 4, 16, 16)
    for planes in enc.space_planes():
        assert planes.min() >= 0.1 and planes.max() <= 0.5
    if len(resolution) == 4:
        # time resolution is single-scale; space-time planes are T x R and start at 1
        assert [p.shape for p in enc.time_planes()] == [(3, 4, 5, 8), (3, 4, 5, 16)]
        assert all(torch.all(p == 1) for p in enc.time_planes())
    else:
        assert enc.time_planes() == []


def _grid_point(i: int, n: int) -> float:
    return -1 + 2 * i / (n - 1)  # align_corners=True: grid vertex i of n


@pytest.mark.parametrize("reduce", ["product", "sum"])
def test_selection_property(reduce):
    """One active entry per plane selects one point under the product; the sum lights up lines."""
    n = 5
    enc = KPlanesEncoding((n, n, n), num_components=1, multiscale=(1,), reduce=reduce)
    target = (2, 3, 1)
    with torch.no_grad():
        planes = enc.space_planes()[0]
        planes.zero_()
        for p, (a, b) in enumerate(enc.space_pairs):  # plane (a, b): W indexes axis a, H axis b
            planes[p, 0, target[b], target[a]] = 1.0
    pts = torch.tensor(
        [[_grid_point(i, n), _grid_point(j, n), _grid_point(k, n)] for i, j, k in itertools.product(range(n), repeat=3)]
    )
    vals = enc(pts)[:, 0].reshape(n, n, n).detach()
    active = vals > 1e-6
    if reduce == "product":
        assert active.sum() == 1 and active[target]
    else:
        assert active[target] and float(vals[target]) == pytest.approx(3.0)
        # the whole line through the target along z is lit (two of three planes still match)
        assert torch.all(vals[target[0], target[1], :] >= 1.0)
        assert active.sum() > 3 * n - 3


def test_static_only_equals_full_when_time_planes_are_one():
    enc = KPlanesEncoding((8, 8, 8, 6), num_components=4, multiscale=(1, 2))
    x = torch.rand(50, 4) * 2 - 1
    torch.testing.assert_close(enc(x, static_only=True), enc(x))
    with torch.no_grad():
        enc.time_planes()[0][0, :, 2] = 3.0
    assert not torch.allclose(enc(x, static_only=True), enc(x))


def test_plane_tv_by_hand():
    space = torch.tensor([[0.0, 1.0], [2.0, 3.0]]).reshape(1, 1, 2, 2)
    # rows differ by 2 (mean square 4), columns by 1 (mean square 1)
    assert plane_tv([space]).item() == pytest.approx(5.0)
    # space-time planes of the same scale: the 2D form (time rows differ by 5: 25, space columns by 1: 1) at half
    # weight, as the original (which runs TV over the space planes and then over all planes)
    time = torch.tensor([[0.0, 1.0], [5.0, 6.0], [0.0, 1.0]]).reshape(1, 1, 3, 2)
    assert plane_tv([space], [time]).item() == pytest.approx(5.0 + 0.5 * 26.0)
    # averaged over scales
    assert plane_tv([space, 2 * space]).item() == pytest.approx((5.0 + 20.0) / 2)
    with pytest.raises(ValueError, match="1 scales of space planes but 2 of space-time planes"):
        plane_tv([space], [time, time])
    assert plane_tv([torch.ones(3, 2, 4, 4)]).item() == 0.0


def test_time_smoothness_by_hand():
    bent = torch.tensor([0.0, 1.0, 4.0]).reshape(1, 1, 3, 1)  # Laplacian 0 - 2 + 4 = 2, squared 4
    assert time_smoothness([bent]).item() == pytest.approx(4.0)
    linear = torch.tensor([0.0, 1.0, 2.0, 3.0]).reshape(1, 1, 4, 1)
    assert time_smoothness([linear]).item() == pytest.approx(0.0)


def test_sparse_transients_by_hand():
    assert sparse_transients([torch.ones(3, 2, 4, 5)]).item() == 0.0
    assert sparse_transients([torch.full((3, 2, 4, 5), 0.5)]).item() == pytest.approx(0.5)
    assert sparse_transients([torch.full((3, 2, 4, 5), 1.25), torch.ones(3, 2, 4, 5)]).item() == pytest.approx(0.125)


def _samples(n: int = 6, s: int = 5, times: bool = False, camera: int = 0) -> RaySamples:
    origins = torch.rand(n, s, 3) - 0.5
    dirs = torch.nn.functional.normalize(torch.randn(n, s, 3), dim=-1)
    frustums = Frustums(
        origins=origins,
        directions=dirs,
        starts=torch.zeros(n, s, 1),
        ends=torch.ones(n, s, 1) * 0.01,
        pixel_area=torch.ones(n, s, 1),
    )
    return RaySamples(
        frustums=frustums,
        camera_indices=torch.full((n, s, 1), camera, dtype=torch.long),
        deltas=torch.full((n, s, 1), 0.01),
        times=torch.rand(n, s, 1) if times else None,
    )


AABB = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


@pytest.mark.parametrize("decoder", ["explicit", "hybrid"])
@pytest.mark.parametrize("resolution", [(8, 8, 8), (8, 8, 8, 4)])
def test_field_shapes(decoder, resolution):
    field = KPlanesField(
        AABB,
        num_images=3,
        resolution=resolution,
        num_components=4,
        multiscale=(1, 2),
        decoder=decoder,
        appearance_dim=2,
    )
    out = field(_samples(times=len(resolution) == 4))
    assert out[FieldHeadNames.RGB].shape == (6, 5, 3)
    assert out[FieldHeadNames.DENSITY].shape == (6, 5, 1)
    assert torch.all(out[FieldHeadNames.DENSITY] >= 0)
    assert torch.all((out[FieldHeadNames.RGB] >= 0) & (out[FieldHeadNames.RGB] <= 1))


def test_dynamic_residual_is_zero_with_unit_time_planes():
    field = KPlanesField(AABB, num_images=1, resolution=(8, 8, 8, 4), num_components=4, multiscale=(1,))
    samples = _samples(times=True)
    full = field(samples)
    static = field.forward_static(samples)
    torch.testing.assert_close(full[FieldHeadNames.RGB], static[FieldHeadNames.RGB])
    torch.testing.assert_close(full[FieldHeadNames.DENSITY], static[FieldHeadNames.DENSITY])


def test_dynamic_field_without_times_errors():
    field = KPlanesField(AABB, num_images=1, resolution=(8, 8, 8, 4), num_components=4, multiscale=(1,))
    with pytest.raises(ValueError, match="no times"):
        field(_samples(times=False))


def test_appearance_feeds_colour_only_and_mean_code_for_unseen(capsys):
    field = KPlanesField(AABB, num_images=2, resolution=(8, 8, 8), num_components=4, multiscale=(1,), appearance_dim=3)
    with torch.no_grad():
        field.appearance_embedding.weight.copy_(torch.tensor([[1.0, 0, 0], [0, 1.0, 0]]))
    torch.manual_seed(0)
    s0, s1 = _samples(camera=0), _samples(camera=1)
    s1.frustums = s0.frustums
    field.train()
    a, b = field(s0), field(s1)
    torch.testing.assert_close(a[FieldHeadNames.DENSITY], b[FieldHeadNames.DENSITY])  # geometry unchanged
    assert not torch.allclose(a[FieldHeadNames.RGB], b[FieldHeadNames.RGB])
    unseen = _samples(camera=7)
    unseen.frustums = s0.frustums
    for _ in range(2):
        field(unseen)
    assert capsys.readouterr().out.count("using the mean code") == 1
    torch.testing.assert_close(field.appearance(torch.tensor([7])), field.mean_appearance()[None])
    field.eval()
    torch.testing.assert_close(field.appearance(torch.tensor([0, 1])), field.mean_appearance().expand(2, 3))


def test_density_field_uses_times():
    net = KPlanesDensityField(AABB, resolution=(8, 8, 8, 4), num_components=4)
    with torch.no_grad():
        net.encoding.time_planes()[0].uniform_(0.5, 2.0)
    pos = torch.rand(10, 3) - 0.5
    d0 = net.density_fn(pos, torch.zeros(10, 1))
    d1 = net.density_fn(pos, torch.ones(10, 1))
    assert d0.shape == (10, 1) and not torch.allclose(d0, d1)
