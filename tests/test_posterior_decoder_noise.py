"""The likelihood's noise from the auto-decoder's own residuals on its training instances (issue 32 items 1 and 4):
the estimate against a direct per-channel RMS of full renders, no held-out instance read, the saved file reused,
the per-channel sigma in the observations and the likelihood, and the predictive distribution as the samples plus
that noise (its interval width against the closed form)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_triplane_pipeline import prior_path, run  # noqa: F401  (the tiny trained collection: module fixtures)

from prob3d_plugins.triplane import decoder_noise as D
from prob3d_plugins.triplane.dataparser import instance_names, load_instance_views
from prob3d_plugins.triplane.losses import gaussian_nll
from prob3d_plugins.triplane.observations import build_observation, parse_observation
from prob3d_plugins.triplane.posterior_run import (
    PosteriorSettings,
    predictive_interval_width,
    predictive_noises,
    sample_interval_width,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def ad(run):  # noqa: F811
    from prob3d_plugins.triplane.autodecoder import load_autodecoder

    return load_autodecoder(run["config"])


def test_estimate_is_the_per_channel_rms_of_the_training_renders(ad, monkeypatch):
    """With every pixel of one training instance chosen, the estimate is the per-channel RMS of its full renders
    against its images (computed here with the posterior's own render of whole views); only training instances are
    read."""
    from prob3d_plugins.triplane.guidance import render_views

    read = []
    original = D.load_instance_views

    def recording(root, name, split="train"):
        read.append((name, split))
        return original(root, name, split)

    monkeypatch.setattr(D, "load_instance_views", recording)
    views = load_instance_views(ad.collection, ad.scene_names[0], "train")
    pixels = views.images.shape[0] * views.images.shape[1] * views.images.shape[2]
    noise = D.estimate_decoder_noise(ad, rays_per_instance=pixels, max_instances=1)
    rend = render_views(ad.model.field, ad.latents[0], views.cameras)
    rms = (rend["rgb"] - views.images).double().square().mean(dim=(0, 1, 2)).sqrt()
    assert noise.rgb == pytest.approx(tuple(rms.tolist()), rel=1e-3, abs=1e-6)
    assert noise.rays == pixels and noise.instances == 1
    # the opacity-dependent noise is the fit of these pixels' squared residuals at the opacity the instance's own
    # latent renders (the fit itself is checked against known variances in test_posterior_opacity_noise.py; where
    # the design is well conditioned and no end point is negative, it is also numpy's least squares)
    a = rend["accumulation"].reshape(-1).double().clamp(0, 1)
    sq = (rend["rgb"] - views.images).double().square().reshape(-1, 3)
    expected = D.fit_opacity_variances(a, sq).double().sqrt()
    assert noise.rgb_background == pytest.approx(tuple(expected[0].tolist()), rel=1e-3)
    assert noise.rgb_opaque == pytest.approx(tuple(expected[1].tolist()), rel=1e-3)
    design = np.stack([1 - a.numpy(), a.numpy()], -1)
    fit, *_ = np.linalg.lstsq(design, sq.numpy(), rcond=None)
    if np.linalg.cond(design) < 1e6 and (fit > D.MIN_VARIANCE).all():
        assert noise.rgb_background == pytest.approx(tuple(np.sqrt(fit[0])), rel=1e-3)
    assert noise.has_opacity_noise
    surface = views.depths > 0
    # (depth is the expected distance over the accumulated weight: where the undertrained tiny decoder renders empty
    # space it is float noise, so it is compared only where the render is solid)
    if bool(surface.any()) and float(rend["accumulation"][surface].min()) > 0.5:
        depth = (rend["z_depth"][surface] - views.depths[surface]).double().square().mean().sqrt()
        assert noise.depth == pytest.approx(float(depth), rel=1e-3, abs=1e-6)
    assert read == [(ad.scene_names[0], "train")]
    everything = D.estimate_decoder_noise(ad, rays_per_instance=16)
    heldout = set(instance_names(ad.collection, "heldout"))
    assert everything.instances == len(ad.scene_names) and not heldout & {n for n, _ in read}


def test_the_estimate_is_saved_beside_the_run_and_reused(ad, monkeypatch):
    path = D.noise_path(ad)
    path.unlink(missing_ok=True)
    first = D.decoder_noise(ad, rays_per_instance=32)
    assert path.is_file() and path.parent == ad.config_path.parent

    def fail(*args, **kwargs):
        raise AssertionError("estimated again")

    monkeypatch.setattr(D, "estimate_decoder_noise", fail)
    assert D.decoder_noise(ad, rays_per_instance=32) == first
    with pytest.raises(AssertionError, match="estimated again"):
        D.decoder_noise(ad, rays_per_instance=64)  # other settings: a new estimate


def _noise(rgb=(0.1, 0.2, 0.3), depth=0.04) -> D.DecoderNoise:
    return D.DecoderNoise(rgb=rgb, depth=depth, rgb_object=rgb, instances=1, rays=1, seed=0, step=0)


def test_observations_take_the_decoder_noise_unless_the_spec_sets_sigma(ad):
    views = load_instance_views(ad.collection, instance_names(ad.collection, "heldout")[0], "train")
    noise = _noise()

    def build(text):
        return build_observation(parse_observation(text), views, torch.Generator().manual_seed(0), noise)

    obs = build("views:k=1")
    assert obs.channel_sigma.tolist() == pytest.approx([0.1, 0.2, 0.3])
    assert obs.sigma == pytest.approx(math.sqrt((0.01 + 0.04 + 0.09) / 3))
    # the likelihood is per channel: sum_c r_c^2 / (2 sigma_c^2)
    residual = torch.tensor([[0.1, 0.2, 0.3]])
    assert float(gaussian_nll(residual, torch.zeros(1, 3), obs.likelihood_sigma)) == pytest.approx(1.5)
    given = build("views:k=1,sigma=0.05")
    assert given.channel_sigma is None and given.likelihood_sigma == 0.05
    noisy = build("noisy:sigma=0.4,k=1")
    assert noisy.channel_sigma.tolist() == pytest.approx([math.hypot(0.4, v) for v in (0.1, 0.2, 0.3)])
    assert build("noisy:sigma=0.4,k=1,sigma_lik=0.5").likelihood_sigma == 0.5
    assert build("depth:n=3").sigma == 0.04 and build("depth:n=3,sigma=0.01").sigma == 0.01
    plain = build_observation(parse_observation("views:k=1"), views, torch.Generator())
    assert plain.likelihood_sigma == 0.05  # no noise handed over: the spec's default


def test_predictive_noise_is_the_decoder_noise_by_default():
    """The predictive distribution is the samples plus the likelihood's own (decoder) noise: no fitted kernel."""
    settings = PosteriorSettings()
    assert settings.predictive_dof is None and settings.predictive_std_gain == 0.0
    assert settings.predictive_residual_scale is None and settings.decoder_noise
    noise = _noise()
    obs = [type("O", (), {"channel": "rgb", "sigma": 0.9})()]
    assert predictive_noises(obs, settings, {}, noise) == pytest.approx((noise.rgb_rms, 0.04))
    assert predictive_noises(obs, settings, {}) == pytest.approx((0.9, 0.02))  # without it: the observations' own


def test_interval_widths_against_the_closed_form():
    """One sample (or N equal ones) plus Gaussian noise s: the 90% interval is 2 x 1.645 s wide; the samples' own
    width of a uniform grid of values is its 5-95% quantile range."""
    samples = torch.full((4, 10, 3), 0.3)
    assert predictive_interval_width(samples, 0.1, 0.9) == pytest.approx(2 * 1.6448536 * 0.1, rel=1e-4)
    grid = torch.linspace(0, 1, 101)[:, None].expand(101, 6)
    assert sample_interval_width(grid, 0.9) == pytest.approx(0.9, rel=1e-6)
    wide = torch.stack([torch.zeros(10, 3), torch.ones(10, 3)])
    assert predictive_interval_width(wide, 0.01, 0.9) > 0.95  # two far modes: the interval spans both


def test_benchmark_rows_carry_the_noise_and_rescore_reuses_it(run, prior_path, tmp_path):  # noqa: F811
    """A benchmark row records the decoder noise it was sampled and scored with, the samples' own coverage and
    width and the predictive's separately; ``rescore`` at the defaults scores the saved samples with that noise
    again and gets the same predictive scores."""
    from prob3d_plugins.triplane import benchmarking as bench

    table = bench.main(
        bench.Benchmark(
            run["config"],
            prior_path,
            levels=("views:k=1",),
            split="heldout",
            num_samples=3,
            steps=2,
            rays_per_step=64,
            baselines=(),
            noise_model="channel",  # the per-channel noise (the opacity-dependent one is not rebuilt by rescore)
            out=tmp_path / "t.json",
            save_samples=tmp_path / "s",
        )
    )
    row = table["levels"]["views:k=1"]["per_scene"][0]
    assert row["decoder_noise_rgb"] > 0 and row["predictive_rgb_noise"] == pytest.approx(row["decoder_noise_rgb"])
    again = bench.rescore(bench.Rescore(tmp_path / "t.json", tmp_path / "s", out=tmp_path / "r.json"))
    rescored = again["levels"]["views:k=1"]["per_scene"][0]
    for key in ("pred_coverage50", "pred_coverage90", "fg_pred_coverage90"):
        if key in row:
            assert rescored[key] == pytest.approx(row[key], nan_ok=True), key
