"""The opacity-dependent noise of the likelihood and the predictive (issue 32 items 1 and 4): the variance fit
recovers known end points, the heteroscedastic NLL is the Gaussian log density (checked against
``torch.distributions.Normal``), its gradient reaches the rendered opacity, the observations carry the variances,
and the predictive mixture with one std per sample and element agrees with a direct mixture CDF (scipy)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import norm

from prob3d_plugins.common import uncertainty_metrics as U
from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.triplane import decoder_noise as D
from prob3d_plugins.triplane.losses import gaussian_nll, heteroscedastic_gaussian_nll
from prob3d_plugins.triplane.observations import Observation, ObservationError, ObservationSpec
from prob3d_plugins.triplane.posterior_run import PosteriorSettings, opacity_noise_map, predictive_interval_width


def _noise(background=(0.02, 0.03, 0.04), opaque=(0.2, 0.25, 0.3)) -> D.DecoderNoise:
    return D.DecoderNoise(
        rgb=(0.1, 0.1, 0.1), depth=0.04, rgb_object=(0.2, 0.2, 0.2), instances=1, rays=1, seed=0, step=0,
        rgb_background=background, rgb_opaque=opaque,
    )  # fmt: skip


def test_the_variance_fit_recovers_known_end_points():
    gen = torch.Generator().manual_seed(0)
    a = torch.rand(200_000, generator=gen)
    v0, v1 = torch.tensor([0.01, 0.004, 0.0009]), torch.tensor([0.09, 0.04, 0.0625])
    std = ((1 - a[:, None]) * v0 + a[:, None] * v1).sqrt()
    squared = (std * torch.randn(len(a), 3, generator=gen)).square()
    fit = D.fit_opacity_variances(a, squared)
    # (Monte-Carlo error of the least squares: sd(v^2 residual) = sqrt(2) v, so about 6e-4 at v = 0.09 here: 3.5 standard errors)
    assert fit[0].tolist() == pytest.approx(v0.tolist(), abs=2e-3)
    assert fit[1].tolist() == pytest.approx(v1.tolist(), abs=2e-3)
    assert not fit[0].tolist() == pytest.approx(v1.tolist(), abs=2e-3)
    # a negative unconstrained end point goes to the floor and the other is refitted (here the exact mean)
    flat = torch.full((1000, 1), 0.04)
    ramp = torch.linspace(0, 1, 1000)
    falling = ((1 - ramp) * 0.08 - ramp * 0.02).clamp_min(0)[:, None]  # the fit of v1 would be negative
    low = D.fit_opacity_variances(ramp, falling)
    assert float(low[1, 0]) == pytest.approx(D.MIN_VARIANCE) and float(low[0, 0]) > 0.05
    # every pixel at one opacity: both end points are the mean
    assert D.fit_opacity_variances(torch.ones(1000), flat).reshape(-1).tolist() == pytest.approx([0.04, 0.04])


def test_the_heteroscedastic_nll_is_the_gaussian_log_density():
    gen = torch.Generator().manual_seed(1)
    pred, target = torch.rand(50, 3, generator=gen), torch.rand(50, 3, generator=gen)
    var = 0.01 + 0.1 * torch.rand(50, 3, generator=gen)
    reference = -torch.distributions.Normal(pred, var.sqrt()).log_prob(target).sum(-1).mean()
    constant = 3 * 0.5 * math.log(2 * math.pi)
    assert float(heteroscedastic_gaussian_nll(pred, target, var)) == pytest.approx(
        float(reference) - constant, rel=1e-5
    )
    # a constant variance: gaussian_nll plus a constant
    one = torch.full((1, 3), 0.04)
    assert float(heteroscedastic_gaussian_nll(pred, target, one)) == pytest.approx(
        float(gaussian_nll(pred, target, 0.2)) + 3 * 0.5 * math.log(0.04), rel=1e-5
    )


def _observation(variances=None) -> Observation:
    spec = ObservationSpec("views")
    return Observation(
        spec, rays=None, target=torch.zeros(4, 3), channel="rgb", sigma=0.1, view_indices=[0],  # type: ignore[arg-type]
        pixel_mask=torch.ones(1, 2, 2, dtype=torch.bool), opacity_variances=variances,
    )  # fmt: skip


def test_the_opacity_likelihood_depends_on_the_rendered_opacity():
    variances = _noise().opacity_variances()
    obs = _observation(variances)
    rgb = torch.full((4, 3), 0.3)
    acc = torch.tensor([[0.05], [0.3], [0.7], [0.95]], requires_grad=True)
    nll = obs.nll({"rgb": rgb, "accumulation": acc}, obs.target)
    var = (1 - acc.detach()) * variances[0] + acc.detach() * variances[1]
    direct = (0.09 / (2 * var) + 0.5 * var.log()).sum(-1).mean()
    assert float(nll.detach()) == pytest.approx(float(direct), rel=1e-5)
    (grad,) = torch.autograd.grad(nll, acc)
    assert bool((grad != 0).all())  # the opacity is part of the likelihood
    # the plug-in variant: the same value, no gradient through the variance
    plugin = _observation(variances)
    plugin.opacity_plugin = True
    value = plugin.nll({"rgb": rgb, "accumulation": acc}, plugin.target)
    assert float(value.detach()) == pytest.approx(float(direct), rel=1e-5)
    assert not value.requires_grad
    # without the variances: the fixed std, no opacity needed
    plain = _observation()
    assert float(plain.nll({"rgb": rgb}, plain.target)) == pytest.approx(float(gaussian_nll(rgb, plain.target, 0.1)))
    assert _noise().rgb_variance(torch.tensor([0.0, 1.0])).sqrt().reshape(-1).tolist() == pytest.approx(
        [0.02, 0.03, 0.04, 0.2, 0.25, 0.3], rel=1e-5
    )
    with pytest.raises(ValueError, match="re-estimate"):
        D.DecoderNoise((0.1,) * 3, 0.0, (0.1,) * 3, 1, 1, 0, 0).opacity_variances()


def test_the_observations_take_the_opacity_variances(monkeypatch):
    from prob3d_plugins.triplane.observations import build_observation, parse_observation

    class Views:  # the smallest instance capture build_observation reads
        names = ["v0"]
        images = torch.rand(1, 2, 2, 3)
        depths = torch.ones(1, 2, 2)

        class cameras:  # noqa: N801
            @staticmethod
            def generate_rays(camera_indices, coords):
                return torch.zeros(len(coords))

            def __class_getitem__(cls, item):
                return cls

    noise = _noise()

    def build(text, model="opacity"):
        return build_observation(parse_observation(text), Views(), torch.Generator().manual_seed(0), noise, model)

    assert torch.allclose(build("views:k=1").opacity_variances, noise.opacity_variances())
    noisy = build("noisy:sigma=0.3,k=1").opacity_variances
    assert torch.allclose(noisy, noise.opacity_variances() + 0.09)
    assert build("views:k=1,sigma=0.05").opacity_variances is None  # a given sigma stays
    assert build("views:k=1", "channel").opacity_variances is None
    assert build("depth:n=2").opacity_variances is None
    with pytest.raises(ObservationError, match="noise model"):
        build("views:k=1", "pixel")
    # --no-decoder-noise: the specs' fixed sigma, whatever the noise model (the default one is not an error)
    PosteriorSettings(noise_model="opacity", decoder_noise=False).check()
    fixed = build_observation(
        parse_observation("views:k=1"), Views(), torch.Generator().manual_seed(0), None, "opacity"
    )
    assert fixed.opacity_variances is None and fixed.sigma == pytest.approx(0.05)


def test_the_predictive_with_one_std_per_sample_is_the_mixture_cdf():
    gen = np.random.default_rng(2)
    samples = gen.uniform(size=(5, 40))
    scales = gen.uniform(0.05, 0.3, size=(5, 40))
    truth = gen.uniform(size=40)
    direct = norm.cdf((truth[None] - samples) / scales).mean(0)
    assert U.mixture_pit(samples, truth, scales) == pytest.approx(direct, rel=1e-9)
    nll = -np.mean(np.log((norm.pdf((truth[None] - samples) / scales) / scales).mean(0)))
    assert U.mixture_nll(samples, truth, scales) == pytest.approx(nll, rel=1e-9)
    # one std everywhere: the scalar form, with a mask too
    mask = gen.uniform(size=40) > 0.3
    same = np.full_like(samples, 0.1)
    assert U.mixture_pit(samples, truth, same, mask=mask) == pytest.approx(
        U.mixture_pit(samples, truth, 0.1, mask=mask)
    )
    wide = predictive_interval_width(torch.tensor(samples), torch.tensor(same), 0.9)
    assert wide == pytest.approx(predictive_interval_width(torch.tensor(samples), 0.1, 0.9), rel=1e-9)
    with pytest.raises(ConfigError, match="positive"):
        U.mixture_pit(samples, truth, -same)


def test_the_opacity_noise_map_only_when_asked():
    noise = _noise()
    acc = torch.tensor([0.0, 0.5, 1.0]).reshape(3, 1, 1, 1).expand(3, 1, 2, 2)
    settings = PosteriorSettings(noise_model="opacity")
    std = opacity_noise_map(settings, noise, acc)
    assert std.shape == (3, 1, 2, 2, 3)
    assert std[2, 0, 0, 0].tolist() == pytest.approx([0.2, 0.25, 0.3], rel=1e-5)
    assert std[1, 0, 0, 0, 0] == pytest.approx(math.sqrt(0.5 * 0.02**2 + 0.5 * 0.2**2), rel=1e-5)
    assert opacity_noise_map(PosteriorSettings(noise_model="channel"), noise, acc) is None
    assert opacity_noise_map(PosteriorSettings(noise_model="opacity", predictive_noise=0.1), noise, acc) is None


class _Renderer:
    """A stand-in renderer: the 'planes' are the latent, a ray renders its colour and opacity from them."""

    def planes(self, z):
        return z

    def render_planes(self, planes, rays):
        flat = planes.reshape(-1)
        return {"rgb": torch.sigmoid(flat[:12]).reshape(4, 3), "accumulation": torch.sigmoid(flat[12:16])[:, None]}


def test_the_dps_step_with_the_opacity_noise_is_the_nll_gradient_over_the_whitened_norm():
    """With a variance that depends on the latent, DPS's objective keeps the log term (the norm alone would raise
    the opacity wherever the fit is poor) and stays finite where the NLL is negative (small variances: the NaN of a
    square root of a negative NLL)."""
    from prob3d_plugins.triplane.guidance import residual_norm

    z = torch.linspace(-1, 1, 16).reshape(1, 4, 4).requires_grad_(True)
    small = torch.tensor([[1e-4] * 3, [4e-4] * 3])  # log terms dominate: the NLL is negative
    obs = _observation(small)
    out = _Renderer().render_planes(z, None)
    target = out["rgb"].detach() + 0.005  # a close fit
    obs.target, obs.rays = target, torch.zeros(4)
    value = residual_norm(_Renderer(), z, [obs])
    (grad,) = torch.autograd.grad(value, z)
    var = (1 - out["accumulation"]) * small[0] + out["accumulation"] * small[1]
    nll = ((out["rgb"] - target).square() / (2 * var) + 0.5 * var.log()).sum(-1).mean()
    whitened = ((out["rgb"] - target).square() / var).sum(-1).mean()
    assert float(nll) < 0
    (expected,) = torch.autograd.grad(4 * nll / (4 * whitened).detach().sqrt(), z, retain_graph=True)
    assert torch.isfinite(grad).all() and torch.allclose(grad, expected, rtol=1e-4, atol=1e-8)
    # a fixed std: the whitened residual norm itself, as before
    plain = _observation()
    plain.target, plain.rays = torch.full((4, 3), 0.5), torch.zeros(4)
    norm = residual_norm(_Renderer(), z, [plain])
    expected_norm = ((out["rgb"] - 0.5) / 0.1).square().sum().sqrt()
    assert float(norm.detach()) == pytest.approx(float(expected_norm.detach()), rel=1e-5)


def test_rescore_refuses_rows_scored_with_the_opacity_noise(tmp_path):
    """rescore rebuilds one std per row; a row scored with one std per sample (its ``fg_pred_noise_mean``) would be
    rescored with another predictive without a word, so it is refused."""
    from prob3d_plugins.triplane.benchmarking import BenchmarkError, Rescore, rescore_rows

    args = Rescore(tmp_path / "r.json", tmp_path)
    with pytest.raises(BenchmarkError, match="opacity-dependent noise"):
        rescore_rows([{"scene": "instance_00100", "fg_pred_noise_mean": 0.2}], tmp_path, "views:k=1", args)
