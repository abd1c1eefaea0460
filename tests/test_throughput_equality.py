"""Issue 31's fast paths compute what the code they replaced computed: values and gradients to float tolerance.

Each comparison is also shown to fail on a deliberately wrong fast path (planes in another order, a ReLU left out),
so a tolerance that hid a real difference would be noticed.
"""

from __future__ import annotations

import os

import pytest
import torch
from nerfstudio.cameras.rays import Frustums, RaySamples
from nerfstudio.field_components.field_heads import FieldHeadNames

from prob3d_plugins.common import cpu_tuning
from prob3d_plugins.common.optimizers import FastAdamOptimizerConfig
from prob3d_plugins.common.step_profile import _attribute, share_of
from prob3d_plugins.kplanes import encoding as enc_mod
from prob3d_plugins.kplanes import field as field_mod
from prob3d_plugins.kplanes.encoding import KPlanesEncoding, PlaneGroup, _reference_plane_features
from prob3d_plugins.kplanes.field import KPlanesDensityField, KPlanesField, kplanes_inputs

RTOL, ATOL = 1e-5, 1e-6


@pytest.fixture(autouse=True)
def fast_path_restored():
    yield
    enc_mod.set_fast_path(True)


def _close(a: torch.Tensor, b: torch.Tensor) -> bool:
    return torch.allclose(a, b, rtol=RTOL, atol=ATOL)


# --- plane sampling: one batched grid_sample per group vs one call per plane ---------------------------------------
@pytest.mark.parametrize("dims", [3, 4])
def test_batched_plane_sampling_equals_one_call_per_plane(dims: int) -> None:
    torch.manual_seed(0)
    res = (16, 12, 20, 7)[:dims] if dims == 4 else (16, 16, 16)
    encoding = KPlanesEncoding((16, 16, 16, 7)[:dims] if dims == 4 else res, num_components=5, multiscale=(1, 2))
    for groups in encoding.scales:
        for group in groups.values():
            with torch.no_grad():
                group.planes.uniform_(-1.0, 1.0)  # distinct values on every plane (time planes start at 1)
            x = (torch.rand(300, dims) * 2.2 - 1.1).requires_grad_()  # some outside [-1, 1]: border padding
            fast = group(x)
            ref = _reference_plane_features(group.planes, group.pairs, x)
            assert fast.shape == ref.shape == (len(group.pairs), 5, 300)
            assert _close(fast, ref)
            w = torch.randn_like(fast)
            g_fast = torch.autograd.grad((fast * w).sum(), (group.planes, x))
            g_ref = torch.autograd.grad((ref * w).sum(), (group.planes, x))
            for a, b in zip(g_fast, g_ref, strict=True):
                assert _close(a, b)
            # the comparison sees a wrong plane order
            wrong = _reference_plane_features(group.planes, group.pairs[::-1], x)
            assert not _close(fast, wrong)


def test_reference_plane_sampling_is_bilinear_on_the_named_axes() -> None:
    """An independent check of the reference itself: a plane that is linear in its W axis returns that coordinate."""
    h, w = 9, 17
    ramp = torch.linspace(-1.0, 1.0, w).expand(h, w)  # value = the W coordinate (align_corners=True)
    group = PlaneGroup([(0, 2)], (h, w), 1, "uniform")
    with torch.no_grad():
        group.planes.copy_(ramp[None, None])
    x = torch.rand(50, 3) * 2 - 1
    assert torch.allclose(group(x)[0, 0], x[:, 0], atol=1e-5)
    assert torch.allclose(_reference_plane_features(group.planes, group.pairs, x)[0, 0], x[:, 0], atol=1e-5)


