"""Nerfbusters against small re-implementations of the released code (ethanweber/nerfbusters, nerfstudio branch
``nerfbusters-changes``): DSDS, the visibility loss's levels and rays, and the released baselines."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from diffusers import DDPMScheduler

from prob3d_plugins.nerfbusters.losses import (
    NOISED_DSDS,
    RELEASED_DSDS,
    THESIS_DSDS,
    dsds,
    dsds_targets,
    regnerf_depth_smoothness,
    released_sparsity,
    released_tv,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SHIPPED = Path(__file__).resolve().parents[1] / "data" / "cube_prior"


# ------------------------------------------------------------------------------------------------------------------
# re-implementations of the released formulas (nerfbusters_pipeline.py / nerfbusters_trainer.py)


def released_singlestep_cube_loss(prior, density: torch.Tensor, scales: torch.Tensor, t: int = 10) -> torch.Tensor:
    """``apply_singlestep_cube_loss`` with ``singlestep_target = 0`` (unweighted): the binarised cube is x_t, one
    diffusers ``DDPMScheduler.step`` gives ``pred_original_sample``."""
    sched = DDPMScheduler(num_train_timesteps=1000, beta_start=0.0015, beta_end=0.05)
    x = torch.where(density.detach() < 0.01, -1.0, 1.0)[:, None]
    with torch.no_grad():
        eps = prior.unet(x, torch.tensor([t]).expand(x.shape[0]), scales)
        xhat = sched.step(eps, t, x).pred_original_sample
    xhat = torch.where(xhat < 0, -1, 1)
    d = density[:, None]
    loss = (d * (xhat == -1)).sum() + (torch.clamp(0.0 - d, 0) * (xhat == 1)).sum()
    return loss / math.prod(d.shape)


def _floater_cubes(n: int = 2, seed: int = 0) -> torch.Tensor:
    """(n, 32, 32, 32) densities: a slab plus isolated floaters in empty space (so the prior has something to
    delete); the empty voxels hold small densities below tau."""
    gen = torch.Generator().manual_seed(seed)
    density = torch.rand(n, 32, 32, 32, generator=gen) * 0.009
    density[:, :, :, 20:23] += 3.0
    speckle = torch.rand(n, 32, 32, 32, generator=gen) < 0.003
    speckle[:, :, :, 10:] = False
    return torch.where(speckle, torch.full_like(density, 2.0), density)


def test_released_dsds_matches_the_released_formula_with_the_shipped_prior():
    from prob3d_plugins.nerfbusters.cube_prior import CubePrior

    prior = CubePrior.load(SHIPPED)
    density = _floater_cubes().requires_grad_(True)
    scales = torch.tensor([0.03, 0.08])
    ours = dsds(prior, density, scale=scales)  # the default is the released form
    ref = released_singlestep_cube_loss(prior, density, scales)
    assert float(ours.detach()) == pytest.approx(float(ref.detach()), rel=1e-5)
    assert float(ref.detach()) > 0
    assert float(ours.detach()) == pytest.approx(float(dsds(prior, density, scale=scales, **RELEASED_DSDS).detach()))
    # the prior does act: some voxels are deleted (not just the binarised cube's complement)
    x0 = dsds_targets(prior, density, scale=scales)
    x = torch.where(density.detach() < 0.01, -1.0, 1.0)
    assert 0 < float(((x0 < 0) & (x > 0)).float().sum())
    # the gradient matches the released loss's too
    (g_ours,) = torch.autograd.grad(ours, density)
    (g_ref,) = torch.autograd.grad(released_singlestep_cube_loss(prior, density, scales), density)
    assert torch.allclose(g_ours, g_ref)


def test_default_dsds_adds_no_noise_and_uses_a_fixed_t():
    from prob3d_plugins.nerfbusters.cube_prior import CubePrior

    prior = CubePrior.load(SHIPPED)
    density = _floater_cubes(seed=1)
    a = dsds_targets(prior, density, generator=torch.Generator().manual_seed(3))
    b = dsds_targets(prior, density, generator=torch.Generator().manual_seed(4))
    assert torch.equal(a, b)  # nothing random: no noise, t fixed
    x = torch.where(density < 0.01, -1.0, 1.0)[:, None]
    direct = prior.single_step_denoise(x, torch.tensor([10, 10]))[:, 0]
    assert torch.equal(a, direct)
    assert THESIS_DSDS["noise"] is False and THESIS_DSDS["t_range"] == (10, 10) and THESIS_DSDS["w"] == 0.01
    # our noised variant is an explicit option and does differ between draws
    c = dsds_targets(prior, density, generator=torch.Generator().manual_seed(3), **_targets(NOISED_DSDS))
    d = dsds_targets(prior, density, generator=torch.Generator().manual_seed(4), **_targets(NOISED_DSDS))
    assert not torch.equal(c, d)


def _targets(form: dict) -> dict:
    return {k: v for k, v in form.items() if k != "w"}


def test_model_defaults_are_the_released_dsds():
    from prob3d_plugins.nerfbusters.model import RELEASED_WEIGHTS, NerfbustersModelConfig

    config = NerfbustersModelConfig()
    assert config.dsds_form == "released" and config.dsds_t == 10
    assert config.cube_loss_mult is None and RELEASED_WEIGHTS["dsds"] == 0.1
    assert RELEASED_WEIGHTS["tv-released"] == 1e-7 and RELEASED_WEIGHTS["sparsity-released"] == 1e-2


# ------------------------------------------------------------------------------------------------------------------
# released baselines


def test_released_sparsity_is_the_binarised_cube_and_has_no_gradient():
    density = torch.tensor([[0.0, 0.005, 0.01, 3.0]], requires_grad=True).reshape(1, 1, 2, 2)
    x = torch.where(density.detach() < 0.01, -1.0, 1.0)
    ref = ((x + 1.0) ** 2).mean()  # released: ((x + 1) ** 2).mean() on the binarised cube
    value = released_sparsity(density)
    assert float(value) == pytest.approx(float(ref)) == pytest.approx(2.0)  # two occupied voxels of four, 4 each
    assert not value.requires_grad


def test_released_tv_is_the_mean_of_squared_differences_of_raw_densities():
    gen = torch.Generator().manual_seed(0)
    d = torch.rand(3, 5, 5, 5, generator=gen) * 10
    dx = d[..., 1:, :-1, :-1] - d[..., :-1, :-1, :-1]
    dy = d[..., :-1, 1:, :-1] - d[..., :-1, :-1, :-1]
    dz = d[..., :-1, :-1, 1:] - d[..., :-1, :-1, :-1]
    assert float(released_tv(d)) == pytest.approx(float(torch.mean(dx**2 + dy**2 + dz**2)))
    ramp = torch.arange(4.0).reshape(4, 1, 1).expand(4, 4, 4)[None] * 3.0
    assert float(released_tv(ramp)) == pytest.approx(9.0)  # slope 3 along x only


def test_regnerf_depth_smoothness_hand_value():
    depth = torch.tensor([[[0.0, 1.0], [2.0, 5.0]]])
    # one pixel with both neighbours: dx = 1, dy = 2 -> 1 + 4
    assert float(regnerf_depth_smoothness(depth)) == pytest.approx(5.0)


# ------------------------------------------------------------------------------------------------------------------
# the visibility loss on a real (tiny) nerfacto-based model


@pytest.fixture(scope="module")
def model():
    from nerfstudio.data.scene_box import SceneBox

    from prob3d_plugins.common import compat
    from prob3d_plugins.nerfbusters.model import NerfbustersModelConfig
    from prob3d_plugins.protocol.visibility import FrustumCameras

    compat.apply()
    torch.manual_seed(0)
    config = NerfbustersModelConfig(
        implementation="torch",
        num_proposal_samples_per_ray=(16, 12),
        num_nerf_samples_per_ray=8,
        log2_hashmap_size=12,
        max_res=64,
        visibility_num_rays=6,
        cube_regulariser="regnerf",
        regnerf_num_patches=2,
        regnerf_patch_resolution=4,
    )
    box = SceneBox(aabb=torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    m = config.setup(scene_box=box, num_train_data=4, metadata={}, device="cpu")
    # one camera far away looking away from the scene: no sample is seen, every density counts
    c2w = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))[None, :3].clone()  # looks along +z, away from the box
    c2w[0, :3, 3] = torch.tensor([0.0, 0.0, 50.0])
    m.set_training_cameras(FrustumCameras.from_c2w(c2w, 10.0, 10.0, 5.0, 5.0, 10, 10))
    m.train()
    return m


def test_visibility_rays_run_to_the_far_plane_through_a_point_of_the_1_5x_box(model):
    torch.manual_seed(1)
    bundle = model.visibility_rays()
    assert bundle.shape == (6,)
    assert torch.allclose(bundle.fars, torch.full_like(bundle.fars, model.collider.far_plane))
    assert model.collider.far_plane == 1000.0
    # every ray passes through one centre, at the sphere radius from its origin
    centre = bundle.origins + model.config.visibility_radius * bundle.directions
    assert torch.allclose(centre, centre[0].expand_as(centre), atol=1e-4)
    assert float(centre[0].abs().max()) <= 1.5 + 1e-5
    assert float(torch.pdist(bundle.origins).min()) > 1e-3  # distinct rays (not one ray repeated)
    hits = 0
    for seed in range(40):  # centres fill the 1.5x box, not just the scene box
        torch.manual_seed(seed)
        b = model.visibility_rays()
        hits += int(float((b.origins[0] + model.config.visibility_radius * b.directions[0]).abs().max()) > 1.0)
    assert hits > 10


def _loss(model, bundle) -> float:
    return float(model.visibility_term(bundle).detach())


def _fixed_bundle(model):
    torch.manual_seed(2)
    return model.visibility_rays()


def test_visibility_loss_sees_proposal_network_2_and_the_field_at_the_final_samples(model, monkeypatch):
    bundle = _fixed_bundle(model)
    base = _loss(model, bundle)
    assert base > 0
    # the field is evaluated on the final samples (num_nerf_samples_per_ray of them), once
    seen = []
    get_density = model.field.get_density

    def recording(samples):
        seen.append(samples.shape)
        return get_density(samples)

    monkeypatch.setattr(model.field, "get_density", recording)
    _loss(model, bundle)
    assert seen == [(6, 8)]
    # the field's density alone (at those samples) moves the loss by its own mean: every sample is unseen here
    monkeypatch.setattr(model.field, "get_density", lambda s: (get_density(s)[0] + 1.0, get_density(s)[1]))
    assert _loss(model, bundle) == pytest.approx(base + 1.0, rel=1e-4)
    monkeypatch.undo()
    assert _loss(model, bundle) == pytest.approx(base, rel=1e-5)
    # proposal network 2 alone: its samples come from network 1's weights, so only its own term can move the loss
    fns = list(model.density_fns)
    monkeypatch.setattr(model, "density_fns", [fns[0], lambda x: fns[1](x) + 1.0])
    assert _loss(model, bundle) == pytest.approx(base + 1.0, rel=1e-4)


def test_regnerf_term_has_a_gradient(model):
    torch.manual_seed(0)
    model.zero_grad()
    value = model.cube_term()
    assert value.requires_grad and float(value) >= 0
    value.backward()
    grads = [p.grad for p in model.field.parameters() if p.grad is not None]
    assert grads and any(float(g.abs().sum()) > 0 for g in grads)


# ------------------------------------------------------------------------------------------------------------------
# D1: which networks the visibility loss trains (nerfstudio 1.1.5's ProposalNetworkSampler, read for the release)


def _visibility_grads(model, bundle, step: int, since_update: int) -> tuple[float, list[float]]:
    """|grad| of the field and of each proposal network after one visibility backward at sampler state (step,
    steps since update), as the released code's second sampler call of a training step sees it."""
    sampler = model.proposal_sampler
    saved = (sampler._step, sampler._steps_since_update)
    sampler._step, sampler._steps_since_update = step, since_update
    try:
        model.zero_grad(set_to_none=True)
        model.visibility_term(bundle).backward()
    finally:
        sampler._step, sampler._steps_since_update = saved

    def norm(module) -> float:
        return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)

    return norm(model.field), [norm(net) for net in model.proposal_networks]


