"""Triplane-latent building blocks without nerfstudio's trainer: rendering, guidance, prior, metrics, specs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from nerfstudio.cameras.cameras import Cameras

from prob3d_plugins.common.uncertainty_metrics import ause, gaussian_nll, sparsification_curve, spearman
from prob3d_plugins.nerfbusters.cube_prior import CheckpointError
from prob3d_plugins.triplane.field import LatentDecoderConfig, TriplaneDecoderConfig
from prob3d_plugins.triplane.guidance import GuidanceConfig, PosteriorGuidance, observation_loss
from prob3d_plugins.triplane.latent_prior import LatentPrior, prior_preset
from prob3d_plugins.triplane.losses import latent_l2, latent_tv
from prob3d_plugins.triplane.model import LatentRenderer, LatentRendererConfig, LatentTable, render_latent
from prob3d_plugins.triplane.observations import Observation, ObservationError, ObservationSpec, parse_observation

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SHAPE = (4, 4, 4)


def _renderer(seed: int = 0) -> LatentRenderer:
    torch.manual_seed(seed)
    d1 = LatentDecoderConfig(latent_channels=4, hidden_channels=16, num_upsamples=1, plane_features=4).setup()
    d2 = TriplaneDecoderConfig(plane_features=4, hidden_dim=16, density_bias=0.0).setup()
    return LatentRenderer(d1, d2, LatentRendererConfig(num_samples=12)).eval()


def _camera(size: int = 8) -> Cameras:
    c2w = torch.tensor([[1.0, 0, 0, 0], [0, 0, -1, -2.6], [0, 1, 0, 0]])[None]  # looks along +y at the origin
    return Cameras(camera_to_worlds=c2w, fx=12.0, fy=12.0, cx=size / 2, cy=size / 2, width=size, height=size)


def _observation(renderer: LatentRenderer, z_true: torch.Tensor) -> Observation:
    rays = _camera().generate_rays(camera_indices=0).flatten()
    with torch.no_grad():
        target = renderer.render_planes(renderer.planes(z_true[None]), rays)["rgb"]
    spec = ObservationSpec("views", views=1, sigma=0.05, text="views:k=1")
    return Observation(spec, rays, target, "rgb", 0.05, [0], torch.ones(1, 8, 8, dtype=torch.bool))


def _guidance_problem(seed: int) -> tuple[LatentPrior, LatentRenderer, Observation]:
    """A frozen tiny prior and renderer, and one view of a random latent. The renderer's weights are tripled: at
    their initial scale every latent renders nearly the same grey (image std 0.025, fit 1e-6), so a guidance step
    changed the fit by float noise and these tests passed or failed with the CPU; tripled, the view's std is 0.15
    and a prior sample's fit about 9."""
    torch.manual_seed(seed)
    prior = LatentPrior(prior_preset("tiny", SHAPE)).eval().requires_grad_(False)
    renderer = _renderer()
    with torch.no_grad():
        for p in renderer.parameters():
            p.mul_(3.0)
    renderer.requires_grad_(False)
    return prior, renderer, _observation(renderer, 0.8 * torch.tanh(torch.randn(SHAPE)))


def test_render_of_decoded_latent_is_differentiable_in_z():
    renderer = _renderer()
    z = (0.5 * torch.randn(SHAPE)).requires_grad_(True)
    out = render_latent(renderer, z, _camera().generate_rays(camera_indices=0))
    assert out["rgb"].shape == (8, 8, 3) and out["z_depth"].shape == (8, 8, 1)
    out["rgb"].sum().backward()
    assert z.grad is not None and torch.isfinite(z.grad).all() and z.grad.abs().sum() > 0


def test_latent_table_shards_scenes_over_ranks():
    tables = [LatentTable(7, SHAPE, rank=r, world_size=3) for r in range(3)]
    owned = torch.cat([t.owned_scenes() for t in tables]).sort().values
    assert torch.equal(owned, torch.arange(7))
    assert [t.weight.shape[0] for t in tables] == [3, 3, 3]  # ceil(7 / 3): never the whole table
    assert tables[1](torch.tensor([1, 4])).shape == (2, *SHAPE)
    with pytest.raises(ValueError, match="does not hold"):
        tables[1](torch.tensor([2]))


def test_latent_regularisers():
    z = torch.zeros(2, *SHAPE)
    assert latent_l2(z) == 0 and latent_tv(z) == 0
    z[:, :, 1, 1] = 1.0
    assert latent_l2(z) > 0 and latent_tv(z) > 0


