"""The instance-adaptive predictive noise (issue 16): the samples' residual on the observed rays, checked against a
known offset; the RGB scale it gives, and the one-scale fallback without RGB observations; and on the tiny trained
collection, the benchmark's rows carrying the residuals, ``rescore`` recomputing them from the saved latents, and
``choose-default`` ranking ``@residual`` candidates."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from test_triplane_pipeline import prior_path, run  # noqa: F401  (the tiny trained collection: module fixtures)

from prob3d_plugins.triplane import benchmarking as bench
from prob3d_plugins.triplane.benchmarking import BenchmarkError
from prob3d_plugins.triplane.dataparser import instance_names, load_instance_views
from prob3d_plugins.triplane.observations import build_observation, parse_observation
from prob3d_plugins.triplane.posterior_run import (
    MIN_RESIDUAL_NOISE,
    RESIDUAL_KEY,
    RESIDUAL_NAMES,
    PosteriorSettings,
    observed_residuals,
    predictive_arguments,
    predictive_noises,
    score_samples,
)
from prob3d_plugins.triplane.samplers import KERNEL_PREDICTIVE_NOISE

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def trained(run):  # noqa: F811
    from prob3d_plugins.triplane.autodecoder import load_autodecoder

    ad = load_autodecoder(run["config"])
    heldout = instance_names(run["data"], "heldout")[0]
    return ad, load_instance_views(ad.collection, heldout, "train")


def test_observed_residual_of_a_known_offset(trained):
    """Observations made from a latent's own render, shifted by a constant: the RMS residual is that constant, on
    every ray and on the object rays (the residual is not a function of anything we wrote except the render)."""
    ad, captured = trained
    renderer = ad.model.field.eval()
    z = ad.latents[:1].detach()
    rgb = build_observation(parse_observation("pixels:frac=0.5,views=1"), captured, torch.Generator().manual_seed(0))
    depth = build_observation(parse_observation("depth:n=3,views=1"), captured, torch.Generator().manual_seed(0))
    with torch.no_grad():
        planes = renderer.planes(z)
        own_rgb = renderer.render_planes(planes, rgb.rays)
        own_depth = renderer.render_planes(planes, depth.rays)["z_depth"]
    shifted = [replace(rgb, target=own_rgb["rgb"] + 0.1), replace(depth, target=own_depth - 0.03)]
    out = observed_residuals(renderer, torch.cat([z, z]), shifted, max_rays=None)
    assert out["observed_rgb_rmse"] == pytest.approx(0.1, rel=1e-4)
    assert out["observed_depth_rmse"] == pytest.approx(0.03, rel=1e-4)
    assert out["observed_rgb_sigma"] == rgb.sigma and out["observed_depth_sigma"] == depth.sigma
    if bool((own_rgb["accumulation"] > 0.5).any()):  # not on the tiny collection's undertrained decoder
        assert out["observed_rgb_object_rmse"] == pytest.approx(0.1, rel=1e-4)
        assert out[RESIDUAL_KEY] == pytest.approx(np.sqrt(0.1**2 - rgb.sigma**2), rel=1e-4)
    else:
        assert "observed_rgb_object_rmse" not in out and RESIDUAL_KEY not in out
    exact = observed_residuals(renderer, z, [replace(rgb, target=own_rgb["rgb"])], max_rays=7)
    assert exact["observed_rgb_rmse"] == pytest.approx(0.0, abs=1e-6) and "observed_depth_rmse" not in exact


class _HalfObjectRenderer(torch.nn.Module):
    """A stand-in renderer: every ray's colour is the latent's first value, the first half of the rays are object
    (accumulation 1), the rest background (0); z-depth 1."""

    def __init__(self):
        super().__init__()
        self.unused = torch.nn.Parameter(torch.zeros(1))

    def planes(self, z: torch.Tensor) -> torch.Tensor:
        return z

    def render_planes(self, planes: torch.Tensor, rays: torch.Tensor) -> dict:
        n = len(rays)
        acc = (rays[:, :1] < 0.5).float()
        return {"rgb": planes.reshape(-1)[0].expand(n, 3), "accumulation": acc, "z_depth": torch.ones(n, 1)}


def test_observed_residual_on_the_object_rays_beyond_the_noise():
    """Two samples 0.1 below and above the observed colour on every ray: RMS 0.1 everywhere; on the object half the
    excess over the likelihood's noise 0.05 is sqrt(0.1^2 - 0.05^2); the background half does not count there."""
    from prob3d_plugins.triplane.observations import Observation, ObservationSpec

    rays = torch.linspace(0, 1, 40)[:, None].repeat(1, 3)  # the first 20 rays are object
    target = torch.full((40, 3), 0.5)
    target[20:] = 0.9  # the background is observed otherwise: it must not enter the object's residual
    obs = Observation(ObservationSpec("views"), rays, target, "rgb", 0.05, [0], torch.ones(1, 1, 40, dtype=torch.bool))
    latents = torch.stack([torch.full((1, 2, 2), 0.4), torch.full((1, 2, 2), 0.6)])
    out = observed_residuals(_HalfObjectRenderer(), latents, [obs], max_rays=None)
    assert out["observed_rgb_object_rmse"] == pytest.approx(0.1, rel=1e-6)
    assert out[RESIDUAL_KEY] == pytest.approx(np.sqrt(0.1**2 - 0.05**2), rel=1e-6)
    assert out["observed_rgb_rmse"] == pytest.approx(np.sqrt((0.1**2 + (0.5**2 + 0.3**2) / 2) / 2), rel=1e-6)
    noisy = observed_residuals(_HalfObjectRenderer(), latents, [replace(obs, sigma=0.3)], max_rays=None)
    assert noisy[RESIDUAL_KEY] == 0.0  # all of it is the observations' own noise