# --- the field: fast path vs the code before issue 31 --------------------------------------------------------------
def _samples(n_rays: int = 32, n_samples: int = 8, times: bool = False) -> RaySamples:
    g = torch.Generator().manual_seed(1)
    origins = (torch.rand(n_rays, 1, 3, generator=g) - 0.5).expand(n_rays, n_samples, 3)
    directions = torch.nn.functional.normalize(torch.randn(n_rays, 1, 3, generator=g), dim=-1)
    directions = directions.expand(n_rays, n_samples, 3)
    starts = torch.rand(n_rays, n_samples, 1, generator=g) * 2.0
    frustums = Frustums(origins, directions, starts, starts + 0.05, torch.ones(n_rays, n_samples, 1))
    t = torch.rand(n_rays, 1, 1, generator=g).expand(n_rays, n_samples, 1) if times else None
    cams = torch.zeros(n_rays, n_samples, 1, dtype=torch.long)
    return RaySamples(frustums=frustums, camera_indices=cams, times=t)


def _field_outputs(field: torch.nn.Module, samples: RaySamples) -> tuple[torch.Tensor, list[torch.Tensor]]:
    field.zero_grad()
    out = field(samples)
    value = torch.cat([out[FieldHeadNames.DENSITY], out[FieldHeadNames.RGB]], dim=-1)
    w = torch.linspace(-1.0, 1.0, value.numel()).reshape(value.shape)
    (value * w).sum().backward()
    return value.detach(), [p.grad.clone() for p in field.parameters() if p.grad is not None]


def _paths_agree(field: torch.nn.Module, samples: RaySamples) -> bool:
    enc_mod.set_fast_path(False)
    v_old, g_old = _field_outputs(field, samples)
    enc_mod.set_fast_path(True)
    v_new, g_new = _field_outputs(field, samples)
    return (
        len(g_old) == len(g_new) > 0
        and _close(v_old, v_new)
        and all(_close(a, b) for a, b in zip(g_old, g_new, strict=True))
    )


@pytest.mark.parametrize("decoder", ["hybrid", "explicit"])
@pytest.mark.parametrize("dynamic", [False, True])
def test_field_fast_path_gives_the_old_values_and_gradients(decoder: str, dynamic: bool) -> None:
    torch.manual_seed(0)
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    res = (16, 16, 16, 5) if dynamic else (16, 16, 16)
    field = KPlanesField(aabb, num_images=2, resolution=res, num_components=8, multiscale=(1, 2), decoder=decoder)
    samples = _samples(times=dynamic)
    assert _paths_agree(field, samples)


def test_field_comparison_fails_on_a_wrong_fast_path(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    field = KPlanesField(aabb, num_images=2, resolution=(16, 16, 16), num_components=8, multiscale=(1, 2))
    monkeypatch.setattr(field_mod.torch, "relu_", lambda x: x)  # a fast path that forgot its ReLUs
    assert not _paths_agree(field, _samples())


def test_proposal_field_fast_path_gives_the_old_values_and_gradients() -> None:
    torch.manual_seed(0)
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    net = KPlanesDensityField(aabb, resolution=(16, 16, 16), num_components=4)
    pos = torch.rand(400, 3) * 2.4 - 1.2
    results = []
    for fast in (False, True):
        enc_mod.set_fast_path(fast)
        net.zero_grad()
        d = net.density_at(pos)
        d.sum().backward()
        results.append((d.detach(), [p.grad.clone() for p in net.parameters()]))
    (d0, g0), (d1, g1) = results
    assert _close(d0, d1) and all(_close(a, b) for a, b in zip(g0, g1, strict=True))


def test_inside_mask_is_the_same_test() -> None:
    x = torch.tensor(
        [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.5, 0.2], [0.99, -0.99, 0.999], [float("nan"), 0.0, 0.0]]
    )
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    masks = []
    for fast in (False, True):
        enc_mod.set_fast_path(fast)
        masks.append(kplanes_inputs(x, None, aabb, None, 3)[1])
    assert torch.equal(masks[0], masks[1])
    assert masks[1].squeeze(-1).tolist() == [True, False, False, True, False]


