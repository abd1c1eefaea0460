"""Nerfbusters losses: DSDS (eq 5.10) and the 3D baselines of Table 5.3, on hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from prob3d_plugins.nerfbusters.losses import (
    NOISED_DSDS,
    RELEASED_DSDS,
    THESIS_DSDS,
    density_sparsity,
    density_to_cube,
    density_tv_3d,
    dsds,
    dsds_loss,
    dsds_targets,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_density_to_cube_thresholds_at_tau():
    density = torch.tensor([0.0, 0.005, 0.01, 0.0101, 3.0, 2000.0])
    assert density_to_cube(density, tau=0.01).tolist() == [-1, -1, -1, 1, 1, 1]
    assert density_to_cube(density, tau=1.0).tolist() == [-1, -1, -1, -1, 1, 1]
    assert not density_to_cube(density.requires_grad_()).requires_grad


def test_dsds_loss_hand_value():
    density = torch.tensor([0.5, 0.0, 0.005, 2.0])
    x0 = torch.tensor([-0.3, 0.7, 0.2, 0.9])  # only the first voxel is predicted empty
    # terms: 0.5 (pushed down), max(0.01 - 0, 0) = 0.01, 0.005, max(0.01 - 2, 0) = 0
    assert dsds_loss(density, x0, w=0.01).item() == pytest.approx((0.5 + 0.01 + 0.005 + 0.0) / 4)
    assert dsds_loss(density, x0, w=0.0).item() == pytest.approx(0.5 / 4)


def test_dsds_gradient_directions():
    density = torch.tensor([0.5, 3.0, 0.0, 0.004, 0.5, 0.02], requires_grad=True)
    x0 = torch.tensor([-1.0, -0.2, 0.0, 0.6, 1.0, 0.3])
    dsds_loss(density, x0, w=0.01).backward()
    n = density.numel()
    # x0 < 0: gradient +1/n (descent lowers the density) regardless of its value
    assert density.grad[:2].tolist() == pytest.approx([1 / n, 1 / n])
    # x0 >= 0 and sigma < w: gradient -1/n (descent raises it towards w); sigma >= w: untouched
    assert density.grad[2:4].tolist() == pytest.approx([-1 / n, -1 / n])
    assert density.grad[4:].tolist() == [0.0, 0.0]
    density.grad = None
    dsds_loss(density, x0, w=0.0).backward()  # w = 0: nothing is pushed up
    assert density.grad[2:].abs().sum() == 0
    assert (density.grad[:2] > 0).all()


def test_dsds_loss_does_not_differentiate_the_prior_output():
    density = torch.rand(2, 4, 4, 4, requires_grad=True)
    x0 = torch.randn(2, 1, 4, 4, 4, requires_grad=True)  # a channel axis is allowed
    dsds_loss(density, x0).backward()
    assert x0.grad is None and density.grad is not None


def _tiny_prior():
    from prob3d_plugins.nerfbusters.cube_prior import CubePrior, prior_preset

    torch.manual_seed(0)
    return CubePrior(prior_preset("tiny")).eval()


def test_dsds_targets_released_form_is_identity_for_an_untrained_prior():
    # the output conv is zero-initialised, so an untrained prior predicts eps = 0 and x0 = clip(x_t / sqrt(ab_t))
    prior = _tiny_prior()
    density = torch.rand(2, 32, 32, 32) * 0.02
    x0 = dsds_targets(prior, density, tau=0.01, t_range=(10, 10), noise=False)
    assert x0.shape == density.shape
    assert torch.equal(x0, density_to_cube(density, 0.01))


def test_dsds_targets_noised_option_is_reproducible():
    prior = _tiny_prior()
    density = torch.rand(2, 1, 32, 32, 32) * 0.02
    noised = {k: v for k, v in NOISED_DSDS.items() if k != "w"}
    a = dsds_targets(prior, density, generator=torch.Generator().manual_seed(3), **noised)
    b = dsds_targets(prior, density, generator=torch.Generator().manual_seed(3), **noised)
    assert a.shape == density.shape and torch.equal(a, b)
    clean = density_to_cube(density)
    flipped = ((a > 0) != (clean > 0)).float().mean().item()
    # t in [10, 50]: noise std at most sqrt(1 - 0.871) = 0.36, so a few voxels change sign but not many
    assert 0 < flipped < 0.05
    assert not torch.equal(a, dsds_targets(prior, density, generator=torch.Generator().manual_seed(4), **noised))
    with pytest.raises(ValueError):
        dsds_targets(prior, density, t_range=(10, 1000))


def test_dsds_one_call_settings():
    prior = _tiny_prior()
    density = torch.rand(1, 32, 32, 32, requires_grad=True) * 0.02
    loss = dsds(prior, density, **RELEASED_DSDS)
    # untrained prior, released form: x0 = binarised density, w = 0 -> loss is the mean density below tau
    below = (density.detach() <= 0.01).float()
    assert loss.item() == pytest.approx((density.detach() * below).mean().item(), rel=1e-5)
    assert (
        set(THESIS_DSDS)
        == set(RELEASED_DSDS)
        == set(NOISED_DSDS)
        == {"tau", "w", "t_range", "noise", "occupied_at_tau"}
    )
    assert float(dsds(prior, density).detach()) == pytest.approx(float(loss.detach()))  # the default is released


def test_tv_3d_zero_on_constant_and_hand_value():
    assert density_tv_3d(torch.full((3, 5, 5, 5), 7.0)).item() == 0.0
    d = torch.zeros(1, 2, 2, 2)
    d[0, 1, 0, 0], d[0, 0, 1, 0], d[0, 0, 0, 1] = 3.0, 4.0, 12.0
    # one voxel has all three forward neighbours: sqrt(3^2 + 4^2 + 12^2) = 13
    assert density_tv_3d(d).item() == pytest.approx(13.0, abs=1e-3)
    # a linear ramp along x: every interior voxel contributes |slope|
    ramp = torch.arange(6.0).reshape(6, 1, 1).expand(6, 6, 6).clone()
    assert density_tv_3d(ramp).item() == pytest.approx(1.0, abs=1e-3)


def test_sparsity_hand_values():
    sigma = torch.tensor([0.0, math.log(2.0)])
    assert density_sparsity(sigma, "plenoctrees", lam=1.0).item() == pytest.approx(0.25)  # (0 + 1/2) / 2
    assert density_sparsity(torch.tensor([0.0, 0.5]), "cauchy").item() == pytest.approx(math.log(1.5) / 2)
    big = density_sparsity(torch.tensor([1e4]), "plenoctrees", lam=1.0).item()
    assert big == pytest.approx(1.0)  # saturates
    with pytest.raises(ValueError):
        density_sparsity(sigma, "l2")