def test_zero_guidance_reproduces_the_unconditional_sampler_exactly():
    torch.manual_seed(0)
    prior = LatentPrior(prior_preset("tiny", SHAPE)).eval()
    renderer = _renderer()
    obs = _observation(renderer, 0.5 * torch.randn(SHAPE))
    plain = prior.sample(2, steps=4, generator=torch.Generator().manual_seed(3))
    again = prior.sample(2, steps=4, generator=torch.Generator().manual_seed(3))
    guided = prior.sample(
        2,
        steps=4,
        generator=torch.Generator().manual_seed(3),
        guidance=PosteriorGuidance(renderer, [obs], GuidanceConfig(scale=0.0)),
    )
    assert torch.equal(plain, again) and torch.equal(plain, guided)
    moved = prior.sample(
        2,
        steps=4,
        generator=torch.Generator().manual_seed(3),
        guidance=PosteriorGuidance(renderer, [obs], GuidanceConfig(scale=1.0)),
    )
    assert not torch.equal(plain, moved)


@pytest.mark.parametrize("through_unet", [True, False])
def test_one_guidance_step_lowers_the_observation_error(through_unet):
    prior, renderer, obs = _guidance_problem(1)
    x_t = torch.randn(1, *SHAPE)
    t = 500

    def error_of(output: torch.Tensor) -> float:
        z = prior.denormalise(prior.predict_x0(x_t, t, output))
        return float(observation_loss(renderer, z[0], [obs]))

    base = error_of(prior(x_t, t))
    probe = PosteriorGuidance(
        renderer, [obs], GuidanceConfig(scale=1e4, grad_through_unet=through_unet, max_noise_change=0.0)
    )(prior, x_t, t, 0)
    delta = (prior.predict_x0(x_t, t, probe) - prior.predict_x0(x_t, t, prior(x_t, t))).abs().max()
    assert float(delta) > 0
    scale = 1e4 * 0.02 / float(delta)  # a step of at most 0.02 in x0
    guided = PosteriorGuidance(
        renderer, [obs], GuidanceConfig(scale=scale, grad_through_unet=through_unet, max_noise_change=0.0)
    )(prior, x_t, t, 0)
    assert error_of(guided) < base


def test_residual_norm_step_rule_lowers_the_observation_error():
    """A small ``residual-norm`` step (at most 0.02 in x0, sized by a probe as above: a fixed ``scale`` gave a
    change of 1e-12 on this tiny problem, whose sign was float noise) lowers the fit."""
    prior, renderer, obs = _guidance_problem(1)
    x_t, t = torch.randn(1, *SHAPE), 500
    plain = prior.predict_x0(x_t, t, prior(x_t, t))

    def error_of(x0: torch.Tensor) -> float:
        return float(observation_loss(renderer, prior.denormalise(x0)[0], [obs]))

    def step(scale: float) -> torch.Tensor:
        config = GuidanceConfig(scale=scale, step_rule="residual-norm", max_noise_change=0.0)
        return prior.predict_x0(x_t, t, PosteriorGuidance(renderer, [obs], config)(prior, x_t, t, 0))

    delta = float((step(1.0) - plain).abs().max())
    assert delta > 0
    assert error_of(step(0.02 / delta)) < error_of(plain)


def test_trust_region_bounds_the_implied_noise_change():
    prior, renderer, obs = _guidance_problem(2)
    x_t, t = torch.randn(2, *SHAPE), 300
    ab = prior.alphas_cumprod[t]
    plain = prior.predict_x0(x_t, t, prior(x_t, t))

    def noise_change(config: GuidanceConfig) -> torch.Tensor:
        x0 = prior.predict_x0(x_t, t, PosteriorGuidance(renderer, [obs], config)(prior, x_t, t, 0))
        return ((x0 - plain) * ab.sqrt() / (1 - ab).sqrt()).flatten(1).square().mean(1).sqrt()

    free = noise_change(GuidanceConfig(scale=1e11, max_noise_change=0.0))
    clipped = noise_change(GuidanceConfig(scale=1e11, max_noise_change=0.3))
    assert (free > 1.0).all()  # the unclipped step would throw x_{t-1} far off its noise level
    assert torch.allclose(clipped, torch.full_like(clipped, 0.3), atol=1e-3)


def test_backtracking_never_takes_a_step_that_raises_the_fit():
    prior, renderer, obs = _guidance_problem(3)
    x_t, t = torch.randn(2, *SHAPE), 500

    def errors(output: torch.Tensor) -> list:
        z = prior.denormalise(prior.predict_x0(x_t, t, output))
        return [float(observation_loss(renderer, zi, [obs])) for zi in z]

    base = errors(prior(x_t, t))
    huge = GuidanceConfig(scale=1e3, rays_per_step=10**6, max_noise_change=0.0)
    free = errors(PosteriorGuidance(renderer, [obs], huge)(prior, x_t, t, 0))
    assert any(a > b for a, b in zip(free, base, strict=True))
    huge.backtracks = 30
    searched = errors(PosteriorGuidance(renderer, [obs], huge)(prior, x_t, t, 0))
    assert all(a < b for a, b in zip(searched, base, strict=True))