def test_residual_scale_and_its_fallback():
    """With RGB observed the scale is a x the residual; with depth alone, ``predictive_noise``; a grid maps each
    factor to this row's scale."""
    from types import SimpleNamespace

    rgb = [SimpleNamespace(channel="rgb", sigma=0.05)]
    depth = [SimpleNamespace(channel="z_depth", sigma=0.02)]
    settings = PosteriorSettings(predictive_noise=0.2, predictive_residual_scale=0.8, predictive_residual_grid=(0.5,))
    residuals = {RESIDUAL_KEY: 0.25}
    assert predictive_noises(rgb, settings, residuals)[0] == pytest.approx(0.2)  # 0.8 x 0.25
    assert predictive_noises(depth, settings, {})[0] == 0.2  # no RGB residual: the one scale
    assert predictive_noises(rgb, replace(settings, predictive_residual_scale=None), residuals)[0] == 0.2
    assert predictive_arguments(rgb, settings, residuals)["residual_grid"] == {0.5: pytest.approx(0.125)}
    fallback = predictive_arguments(depth, replace(settings, predictive_noise=None), {})["residual_grid"]
    assert fallback == {0.5: KERNEL_PREDICTIVE_NOISE}
    # the noise explains the whole residual: the scale is the smallest positive one, and the scores still come out
    explained = {RESIDUAL_KEY: 0.0}
    assert predictive_noises(rgb, settings, explained)[0] == MIN_RESIDUAL_NOISE > 0
    samples, truth = torch.rand(4, 1, 12, 12, 3), torch.rand(1, 12, 12, 3)
    scores = score_samples(
        samples,
        truth,
        torch.rand(4, 1, 12, 12),
        torch.ones(1, 12, 12),
        **predictive_arguments(rgb, settings, explained),
    )
    assert 0.0 <= scores["fg_pred_coverage50"] <= 1.0 and 0.0 <= scores["fg_pred_coverage50_r0.5"] <= 1.0