def test_released_visibility_gradient_reaches_the_field_and_not_the_proposals_after_warm_up(model):
    """The release's visibility forward is the second sampler call of a step: after step 10 the sampler has just
    reset ``_steps_since_update`` (or does not update this step), so it evaluates the proposal densities under
    ``no_grad`` and only the field learns from the loss. In the first 10 steps every level does."""
    assert model.config.visibility_gradient == "released"
    bundle = _fixed_bundle(model)
    field, proposals = _visibility_grads(model, bundle, step=20, since_update=0)
    assert field > 0 and proposals == [0.0, 0.0]
    field, proposals = _visibility_grads(model, bundle, step=3, since_update=0)
    assert field > 0 and all(g > 0 for g in proposals)


def test_thesis_visibility_gradient_trains_every_level(model, monkeypatch):
    monkeypatch.setattr(model.config, "visibility_gradient", "thesis")
    field, proposals = _visibility_grads(model, _fixed_bundle(model), step=20, since_update=0)
    assert field > 0 and all(g > 0 for g in proposals)


def test_visibility_values_do_not_depend_on_the_gradient_rule(model, monkeypatch):
    bundle = _fixed_bundle(model)
    torch.manual_seed(5)  # the sampler jitters its samples while training
    released = _loss(model, bundle)
    monkeypatch.setattr(model.config, "visibility_gradient", "thesis")
    torch.manual_seed(5)
    assert _loss(model, bundle) == pytest.approx(released, rel=1e-6)


