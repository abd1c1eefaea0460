"""Per-pixel depth and colour standard deviation of a camera under the Laplace posterior.

Two depth uncertainties, both from the posterior ``N(0, diag(1 / (h + lambda)))`` over the grid offsets:

- ``depth_std`` (the default, Bayes' Rays' rendered spatial uncertainty made a std in scene units): the posterior std
  of the offset along the ray at the samples, blended with the rendering weights,
  ``sqrt(sum_i w_i d^T Sigma(x_i) d / sum_i w_i)``, ``Sigma(x)`` the trilinearly interpolated diagonal covariance. A
  surface whose position the training rays did not pin down moves along the ray by about that much.
- ``depth_std_linearised``: the linearised predictive (see :mod:`prob3d_plugins.laplace.laplace`),
  ``sqrt(sum_j (d depth_r / d theta_j)^2 / (h_j + lambda))``. It is small wherever the field is smooth, however
  unconstrained (a blurry blob has a small depth gradient), which is why it is not the default.

``depth_std_predictive``: the predictive std of the depth (thesis eq 2.1, ``p(y|x) = int p(y|x, theta) p(theta|D)``),
by the law of total variance ``Var[y] = E_theta[Var(y|x, theta)] + Var_theta[E(y|x, theta)]``: the first term is the
ray-termination variance at the trained parameters (the ``weight_std`` baseline squared: where along the ray the
rendering weights put the surface), the second the posterior's ``depth_std`` squared. ``depth_std`` alone is the
spread of the surface over parameters only, so its intervals miss the surface's own extent along the ray.

``depth_interval_50`` / ``depth_interval_90`` (``[..., 2]``, lower and upper end): the central intervals of the same
predictive distribution taken as a mixture rather than summarised by its variance (:func:`~prob3d_plugins.common.uncertainty_metrics.gaussian_mixture_intervals`):
``p(t) = sum_i w_i N(t; t_i, delta_i^2 / 12 + d^T Sigma(x_i) d) / sum_i w_i`` over the ray's samples, each sample's
termination spread uniformly over its interval (the variance of a uniform, ``delta_i^2 / 12``) and moved along the
ray by the posterior offset. A ray whose weights put most mass on the surface and a little on a floater gets a tight
50% interval at the surface and a 90% interval that reaches the floater; a Gaussian of the same variance cannot do
both. These intervals are the default depth uncertainty (chosen on validation scenes:
``benchmarks/results/uncertainty/selection.json``). ``depth_std_mixture`` is that mixture's std.

``rgb_std``: linearised, ``sqrt(sum_j (d c_r / d theta_j)^2 / (h_j + lambda))`` per channel (the model part; the
likelihood noise ``sigma_n`` is ``LaplacePosterior.noise_var``). Cost per image: one forward and four backward passes
of the model per ray chunk (r, g, b, expected depth), a sparse scatter and one grid look-up per sample; no sampling.
"""

from __future__ import annotations

import time
from typing import Dict

import torch
from torch import Tensor

from prob3d_plugins.common.uncertainty_metrics import gaussian_mixture_intervals
from prob3d_plugins.laplace.jacobians import ray_jacobians
from prob3d_plugins.laplace.laplace import linearised_variance
from prob3d_plugins.laplace.posterior import LaplacePosterior

DEPTH_STD_LABEL = "depth std (scene units, along the ray)"
"""Colour-bar label of a ``depth_std`` map: nerfstudio's normalised scene units."""
DEPTH_INTERVAL_LABEL = "90% depth interval width (scene units)"
"""Colour-bar label of the width of ``depth_interval_90``."""
RGB_STD_LABEL = "colour std (RGB mean, 0-1 scale)"
"""Colour-bar label of an ``rgb_std`` map (the per-channel std averaged over r, g, b; colours are in [0, 1])."""


INTERVAL_LEVELS = (0.5, 0.9)
"""Levels of the central intervals :func:`render_uncertainty` returns (``depth_interval_50``, ``depth_interval_90``)."""


def render_uncertainty(model, camera, posterior: LaplacePosterior, chunk: int = 1024) -> Dict[str, Tensor]:
    """Render one camera (a ``Cameras`` of one camera, on the model's device) with its uncertainty.

    Returns ``[H, W, C]`` CPU tensors: ``rgb``, ``depth`` (the model's), ``expected_depth``, ``depth_std``,
    ``depth_std_linearised`` (of the expected ray distance), ``depth_std_predictive``, ``depth_std_mixture``,
    ``depth_interval_50`` and ``depth_interval_90`` (lower, upper), ``rgb_std`` (per channel),
    ``weight_std`` (root of the rays' weight variance),
    ``accumulation``; and ``seconds`` (a 0-d tensor)."""
    model.eval()
    bundle = camera.generate_rays(camera_indices=0, keep_shape=True)
    height, width = bundle.shape[:2]
    flat = bundle.flatten()
    variance = posterior.variance.to(model.device)
    names = ("rgb", "depth", "expected_depth", "depth_var", "depth_var_lin", "rgb_var", "wvar", "acc", "iv", "mstd")
    parts: Dict[str, list] = {k: [] for k in names}
    axis_var = variance.reshape(-1, 3).float()
    start = time.perf_counter()
    for s in range(0, len(flat), chunk):
        sub = flat[s : min(len(flat), s + chunk)]
        jac = ray_jacobians(model, sub, posterior.geometry)
        var = linearised_variance(jac.values, jac.ray_index, jac.param_index, variance, len(sub)).float().cpu()
        parts["rgb"].append(jac.rgb.cpu())
        parts["depth"].append(jac.depth.cpu())
        parts["expected_depth"].append(jac.expected_depth.cpu())
        parts["depth_var_lin"].append(var[:, 3])
        d2 = jac.directions.float() ** 2  # [R, 3]
        sample_var = posterior.geometry.interpolate(axis_var, jac.sample_positions)  # [R, S, 3]
        along = (sample_var.clamp_min(0) * d2[:, None, :]).sum(-1)
        w = jac.sample_weights
        parts["depth_var"].append(((w * along).sum(-1) / (w.sum(-1) + 1e-10)).cpu())
        intervals, mixture_std = gaussian_mixture_intervals(
            jac.sample_distances, jac.sample_widths**2 / 12 + along, w, INTERVAL_LEVELS
        )
        parts["iv"].append(intervals.reshape(len(sub), -1).cpu())
        parts["mstd"].append(mixture_std.cpu())
        parts["rgb_var"].append(var[:, :3])
        parts["wvar"].append(jac.weight_variance.cpu())
        parts["acc"].append(jac.accumulation.cpu())
    seconds = time.perf_counter() - start
    cat = {k: torch.cat(v).reshape(height, width, -1) for k, v in parts.items()}
    return {
        "rgb": cat["rgb"],
        "depth": cat["depth"],
        "expected_depth": cat["expected_depth"],
        "depth_std": cat["depth_var"].clamp_min(0).sqrt(),
        "depth_std_linearised": cat["depth_var_lin"].clamp_min(0).sqrt(),
        "depth_std_predictive": (cat["depth_var"].clamp_min(0) + cat["wvar"].clamp_min(0)).sqrt(),
        "depth_std_mixture": cat["mstd"],
        **{
            f"depth_interval_{round(100 * lv)}": cat["iv"][..., 2 * k : 2 * k + 2]
            for k, lv in enumerate(INTERVAL_LEVELS)
        },
        "rgb_std": cat["rgb_var"].clamp_min(0).sqrt(),
        "weight_std": cat["wvar"].clamp_min(0).sqrt(),
        "accumulation": cat["acc"],
        "seconds": torch.tensor(seconds),
    }
