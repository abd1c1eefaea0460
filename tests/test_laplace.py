"""Post-hoc Laplace over the perturbation grid: closed forms, the per-ray Jacobian trick against brute force, and
higher uncertainty where no training camera looked (on the shipped demo scene)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from prob3d_plugins.laplace.laplace import (
    PriorAtEdgeWarning,
    diagonal_ggn,
    heldout_log_likelihood,
    interior_prior_precision,
    linearised_variance,
    posterior_variance,
    select_prior_precision,
)
from prob3d_plugins.laplace.perturbation_grid import GridGeometry

DEMO = Path(__file__).resolve().parents[1] / "data" / "demo"


def test_diagonal_laplace_of_a_linear_gaussian_model_is_the_closed_form_posterior():
    """y = X theta + N(0, s^2), theta ~ N(0, 1/lam): the exact posterior covariance is (X^T X / s^2 + lam I)^-1; with
    orthogonal columns it is diagonal, so the diagonal GGN Laplace must reproduce it, and its linearised predictive
    variance x^T Sigma x for a new input."""
    g = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(40, 5, generator=g, dtype=torch.float64))
    x = q * torch.tensor([1.0, 2.0, 0.5, 3.0, 0.1], dtype=torch.float64)  # orthogonal columns, different norms
    s2, lam = 0.3, 2.5
    exact = torch.linalg.inv(x.T @ x / s2 + lam * torch.eye(5, dtype=torch.float64))
    # the Jacobian of every output (a ray) wrt every parameter is X itself: write it in sparse (ray, param) form
    rays, params = torch.meshgrid(torch.arange(40), torch.arange(5), indexing="ij")
    values = x.reshape(-1, 1)
    h = diagonal_ggn(values, params.reshape(-1), 5, s2)
    var = posterior_variance(h, lam)
    torch.testing.assert_close(var, torch.diagonal(exact))
    assert torch.allclose(exact - torch.diag(torch.diagonal(exact)), torch.zeros(5, 5, dtype=torch.float64), atol=1e-12)
    x_new = torch.randn(3, 5, generator=g, dtype=torch.float64)
    r2, p2 = torch.meshgrid(torch.arange(3), torch.arange(5), indexing="ij")
    pred = linearised_variance(x_new.reshape(-1, 1), r2.reshape(-1), p2.reshape(-1), var, 3)[:, 0]
    torch.testing.assert_close(pred, torch.einsum("ni,ij,nj->n", x_new, exact, x_new))


def test_one_parameter_laplace_variance_and_heldout_choice():
    """One parameter: var = 1 / (sum a_r^2 / s^2 + lam); the held-out choice picks the lam whose predictive variance
    matches the held-out residuals' spread (here residuals drawn with a known model variance)."""
    a = torch.tensor([[0.5], [1.5], [-2.0]], dtype=torch.float64)
    h = diagonal_ggn(a, torch.zeros(3, dtype=torch.long), 1, noise_var=0.1)
    assert float(posterior_variance(h, 4.0)[0]) == pytest.approx(1.0 / ((0.25 + 2.25 + 4.0) / 0.1 + 4.0))
    # held-out rays with unit Jacobian on the parameter: predictive var = 1 / (h + lam) + s^2
    n = 4000
    target_var = 0.05
    lam_true = 1.0 / target_var - float(h[0])
    res = torch.randn(n, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * (target_var + 0.1) ** 0.5
    vals = torch.ones(n, 3, dtype=torch.float64)
    cands = [lam_true / 10, lam_true, lam_true * 10]
    best, scores = select_prior_precision(cands, h, vals, torch.arange(n), torch.zeros(n, dtype=torch.long), res, 0.1)
    assert best == lam_true and scores[1] > max(scores[0], scores[2])
    assert heldout_log_likelihood(res, torch.full((n, 3), target_var, dtype=torch.float64), 0.1) == pytest.approx(
        scores[1]
    )


def test_prior_precision_grid_is_widened_until_the_choice_is_interior_and_warns_in_one_line_at_an_edge():
    """A score peaked at lambda = 10^9.3, beyond the grid 1e-2..1e6: the grid is widened upwards by its own log
    step until the best value has a neighbour on both sides (no warning); a score rising without bound stays at the
    end of the widened grid, which warns in one line and says so in the return value."""
    import warnings

    grid = list(np.logspace(-2, 6, 9))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        best, lams, scores, at_edge = interior_prior_precision(lambda lam: -((np.log10(lam) - 9.3) ** 2), grid)
    assert not at_edge and best == pytest.approx(1e9) and lams == sorted(lams) and lams[-1] > best
    assert scores[lams.index(best)] == max(scores) and len(lams) == len(scores) > len(grid)
    for score, end in ((lambda lam: np.log10(lam), "upper"), (lambda lam: -np.log10(lam), "lower")):
        with pytest.warns(PriorAtEdgeWarning) as record:
            best, lams, scores, at_edge = interior_prior_precision(score, grid, max_extensions=2)
        assert at_edge and best == (lams[-1] if end == "upper" else lams[0]) and len(lams) == 9 + 2 * 4
        (message,) = [str(w.message) for w in record]
        assert "\n" not in message and end in message


def test_bayes_rays_render_is_the_released_formula():
    """Against an explicit re-implementation of the release's formulas: vertex variance ``1 / (H / N + 1e-4 / R^3)``
    (``H`` summed over the axes, ours times sigma_n^2), point std ``sqrt(sum a_c^2 var_c / sum a_c^2)`` corner by
    corner, and the render ``sum w log10 sigma + (1 - acc) (-3)`` clipped to [-3, 6]."""
    from prob3d_plugins.laplace import bayes_rays

    rng = np.random.default_rng(0)
    h = rng.uniform(0, 1e6, size=(27, 3)) * (rng.uniform(size=(27, 1)) > 0.3)
    noise_var, n_rays, r = 0.01, 5000, 2
    var = bayes_rays.vertex_variance(torch.from_numpy(h.sum(-1)), noise_var, n_rays, r).numpy()
    for v in range(27):
        assert var[v] == pytest.approx(1.0 / (h[v].sum() * noise_var / n_rays + 1e-4 / 8), rel=1e-12)
    geo = GridGeometry(resolution=r, aabb=torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    pts = torch.rand(12, 3, dtype=torch.float64) * 2 - 1
    idx, a = geo.corners(pts)
    std = bayes_rays.point_std(torch.from_numpy(var), idx, a.double()).numpy()
    for n in range(12):
        num = sum(float(a[n, c]) ** 2 * var[int(idx[n, c])] for c in range(8))
        den = sum(float(a[n, c]) ** 2 for c in range(8))
        assert std[n] == pytest.approx(np.sqrt(num / den), rel=1e-9)
    w = rng.dirichlet(np.ones(5), size=4) * rng.uniform(0.2, 1, size=(4, 1))
    log_std = rng.uniform(-6, 9, size=(4, 5))
    u = bayes_rays.render_log_std(torch.from_numpy(w), torch.from_numpy(log_std)).numpy()
    for i in range(4):
        expect = min(6.0, max(-3.0, float((w[i] * log_std[i]).sum() + (1 - w[i].sum()) * -3)))
        assert u[i] == pytest.approx(expect, rel=1e-12)


def test_predictive_intervals_are_the_quantiles_of_the_weighted_gaussian_mixture():
    """Against scipy: each end of an interval solves ``sum_i w_i Phi((t - c_i) / s_i) = p`` (brentq on scipy's normal
    CDF), the std is the mixture's; a surface with a small floater in front gets a tight 50% interval on the surface
    and a 90% interval that reaches the floater, which no Gaussian of the same std gives."""
    from scipy.optimize import brentq
    from scipy.stats import norm

    from prob3d_plugins.common.uncertainty_metrics import gaussian_mixture_intervals as predictive_intervals

    rng = np.random.default_rng(0)
    c = rng.uniform(0, 5, size=(6, 9))
    v = rng.uniform(0.001, 0.3, size=(6, 9))
    w = rng.dirichlet(np.ones(9), size=6) * 0.7  # unnormalised (accumulation < 1)
    w[5] = [0.0, 0.1, 0.0, 0.0, 0.85, 0.0, 0.0, 0.0, 0.0]  # a floater at c[5, 1] and the surface at c[5, 4]
    v[5] = 0.0004
    c[5, 1], c[5, 4] = 1.0, 3.0
    intervals, std = predictive_intervals(*(torch.from_numpy(a) for a in (c, v, w)))
    assert intervals.shape == (6, 2, 2) and std.shape == (6,)
    for r in range(6):
        wn = w[r] / w[r].sum()

        def cdf(t: float, r: int = r, wn: np.ndarray = wn) -> float:
            return float((wn * norm.cdf((t - c[r]) / np.sqrt(v[r]))).sum())

        for k, level in enumerate((0.5, 0.9)):
            for j, prob in enumerate(((1 - level) / 2, (1 + level) / 2)):
                exact = brentq(lambda t, prob=prob: cdf(t) - prob, -10, 15, xtol=1e-12)
                assert float(intervals[r, k, j]) == pytest.approx(exact, abs=1e-6)
        mean = (wn * c[r]).sum()
        assert float(std[r]) == pytest.approx(np.sqrt((wn * (v[r] + (c[r] - mean) ** 2)).sum()), rel=1e-9)
    surface, floater = c[5, 4], c[5, 1]
    lo50, hi50 = intervals[5, 0].tolist()
    lo90, hi90 = intervals[5, 1].tolist()
    assert lo50 <= surface <= hi50 and hi50 - lo50 < 0.05
    assert abs(lo90 - floater) < 0.05 and abs(hi90 - surface) < 0.1
    assert hi50 - lo50 < 0.5 * 2 * 0.674 * float(std[5])  # far tighter than the Gaussian 50% interval


def test_grid_corners_are_trilinear_weights():
    geo = GridGeometry(resolution=4, aabb=torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    pts = torch.rand(50, 3) * 2.4 - 1.2  # some outside: clamped onto the border
    idx, w = geo.corners(pts)
    torch.testing.assert_close(w.sum(-1), torch.ones(50))
    # a linear function of the vertex coordinates is reproduced exactly inside the box
    r = geo.resolution
    ijk = torch.stack(torch.meshgrid(*[torch.arange(r + 1.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    coords = ijk / r * 2 - 1
    f = coords @ torch.tensor([0.3, -1.0, 2.0])
    inside = (pts.abs() <= 1).all(-1)
    torch.testing.assert_close(geo.interpolate(f, pts)[inside], (pts @ torch.tensor([0.3, -1.0, 2.0]))[inside])


# ---- on a trained K-Planes run of the demo scene --------------------------------------------------------------------


def _train(config) -> Path:
    """Train ``config`` to the end and save its ``config.yml``; returns that file."""
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    config.save_config()
    return config.get_base_dir() / "config.yml"


@pytest.fixture(scope="module")
def trained(tmp_path_factory, one_torch_thread, tiny_config):
    from nerfstudio.utils.eval_utils import eval_setup

    root = tmp_path_factory.mktemp("laplace_run")
    from prob3d_plugins.protocol.dataparser import NerfbustersDataParserConfig

    options = dict(eval_chunk=None, torch_implementation=False, mixed_precision=None, experiment_name="demo")
    parser = NerfbustersDataParserConfig()
    config_path = _train(tiny_config("kplanes-small", DEMO, root, 100, dataparser=parser, rays=512, **options))
    _, pipeline, _, _ = eval_setup(config_path, test_mode="test")
    return config_path, pipeline


def test_per_ray_jacobian_equals_brute_force_jacobian_wrt_the_grid(trained):
    """Bayes' Rays' trick (zero leaves per sample, one backward per output, scatter within rays) must give the
    same Jacobian as autograd wrt real grid parameters theta (offsets = trilinear(theta) at every sample)."""
    from prob3d_plugins.laplace.jacobians import SamplePerturbation, ray_jacobians

    _, pipeline = trained
    model = pipeline.model
    model.eval()
    geo = GridGeometry(resolution=3, aabb=model.scene_box.aabb.float())
    ray_bundle, _ = pipeline.datamanager.next_train(0)
    rays = ray_bundle[:6]
    jac = ray_jacobians(model, rays, geo)
    sparse = torch.zeros(6, geo.num_vertices * 3, 4, dtype=torch.float64)
    sparse[jac.ray_index, jac.param_index] = jac.values
    theta = torch.zeros(geo.num_vertices, 3, requires_grad=True)
    with SamplePerturbation(model, offsets_fn=lambda p: geo.interpolate(theta, p)) as pert:
        out = model(rays)
    from prob3d_plugins.laplace.jacobians import expected_depth

    depth = expected_depth(pert.calls[0][0])[0]
    targets = [out["rgb"][:, 0], out["rgb"][:, 1], out["rgb"][:, 2], depth]
    for q, t in enumerate(targets):
        for r in range(6):
            (g,) = torch.autograd.grad(t[r], theta, retain_graph=True)
            torch.testing.assert_close(sparse[r, :, q], g.reshape(-1).double(), rtol=1e-4, atol=1e-7)
    assert sparse[..., :3].abs().sum() > 0 and sparse[..., 3].abs().sum() > 0


def _vertex_std_and_stderr(posterior) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-vertex std ``sqrt(sum_a 1 / (h_a + lambda))`` and its Monte-Carlo standard error by the delta method from
    the curvature's standard error (an independent re-derivation, not the library's)."""
    h = posterior.h.reshape(-1, 3)
    se = posterior.h_stderr.reshape(-1, 3)
    std = (1.0 / (h + posterior.prior_precision)).sum(-1).sqrt()
    dstd = 0.5 / std[:, None] * (h + posterior.prior_precision) ** -2  # |d std / d h_a|
    return std, ((dstd * se) ** 2).sum(-1).sqrt()


def test_posterior_does_not_depend_on_the_number_of_batches_beyond_its_monte_carlo_error(trained, tmp_path):
    """Item 1 of issue 33: the curvature is the whole training set's (random batches scaled to it), so doubling
    ``num_batches`` (8 -> 16 fresh batches) moves each data-constrained vertex's std by no more than the Monte-Carlo
    error of the two estimates (z-scores: median about 0.67, few beyond 3). The raw sum over the batches (the
    curvature before issue 33, rebuilt here from the same fits) fails the same check: its std shrinks like
    1 / sqrt(batches)."""
    from prob3d_plugins.laplace.posterior import fit_laplace

    _, pipeline = trained
    lam = 3.0
    few = fit_laplace(pipeline, resolution=8, num_batches=8, prior_precision=lam)
    many = fit_laplace(pipeline, resolution=8, num_batches=16, prior_precision=lam)
    assert few.num_rays == 8 * 512 and many.num_rays == 16 * 512
    assert few.info["num_train_rays"] == many.info["num_train_rays"] == 32 * 64 * 64  # the demo's training pixels

    def zscores(a, b):
        (sa, ea), (sb, eb) = _vertex_std_and_stderr(a), _vertex_std_and_stderr(b)
        data = a.h.reshape(-1, 3).sum(-1) > 3 * lam  # vertices the data constrains (not prior-dominated)
        assert int(data.sum()) > 100
        return ((sb - sa) / (ea**2 + eb**2).sqrt())[data], (sb / sa)[data]

    path = tmp_path / "few.pt"  # the file holds the touched parameters only, and loads back exactly
    few.save(path)
    stored = torch.load(path, weights_only=False)["h"]
    assert stored["size"] == len(few.h) and len(stored["index"]) == int((few.h != 0).sum()) < len(few.h)
    loaded = type(few).load(path, pipeline.model)
    assert torch.equal(loaded.h, few.h) and torch.equal(loaded.h_stderr, few.h_stderr)
    z, ratio = zscores(few, many)
    assert float(z.abs().median()) < 1.5 and float((z.abs() > 3).float().mean()) < 0.1
    assert abs(float(ratio.median()) - 1) < 0.05
    raw = []
    for post in (few, many):
        scale = post.num_rays / post.info["num_train_rays"]  # back to the raw sum over the batches
        raw.append(
            type(post)(post.geometry, post.h * scale, post.noise_var, lam, post.num_rays, {}, post.h_stderr * scale)
        )
    z_raw, ratio_raw = zscores(*raw)
    assert float(z_raw.abs().median()) > 3 and float(ratio_raw.median()) < 0.85


def test_prior_precision_is_chosen_on_held_out_training_views_never_on_the_evaluation_views(trained, monkeypatch):
    """Item 2 of issue 33: ``fit_posterior`` without a prior precision never reads the evaluation split; it holds out
    about one training view in eight, reports them, the widened grid and its scores, and picks the best score, away
    from the grid's ends on this run."""
    from prob3d_plugins.laplace.posterior import default_heldout_views, fit_posterior

    class NoEvalViews:
        def __getattr__(self, name):
            raise AssertionError(f"the evaluation split was read ({name})")

        def __len__(self):
            raise AssertionError("the evaluation split was read (len)")

    _, pipeline = trained
    monkeypatch.setattr(pipeline.datamanager, "eval_dataset", NoEvalViews())
    posterior = fit_posterior(pipeline, resolution=8, num_batches=4)
    info = posterior.info
    assert info["heldout_train_images"] == list(default_heldout_views(32)) and len(info["heldout_train_images"]) == 4
    lams, scores = info["candidates"], info["heldout_scores"]
    best = scores.index(max(scores))
    assert posterior.prior_precision == lams[best] and not info["prior_precision_at_edge"]
    assert 0 < best < len(lams) - 1 and lams == sorted(lams)
    assert info["heldout_rays"] == 4 * 4096


def test_unseen_regions_get_higher_std_than_regions_every_camera_saw(trained, demo_protocol):
    """On the demo scene's evaluation views (the far side of the object, partly unseen by the training arc), surface
    points no training camera saw get a higher spatial std than points that every training camera saw; the rendered
    depth std of a view is finite, positive and at most the prior's."""
    from prob3d_plugins.laplace.posterior import fit_laplace
    from prob3d_plugins.laplace.render import render_uncertainty

    _, pipeline = trained
    evaluator, _ = demo_protocol
    posterior = fit_laplace(pipeline, resolution=16, num_batches=16, prior_precision=3.0)
    n_train = len(evaluator.training_cameras.w2c)
    pts_seen, pts_unseen = [], []
    dataset = pipeline.datamanager.eval_dataset
    for i in range(len(dataset)):
        gt = evaluator.ground_truth(i)
        points = gt["origins"] + gt["directions"] * gt["depth"]
        vis = gt["visibility"]
        surface = gt["depth"][..., 0] > 0
        pts_seen.append(points[surface & (vis >= n_train)])
        pts_unseen.append(points[surface & (vis == 0)])
    seen, unseen = torch.cat(pts_seen), torch.cat(pts_unseen)
    assert len(seen) > 50 and len(unseen) > 50
    s_seen = posterior.spatial_std(seen, relative=True)
    s_unseen = posterior.spatial_std(unseen, relative=True)
    assert float(s_unseen.median()) > 1.2 * float(s_seen.median())
    out = render_uncertainty(pipeline.model, dataset.cameras[0:1], posterior)
    std = out["depth_std"]
    assert std.shape == (*out["rgb"].shape[:2], 1) and torch.isfinite(std).all() and (std > 0).all()
    assert float(std.max()) <= posterior.prior_precision**-0.5 * (1 + 1e-4)  # along a unit ray: <= prior std
    # the predictive std (eq 2.1, law of total variance): the posterior's spread plus the ray-termination spread
    pred, wstd = out["depth_std_predictive"], out["weight_std"]
    torch.testing.assert_close(pred**2, std**2 + wstd**2, rtol=1e-4, atol=1e-8)
    assert bool((pred >= std).all()) and bool((pred >= wstd).all()) and float((pred - std).max()) > 0
    assert np.isfinite(posterior.noise_var) and posterior.num_rays == 16 * 512


def test_cleaned_run_loads_in_ns_eval_and_removes_only_uncertain_density(trained, demo_protocol, tmp_path):
    """prob3d-uncertainty-clean: the cleaned run loads through ns-eval's own code; its density is zero where the
    relative spatial std reaches the threshold (where the trained model had density) and exactly the trained
    density on the surface every training camera saw."""
    from nerfstudio.scripts.eval import ComputePSNR
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.laplace.posterior import fit_laplace
    from prob3d_plugins.scripts.uncertainty_cleanup import main as clean_main

    config_path, pipeline = trained
    evaluator, _ = demo_protocol
    posterior = fit_laplace(pipeline, resolution=16, num_batches=4, prior_precision=100.0)
    laplace = tmp_path / "laplace.pt"
    posterior.save(laplace)
    n_train = len(evaluator.training_cameras.w2c)
    surface = []
    for i in range(len(pipeline.datamanager.eval_dataset)):
        gt = evaluator.ground_truth(i)
        points = gt["origins"] + gt["directions"] * gt["depth"]
        surface.append(points[(gt["depth"][..., 0] > 0) & (gt["visibility"] >= n_train)])
    surface = torch.cat(surface)[::7]
    threshold = min(1.0, float(posterior.spatial_std(surface, relative=True).max()) + 1e-3)
    assert threshold < 1.0
    argv = ["--load-config", str(config_path), "--laplace", str(laplace), "--output-dir", str(tmp_path / "out")]
    assert clean_main([*argv, "--threshold", str(threshold)]) == 0
    assert clean_main([*argv, "--threshold", str(threshold)]) == 2  # refuses to overwrite
    from prob3d_plugins.laplace.cleanup import CleanupRemovesEverythingWarning

    smallest = float(posterior.relative_std().min())
    with pytest.warns(CleanupRemovesEverythingWarning, match="renders \\(nearly\\) nothing"):
        empty = ["--load-config", str(config_path), "--laplace", str(laplace), "--output-dir", str(tmp_path / "empty")]
        assert clean_main([*empty, "--threshold", f"{smallest / 2:g}"]) == 0
    cleaned_config = next((tmp_path / "out").rglob("config.yml"))
    ComputePSNR(load_config=cleaned_config, output_path=tmp_path / "eval.json").main()
    assert (tmp_path / "eval.json").is_file()
    _, cleaned, _, _ = eval_setup(cleaned_config, test_mode="test")
    base_field, model = pipeline.model.field, cleaned.model
    g = torch.Generator().manual_seed(0)
    aabb = pipeline.model.scene_box.aabb
    probe = aabb[0] + torch.rand(20000, 3, generator=g) * (aabb[1] - aabb[0])
    with torch.no_grad():
        before = base_field.density_fn(probe)[..., 0]
        uncertain = posterior.spatial_std(probe, relative=True) >= threshold
        removed = uncertain & (before > 1e-3)
        assert int(removed.sum()) > 10
        with model.mask():
            after = model.base.field.density_fn(probe)[..., 0]
            after_surface = model.base.field.density_fn(surface)[..., 0]
        torch.testing.assert_close(after[removed], torch.zeros_like(after[removed]))
        assert float(before[removed].min()) > 0
        torch.testing.assert_close(after_surface, base_field.density_fn(surface)[..., 0])
        torch.testing.assert_close(after[~uncertain], before[~uncertain])
        # the protocol's 3D floater metrics read the density the cleaned run renders with, not its base field's
        from prob3d_plugins.protocol.floaters import scene_density_fn

        torch.testing.assert_close(scene_density_fn(model)(probe)[..., 0], after)
        torch.testing.assert_close(scene_density_fn(pipeline.model)(probe)[..., 0], before)