# D9: the weight scale reaches every term it names
@pytest.mark.parametrize("regulariser", ["dsds", "sparsity-released", "tv-released", "sparsity", "tv", "regnerf"])
def test_weight_scale_reaches_the_visibility_loss_and_the_regulariser(model, monkeypatch, regulariser):
    monkeypatch.setattr(model, "visibility_term", lambda bundle=None: torch.tensor(1.0))
    monkeypatch.setattr(model, "cube_term", lambda: torch.tensor(1.0))
    monkeypatch.setattr(model.config, "cube_regulariser", regulariser)
    outputs = {"ray_samples_list": [], "weights_list": []}
    monkeypatch.setattr(model, "_loss_step", 1)  # not a grid-update step
    key = f"{regulariser.replace('-', '_')}_loss"
    values = {}
    for scale in (1.0, 10.0):
        monkeypatch.setattr(model.config, "regulariser_weight_scale", scale)
        monkeypatch.setattr(model, "_loss_step", 1)
        values[scale] = model.nerfbusters_losses(outputs)
    assert float(values[1.0]["visibility_loss"]) == pytest.approx(1e-6)  # the released weight
    assert float(values[10.0]["visibility_loss"]) == pytest.approx(1e-5)
    assert float(values[10.0][key]) == pytest.approx(10 * float(values[1.0][key]))
    assert float(values[1.0][key]) == pytest.approx(RELEASED_WEIGHTS_BY_NAME[regulariser])
    # an explicit weight is used as given
    monkeypatch.setattr(model.config, "visibility_loss_mult", 3e-6)
    monkeypatch.setattr(model, "_loss_step", 1)
    assert float(model.nerfbusters_losses(outputs)["visibility_loss"]) == pytest.approx(3e-6)


