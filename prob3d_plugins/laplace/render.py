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

``depth_interval_50_no_laplace`` / ``depth_interval_90_no_laplace``: the same mixture without the Laplace term
(``delta_i^2 / 12`` alone; the ablation "mixture without the Laplace term"). ``bayes_rays_log_std``: Bayes' Rays'
own render of the same curvature with its prior (:mod:`prob3d_plugins.laplace.bayes_rays`; a clipped ``log10`` std).

``rgb_std``: linearised, ``sqrt(sum_j (d c_r / d theta_j)^2 / (h_j + lambda))`` per channel (the model part; the
likelihood noise ``sigma_n`` is ``LaplacePosterior.noise_var``). Cost per image: one forward and four backward passes
of the model per ray chunk (r, g, b, expected depth), a sparse scatter and one grid look-up per sample; no sampling.

:func:`render_uncertainty` renders one camera; :func:`render_to_folder` (settings :class:`RenderArgs`) is
``prob3d-uncertainty-render``'s work: every chosen camera of a run as npz arrays and PNG maps.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Literal, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from prob3d_plugins.common.errors import DataError
from prob3d_plugins.common.progress import track
from prob3d_plugins.common.uncertainty_metrics import gaussian_mixture_intervals
from prob3d_plugins.laplace import bayes_rays
from prob3d_plugins.laplace.jacobians import ray_jacobians
from prob3d_plugins.laplace.laplace import linearised_variance
from prob3d_plugins.laplace.methods import UnsupportedRunError, load_pipeline
from prob3d_plugins.laplace.posterior import LaplacePosterior

DEPTH_STD_LABEL = "depth std (scene units, along the ray)"
"""Colour-bar label of a ``depth_std`` map: nerfstudio's normalised scene units."""
DEPTH_INTERVAL_LABEL = "90% depth interval width (scene units)"
"""Colour-bar label of the width of ``depth_interval_90``."""
RGB_STD_LABEL = "colour std (RGB mean, 0-1 scale)"
"""Colour-bar label of an ``rgb_std`` map (the per-channel std averaged over r, g, b; colours are in [0, 1])."""


INTERVAL_LEVELS = (0.5, 0.9)
"""Levels of the central intervals :func:`render_uncertainty` returns (``depth_interval_50``, ``depth_interval_90``)."""


def render_uncertainty(
    model, camera, posterior: LaplacePosterior, chunk: int = 1024, volume: int = 0
) -> Dict[str, Tensor]:
    """Render one camera (a ``Cameras`` of one camera, on the model's device) with its uncertainty; ``volume``: a
    disentangled run's background volume ``k`` (its render and its own posterior) instead of the field (0).

    Returns ``[H, W, C]`` CPU tensors: ``rgb``, ``depth`` (the model's), ``expected_depth``, ``depth_std``,
    ``depth_std_linearised`` (of the expected ray distance), ``depth_std_predictive``, ``depth_std_mixture``,
    ``depth_interval_50`` and ``depth_interval_90`` (lower, upper), ``rgb_std`` (per channel),
    ``weight_std`` (root of the rays' weight variance),
    ``accumulation``; and ``seconds`` (a 0-d tensor)."""
    model.eval()
    bundle = camera.generate_rays(camera_indices=0, keep_shape=True)
    height, width = bundle.shape[:2]
    flat = bundle.flatten()
    posterior = posterior.volume(volume)
    variance = posterior.variance.to(model.device)
    names = ("rgb", "depth", "expected_depth", "depth_var", "depth_var_lin", "rgb_var", "wvar", "acc", "iv", "mstd")
    names = (*names, "iv_nolap", "br")
    num_train_rays = int(posterior.info.get("num_train_rays", posterior.num_rays) or 1)
    br_var = bayes_rays.vertex_variance(
        posterior.h.reshape(-1, 3).sum(-1), posterior.noise_var, num_train_rays, posterior.geometry.resolution
    ).to(model.device)
    parts: Dict[str, list] = {k: [] for k in names}
    axis_var = variance.reshape(-1, 3).float()
    start = time.perf_counter()
    for s in range(0, len(flat), chunk):
        sub = flat[s : min(len(flat), s + chunk)]
        jac = ray_jacobians(model, sub, posterior.geometry, volume=volume)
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
        no_laplace, _ = gaussian_mixture_intervals(jac.sample_distances, jac.sample_widths**2 / 12, w, INTERVAL_LEVELS)
        parts["iv_nolap"].append(no_laplace.reshape(len(sub), -1).cpu())
        idx, cw = posterior.geometry.corners(jac.sample_positions)
        log_std = bayes_rays.point_std(br_var, idx, cw).reshape(w.shape).log10()
        parts["br"].append(bayes_rays.render_log_std(w.double(), log_std).float().cpu())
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
        **{
            f"depth_interval_{round(100 * lv)}_no_laplace": cat["iv_nolap"][..., 2 * k : 2 * k + 2]
            for k, lv in enumerate(INTERVAL_LEVELS)
        },
        "bayes_rays_log_std": cat["br"],
        "rgb_std": cat["rgb_var"].clamp_min(0).sqrt(),
        "weight_std": cat["wvar"].clamp_min(0).sqrt(),
        "accumulation": cat["acc"],
        "seconds": torch.tensor(seconds),
    }