def test_mlp_fast_path_leaves_the_input_alone() -> None:
    mlp = field_mod.decoder_mlp(4, 3, 8, 2)
    x = torch.randn(10, 4)
    before = x.clone()
    mlp(x)
    assert torch.equal(x, before)


# --- optimiser, allocator, profile grouping ------------------------------------------------------------------------
def test_fused_adam_follows_the_default_adam() -> None:
    torch.manual_seed(0)
    start = [torch.randn(7, 5), torch.randn(11)]
    finals = []
    for config in (
        FastAdamOptimizerConfig(lr=1e-2, eps=1e-12),
        FastAdamOptimizerConfig(lr=1e-2, eps=1e-12, fused=True),
    ):
        params = [torch.nn.Parameter(p.clone()) for p in start]
        opt = config.setup(params)
        for step in range(5):
            opt.zero_grad()
            sum(((p - step) ** 2).sum() for p in params).backward()
            opt.step()
        finals.append([p.detach() for p in params])
    assert all(_close(a, b) for a, b in zip(*finals, strict=True))
    assert not _close(finals[0][0], start[0])  # it did move


def test_allocator_tuning_can_be_turned_off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cpu_tuning, "_applied", False)
    monkeypatch.setenv("PROB3D_CPU_TUNING", "0")
    assert cpu_tuning.keep_freed_memory() is False
    monkeypatch.delenv("PROB3D_CPU_TUNING")
    for key in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_"):
        monkeypatch.delenv(key, raising=False)
    applied = cpu_tuning.keep_freed_memory()
    assert applied == (os.uname().sysname == "Linux" and cpu_tuning._applied)


def test_profile_attributes_backward_ops_to_their_forward_label() -> None:
    from torch.profiler import profile

    w = torch.randn(64, 64, requires_grad=True)
    x = torch.randn(256, 64)
    with profile() as prof:
        with torch.autograd.profiler.record_function("#field:mlp"):
            h = x @ w
        with torch.autograd.profiler.record_function("#losses"):
            loss = (h**2).mean()
        loss.backward()
    ms, _ = _attribute(prof.events())
    assert ms.get(("field:mlp", "bwd"), 0.0) > 0.0  # MmBackward goes to the matmul's label
    assert ms.get(("losses", "bwd"), 0.0) > 0.0
    assert share_of("field:mlp") == "MLPs" and share_of("proposal:planes") == "proposal networks"
    assert share_of("field:planes") == "plane sampling / grid encoding"


@pytest.mark.parametrize("rows", [1000, 9001])  # 9001: three 4096-row chunks, the last one short
def test_mlp_no_grad_forward_in_chunks_gives_the_old_values(rows: int) -> None:
    torch.manual_seed(0)
    mlp = field_mod.decoder_mlp(8, 3, 16, 3, torch.nn.Sigmoid())
    x = torch.randn(rows, 8)
    with torch.no_grad():
        enc_mod.set_fast_path(False)
        old = mlp(x)
        enc_mod.set_fast_path(True)
        new = mlp(x)
    assert _close(old, new)
    assert not _close(old, torch.roll(new, 1, dims=0))  # rows out of place would be seen


def test_triplane_sampling_equals_the_old_form() -> None:
    from prob3d_plugins.triplane.field import _reference_sample_planes, sample_planes

    torch.manual_seed(0)
    planes = torch.randn(3, 4, 10, 10, requires_grad=True)
    points = (torch.rand(500, 3) * 2.2 - 1.1).requires_grad_()
    new, old = sample_planes(planes, points), _reference_sample_planes(planes, points)
    assert new.shape == old.shape == (3, 500, 4) and _close(new, old)
    w = torch.randn_like(new)
    for a, b in zip(
        torch.autograd.grad((new * w).sum(), (planes, points)),
        torch.autograd.grad((old * w).sum(), (planes, points)),
        strict=True,
    ):
        assert _close(a, b)
    assert not _close(new, _reference_sample_planes(planes.flip(0), points))  # planes in another order are seen