RELEASED_WEIGHTS_BY_NAME = {
    "dsds": 0.1,  # the released pipeline's weights, as read from ethanweber/nerfbusters
    "sparsity-released": 1e-2,
    "tv-released": 1e-7,
    "regnerf": 1e-7,
    "sparsity": 1e-2,  # ours (the released sparsity weight)
    "tv": 1e-3,  # ours
}


# ------------------------------------------------------------------------------------------------------------------
# Table 5.4's plain-SDS ablation, against a re-implementation of the released use_cube_loss path
# (nerfbusters_pipeline.density_to_x, apply_cube_loss; lightning/dsds_loss.grad_sds_unconditional)


@pytest.mark.parametrize("activation", ["sigmoid", "clamp"])
def test_sds_gradient_on_the_densities_is_the_released_one(activation):
    from prob3d_plugins.nerfbusters.cube_prior import CubePrior, prior_preset
    from prob3d_plugins.nerfbusters.losses import density_to_x, sds_gradient, sds_surrogate

    torch.manual_seed(0)
    prior = CubePrior(prior_preset("tiny")).eval()
    r = prior.resolution
    base = torch.rand(2, r, r, r, generator=torch.Generator().manual_seed(1)) * 0.03
    base[0, :4] = 150.0  # some occupied voxels, so both activations are in their sloped range somewhere

    # released: x = density_to_x(density); t = randint(9, 10) = 9; noise; eps_pred; w = 1 - alphas_cumprod[t] ** 2
    ref_density = base.clone().requires_grad_(True)
    if activation == "sigmoid":
        x = 2 * torch.sigmoid(1000.0 * (ref_density - 0.01)) - 1.0
    else:
        x = torch.clamp(0.01 * ref_density - 1, -1, 1)
    x5 = x.reshape(2, 1, r, r, r)
    gen = torch.Generator().manual_seed(7)
    noise = torch.randn(x5.shape, generator=gen)
    t = torch.tensor([9])
    ab = prior.scheduler.alphas_cumprod[9]
    noisy = ab.sqrt() * x5.detach() + (1 - ab).sqrt() * noise
    with torch.no_grad():
        eps_pred = prior.unet(noisy, t.expand(2), None)
    grad = (1 - ab**2) * (eps_pred - noise)
    x5.backward(gradient=grad * 0.1)

    ours_density = base.clone().requires_grad_(True)
    ours_x = density_to_x(ours_density, activation)
    g = sds_gradient(prior, ours_x, 9, generator=torch.Generator().manual_seed(7))
    (0.1 * sds_surrogate(ours_x, g)).backward()
    assert torch.allclose(ours_density.grad, ref_density.grad, rtol=1e-4, atol=1e-9)
    assert float(ours_density.grad.abs().sum()) > 0  # unlike the binarised DSDS input, SDS reaches the densities