def test_benchmark_rescore_and_choice_with_the_residual_noise(run, prior_path, tmp_path, monkeypatch):  # noqa: F811
    """End to end on the tiny collection. Its undertrained decoder renders no object (accumulation 0), so rows have
    no object residual and the scale falls back to the one scale; the adaptive path is then checked on the all-ray
    residual (the residual key patched)."""
    import prob3d_plugins.triplane.posterior_run as R

    common = dict(split="heldout", num_samples=2, steps=2, rays_per_step=64, baselines=(), decoder_noise=False)

    def sample() -> dict:
        return bench.main(
            bench.Benchmark(
                run["config"],
                prior_path,
                levels=("views:k=1",),
                out=tmp_path / "h.json",
                save_samples=tmp_path / "hs",
                predictive_residual_scale=0.8,
                predictive_residual_grid=(0.5,),
                **common,
            )
        )

    table = sample()
    row = table["levels"]["views:k=1"]["per_scene"][0]
    assert RESIDUAL_KEY not in row  # no object rays: the scale is the one-scale predictive's
    fixed = bench.rescore(
        bench.Rescore(tmp_path / "h.json", tmp_path / "hs", out=tmp_path / "f.json", predictive_residual_scale=None)
    )["levels"]["views:k=1"]["per_scene"][0]
    assert fixed["fg_pred_coverage50"] == pytest.approx(row["fg_pred_coverage50"], nan_ok=True)
    monkeypatch.setattr(R, "RESIDUAL_KEY", "observed_rgb_rmse")
    table = sample()
    row = table["levels"]["views:k=1"]["per_scene"][0]
    residual = row["observed_rgb_rmse"]
    assert residual > 0 and row["observed_rgb_sigma"] == 0.05 and "observed_depth_rmse" not in row
    # the adaptive scale is the one-scale predictive at 0.8 x the residual (another path: rescore at that noise)
    plain = bench.rescore(
        bench.Rescore(
            tmp_path / "h.json",
            tmp_path / "hs",
            out=tmp_path / "p.json",
            predictive_noise=0.8 * residual,
            predictive_residual_scale=None,
        )
    )["levels"]["views:k=1"]["per_scene"][0]
    assert plain["fg_pred_coverage50"] == pytest.approx(row["fg_pred_coverage50"])
    assert plain["fg_pred_coverage90"] == pytest.approx(row["fg_pred_coverage90"])
    # a row without its residuals gets them again from the saved latents
    doc = json.loads((tmp_path / "h.json").read_text())
    for r in doc["levels"]["views:k=1"]["per_scene"]:
        assert "observed_rays" in r  # a count, not a residual
        for key in [k for k in r if k in RESIDUAL_NAMES]:
            del r[key]
    (tmp_path / "bare.json").write_text(json.dumps(doc))
    again = bench.rescore(
        bench.Rescore(
            tmp_path / "bare.json",
            tmp_path / "hs",
            out=tmp_path / "a.json",
            markdown=tmp_path / "a.md",
            predictive_residual_scale=0.8,
            predictive_residual_grid=(0.5,),
        )
    )["levels"]["views:k=1"]["per_scene"][0]
    assert again["observed_rgb_rmse"] == pytest.approx(residual, rel=1e-5)
    assert again["fg_pred_coverage50_r0.5"] == pytest.approx(row["fg_pred_coverage50_r0.5"])
    assert "x the samples' RMS residual" in (tmp_path / "a.md").read_text()
    saved = bench.sample_file(tmp_path / "hs", "views:k=1", row["scene"])
    data = torch.load(saved, weights_only=True)
    del data["latents"]
    torch.save(data, saved)
    with pytest.raises(BenchmarkError, match="has no latents"):
        bench.rescore(
            bench.Rescore(tmp_path / "bare.json", tmp_path / "hs", out=tmp_path / "x.json", predictive_residual_scale=1)
        )
    # choose-default ranks the residual factors beside the scales, and names the chosen one
    doc = bench.choose_default(
        bench.ChooseDefault(
            run["config"],
            prior_path,
            candidates=("guided",),
            levels=("views:k=1", "depth:n=3,views=1"),
            out=tmp_path / "choice.json",
            predictive_noise_grid=(0.1,),
            predictive_dof_grid=(),
            predictive_gain_grid=(2.0,),
            depth_noise_grid=(0.05,),
            predictive_residual_grid=(0.5, 1.0),
            **{k: v for k, v in common.items() if k != "baselines"},
        )
    )
    names = {"guided", "guided@noise=0.1", "guided@noise=0.1,gain=2"}
    names |= {f"guided@residual={a},noise=0.1{g}" for a in ("0.5", "1") for g in ("", ",gain=2")}
    assert set(doc["ranking"]) == names
    entry = doc["candidates"]["guided@residual=1,noise=0.1,gain=2"]
    assert entry["predictive_residual_scale"] == 1.0 and entry["predictive_std_gain"] == 2.0
    assert entry["predictive_noise"] == 0.1  # the scale where no RGB is observed (depth alone)
    depth, scale = doc["candidates"]["guided@noise=0.1,gain=2"]["levels"], entry["levels"]
    assert scale["depth:n=3,views=1"] == depth["depth:n=3,views=1"]
    views = doc["candidates"]["guided"]["levels"]["views:k=1"]["mean"]  # the RGB level: the residual scale's
    assert scale["views:k=1"]["mean"]["fg_pred_coverage50"] == views["fg_pred_coverage50_r1_g2"]
    assert "predictive_residual_scale" in doc["chosen"]


def test_the_residual_candidates_fallback_is_the_best_scale_where_no_rgb_is_observed():
    """Rows without an RGB residual (depth alone) score the grid scale of the lowest coverage error on those rows,
    at the candidate's own kernel and gain; the RGB rows do not take part in that choice."""
    rgb = {"observed_rgb_object_excess": 0.2, "coverage_error_s0.1": 0.0, "coverage_error_s0.2": 0.9}
    per_level = {
        "views:k=1": {"per_scene": [rgb, dict(rgb)]},
        "depth:n=50,views=3": {
            "per_scene": [
                {"coverage_error_s0.1": 0.4, "coverage_error_s0.2": 0.1, "coverage_error_s0.1_g2": 0.05},
                {"coverage_error_s0.1": 0.2, "coverage_error_s0.2": 0.3, "coverage_error_s0.1_g2": 0.5},
            ]
        },
    }
    assert bench.rgb_observed_levels(per_level) == {"views:k=1"}
    assert bench.fallback_noise(per_level, (0.1, 0.2), None, 0.0) == 0.2  # mean 0.2 against 0.3
    assert bench.fallback_noise(per_level, (0.1, 0.2), None, 2.0) == 0.1  # the only scale scored at gain 2
    assert bench.fallback_noise(per_level, (0.1, 0.2), 3.0, 0.0) is None  # no row scored with 3 dof
    assert bench.fallback_noise({"views:k=1": per_level["views:k=1"]}, (0.1, 0.2), None, 0.0) is None