def test_prior_round_trip_and_latent_shape_check(tmp_path):
    torch.manual_seed(0)
    prior = LatentPrior(prior_preset("tiny", SHAPE))
    z = torch.tanh(torch.randn(6, *SHAPE))
    with torch.no_grad():
        first = float(prior.training_loss(z, torch.Generator().manual_seed(0)))
    opt = torch.optim.Adam(prior.parameters(), lr=2e-3)
    for step in range(30):
        loss = prior.training_loss(z, torch.Generator().manual_seed(step))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(prior.training_loss(z, torch.Generator().manual_seed(0))) < first
    path = prior.save(tmp_path / "p", meta={"step": 30})
    # diffusers' own format: the U-Net in safetensors, readable by diffusers alone; nothing pickled
    assert {p.name for p in path.iterdir()} == {"unet", "scheduler", "prob3d_latent_prior.json"}
    assert (path / "unet" / "diffusion_pytorch_model.safetensors").is_file()
    assert not list(path.rglob("*.pt")) and not list(path.rglob("*.bin"))
    from diffusers import DDPMScheduler, UNet2DModel

    unet = UNet2DModel.from_pretrained(path, subfolder="unet")
    assert DDPMScheduler.from_pretrained(path, subfolder="scheduler").config.prediction_type == "v_prediction"
    assert all(
        torch.equal(a, b) for a, b in zip(unet.state_dict().values(), prior.unet.state_dict().values(), strict=True)
    )
    loaded = LatentPrior.load(path, expected_shape=SHAPE)
    assert LatentPrior.from_pretrained(path)[1] == {"step": 30}
    noise = torch.randn(1, *SHAPE)
    assert torch.equal(prior.eval().sample(1, 3, noise=noise), loaded.sample(1, 3, noise=noise))
    legacy = tmp_path / "legacy.pt"  # the single-file format of earlier versions still loads
    torch.save(prior.weights({"step": 30}), legacy)
    assert torch.equal(
        LatentPrior.load(legacy, expected_shape=SHAPE).sample(1, 3, noise=noise), loaded.sample(1, 3, noise=noise)
    )
    with pytest.raises(CheckpointError, match="not a latent-prior folder"):
        prior.save(tmp_path)  # a folder of something else is never overwritten
    with pytest.raises(CheckpointError, match=r"trained on latents of shape \(4, 4, 4\).*\(8, 8, 8\)"):
        LatentPrior.load(path, expected_shape=(8, 8, 8))
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(CheckpointError, match="cannot read"):
        LatentPrior.load(tmp_path / "junk.pt")


def test_ause_is_zero_for_an_oracle_and_positive_for_random():
    rng = np.random.default_rng(0)
    err = rng.random(2000)
    assert ause(err, err) == pytest.approx(0.0, abs=1e-12)
    assert ause(err, rng.random(2000)) > 0.05
    curve = sparsification_curve(err, err, [0.0, 0.5, 0.9])
    assert curve[0] > curve[1] > curve[2]
    assert spearman(err, err) == pytest.approx(1.0)
    truth = rng.random(100)
    assert gaussian_nll(truth, truth, np.full(100, 0.1)) < gaussian_nll(truth, truth + 0.3, np.full(100, 0.1))


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("views:k=3", ObservationSpec("views", views=3, sigma=0.05, text="views:k=3")),
        (
            "pixels:frac=0.01,views=2,sigma=0.1",
            ObservationSpec("pixels", views=2, frac=0.01, sigma=0.1, text="pixels:frac=0.01,views=2,sigma=0.1"),
        ),
        ("depth:n=200", ObservationSpec("depth", views=1, n=200, sigma=0.02, text="depth:n=200")),
        ("noisy:sigma=0.1,k=3", ObservationSpec("noisy", views=3, noise=0.1, sigma=0.1, text="noisy:sigma=0.1,k=3")),
    ],
)
def test_observation_specs_parse(text, expected):
    assert parse_observation(text) == expected


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("photo:k=1", "unknown kind"),
        ("views:k=0", "k must be at least 1"),
        ("views:k=two", "not a valid int"),
        ("views:q=1", "unknown key 'q'"),
        ("views:sigma=0", "sigma must be > 0"),
        ("noisy:sigma=-0.1", "sigma must be > 0"),
        ("noisy:sigma=0.1,sigma_lik=0", "sigma_lik must be > 0"),
        ("noisy:k=2", "noisy needs sigma"),
        ("pixels:frac=1.5", "frac must lie in (0, 1]"),
        ("pixels:frac=0", "frac must lie in (0, 1]"),
        ("depth:views=2", "depth needs n"),
        ("views:k=1,k=2", "given twice"),
        ("views:k", "expected key=value"),
    ],
)
def test_observation_specs_reject_bad_values(text, message):
    with pytest.raises(ObservationError) as info:
        parse_observation(text)
    assert message in str(info.value) and "\n" not in str(info.value)