@dataclass
class RenderArgs:
    """Arguments of ``prob3d-uncertainty-render``."""

    load_config: Path
    """The ``config.yml`` of the run the posterior was fitted for."""
    laplace: Path
    """The file written by ``prob3d-uncertainty``."""
    output_dir: Path = Path("uncertainty_renders")
    """Where to write ``<split>_<index>.npz`` (rgb, depth, depth_std, depth_std_linearised, depth_interval_50/90,
    rgb_std, ...) and PNGs (depth std, colour std, and the width of the 90% predictive depth interval: the default
    depth uncertainty, chosen on validation scenes)."""
    split: Literal["test", "train"] = "test"
    """Which cameras to render."""
    indices: Optional[Tuple[int, ...]] = None
    """Camera indices (default: all)."""
    chunk: int = 1024
    """Rays per forward/backward chunk."""
    progress: bool = True
    """Show a progress bar of the rendered cameras (``--no-progress`` for logs)."""
    volume: int = 0
    """Disentangled runs: render background volume ``k``'s uncertainty (its render, its own posterior); 0: the full
    volume's."""


def render_to_folder(args: RenderArgs) -> list[Path]:
    """``prob3d-uncertainty-render``'s work: render the chosen cameras of ``args.load_config`` with their uncertainty
    under the posterior ``args.laplace`` (:func:`render_uncertainty`) into ``args.output_dir``; return the npz
    files."""
    from prob3d_plugins.common.figures import save_map

    _, pipeline, _ = load_pipeline(args.load_config)
    model = pipeline.model
    try:
        posterior = LaplacePosterior.load(args.laplace, model)
    except (FileNotFoundError, ValueError) as err:
        raise UnsupportedRunError(str(err)) from err
    dataset = pipeline.datamanager.eval_dataset if args.split == "test" else pipeline.datamanager.train_dataset
    indices = args.indices if args.indices is not None else tuple(range(len(dataset)))
    if indices and (max(indices) >= len(dataset) or min(indices) < 0):
        raise UnsupportedRunError(f"--indices must index the {len(dataset)} {args.split} cameras")
    args.output_dir.mkdir(parents=True, exist_ok=True)
    written = []
    seconds = 0.0
    for i in track(indices, f"uncertainty ({args.split} cameras)", enabled=args.progress):
        camera = dataset.cameras[i : i + 1].to(model.device)
        try:
            out = render_uncertainty(model, camera, posterior, chunk=args.chunk, volume=args.volume)
        except DataError as err:
            raise UnsupportedRunError(f"--volume {args.volume}: {err}") from err
        arrays = {k: v.numpy() for k, v in out.items()}
        path = args.output_dir / f"{args.split}_{i:04d}.npz"
        np.savez_compressed(path, **arrays)
        save_map(args.output_dir / f"{args.split}_{i:04d}_depth_std.png", arrays["depth_std"][..., 0], DEPTH_STD_LABEL)
        save_map(args.output_dir / f"{args.split}_{i:04d}_rgb_std.png", arrays["rgb_std"].mean(-1), RGB_STD_LABEL)
        width = arrays["depth_interval_90"][..., 1] - arrays["depth_interval_90"][..., 0]
        save_map(args.output_dir / f"{args.split}_{i:04d}_depth_interval90.png", width, DEPTH_INTERVAL_LABEL)
        written.append(path)
        seconds += float(out["seconds"])
    print(f"wrote {len(written)} cameras to {args.output_dir} ({seconds / max(len(written), 1):.1f} s per camera)")
    return written
