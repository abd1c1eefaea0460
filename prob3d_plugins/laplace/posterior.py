"""Fit, save and load the post-hoc Laplace posterior of a trained nerfstudio pipeline over the perturbation grid.

:func:`fit_laplace` walks ``num_batches`` batches of the pipeline's own training rays (``datamanager.next_train``,
the rays and batch size it was trained with), takes each ray's colour Jacobian (:func:`ray_jacobians`) and
accumulates the diagonal GGN (:func:`~prob3d_plugins.laplace.laplace.diagonal_ggn`); the noise variance is the
mean squared colour residual of those rays; the prior precision is fixed or chosen on held-out images
(:func:`~prob3d_plugins.laplace.laplace.select_prior_precision`). The model is in eval mode (its evaluation
background colour, no training-only randomness) and its weights are not touched. :func:`fit_posterior` adds
``prob3d-uncertainty``'s checks and defaults, and :func:`fit_to_file` (settings :class:`FitArgs`) is that command's
work: load a run, fit, save.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor, nn

from prob3d_plugins.common.errors import ConfigError, DataError, MissingFileError, OutputExistsError
from prob3d_plugins.common.files import atomic_save
from prob3d_plugins.laplace.jacobians import ray_jacobians
from prob3d_plugins.laplace.laplace import posterior_variance, select_prior_precision
from prob3d_plugins.laplace.methods import UnsupportedRunError, load_pipeline
from prob3d_plugins.laplace.perturbation_grid import GridGeometry, grid_geometry_for

DEFAULT_PRIOR_PRECISIONS = tuple(float(x) for x in np.logspace(-2, 6, 17))
"""Candidate prior precisions (per offset coordinate, in 1 / scene-unit^2) for the held-out choice."""


@dataclass
class LaplacePosterior:
    """The diagonal Laplace posterior ``N(0, diag(1 / (h + lambda)))`` over the grid offsets (eq. 2.3)."""

    geometry: GridGeometry
    """Where the grid lies."""
    h: Tensor
    """[V * 3] diagonal GGN of the training rays' colour likelihood (already divided by ``noise_var``)."""
    noise_var: float
    """Colour noise variance ``sigma_n^2``."""
    prior_precision: float
    """``lambda = sigma_prior^-2``."""
    num_rays: int = 0
    """Training rays accumulated."""
    info: dict = field(default_factory=dict)
    """How it was made (method, timings, the held-out scores)."""

    @property
    def variance(self) -> Tensor:
        """[V * 3] marginal posterior variances of the offsets."""
        return posterior_variance(self.h, self.prior_precision)

    def vertex_std(self) -> Tensor:
        """[V] spatial uncertainty of each vertex: the root of the trace of its 3x3 posterior covariance block."""
        return self.variance.reshape(-1, 3).sum(dim=-1).sqrt()

    def relative_std(self) -> Tensor:
        """[V] :meth:`vertex_std` over the prior's, in [0, 1] (1 = the data did not constrain this vertex)."""
        return self.vertex_std() * (self.prior_precision / 3.0) ** 0.5

    def spatial_std(self, positions: Tensor, relative: bool = False) -> Tensor:
        """Spatial uncertainty at world positions ``[..., 3]`` (trilinear in the variance)."""
        v = (self.relative_std() if relative else self.vertex_std()) ** 2
        return self.geometry.interpolate(v.to(positions.device, positions.dtype), positions).clamp_min(0).sqrt()

    def save(self, path: Path, overwrite: bool = False) -> None:
        """Atomic write of a torch file (refuses to replace an existing file unless ``overwrite``)."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise OutputExistsError(f"{path} exists (pass --overwrite to replace it)")
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "format": "prob3d-laplace-v1",
            "resolution": self.geometry.resolution,
            "aabb": self.geometry.aabb.cpu(),
            "contracted": self.geometry.spatial_distortion is not None,
            "h": self.h.cpu(),
            "noise_var": self.noise_var,
            "prior_precision": self.prior_precision,
            "num_rays": self.num_rays,
            "info": self.info,
        }
        atomic_save(payload, path)

    @classmethod
    def load(cls, path: Path, model: nn.Module) -> LaplacePosterior:
        """Read a file written by :meth:`save` for ``model`` (its field's contraction is reused)."""
        path = Path(path)
        if not path.is_file():
            raise MissingFileError(f"{path}: no such Laplace file (write one with prob3d-uncertainty)")
        data = torch.load(path, map_location="cpu", weights_only=False)
        if not isinstance(data, dict) or data.get("format") != "prob3d-laplace-v1":
            raise DataError(f"{path}: not a prob3d-uncertainty Laplace file")
        geometry = grid_geometry_for(model, int(data["resolution"]))
        if data["contracted"] != (geometry.spatial_distortion is not None):
            raise DataError(f"{path}: made for a model {'with' if data['contracted'] else 'without'} contraction")
        geometry.aabb = data["aabb"].float()
        return cls(
            geometry,
            data["h"].double(),
            float(data["noise_var"]),
            float(data["prior_precision"]),
            int(data["num_rays"]),
            dict(data["info"]),
        )


def _chunks(ray_bundle, chunk: int):
    n = len(ray_bundle)
    for s in range(0, n, chunk):
        yield s, ray_bundle[s : min(n, s + chunk)]


def heldout_jacobians(pipeline, indices: Sequence[int], geometry: GridGeometry, chunk: int = 1024):
    """Colour Jacobians and residuals of every pixel of the pipeline's eval images ``indices``."""
    model = pipeline.model
    dataset = pipeline.datamanager.eval_dataset
    rays_all, params_all, vals_all, res_all = [], [], [], []
    offset = 0
    for i in indices:
        cam = dataset.cameras[i : i + 1].to(model.device)
        bundle = cam.generate_rays(camera_indices=0, keep_shape=True).flatten()
        image = dataset.get_image_float32(i)
        image = image.reshape(-1, image.shape[-1])[..., :3]
        for s, sub in _chunks(bundle, chunk):
            jac = ray_jacobians(model, sub, geometry, with_depth=False)
            rays_all.append(jac.ray_index + offset + s)
            params_all.append(jac.param_index)
            vals_all.append(jac.values[:, :3])
            res_all.append(jac.rgb.cpu() - image[s : s + len(sub)])
        offset += len(bundle)
    return torch.cat(rays_all), torch.cat(params_all), torch.cat(vals_all), torch.cat(res_all)


def fit_laplace(
    pipeline,
    resolution: int = 32,
    num_batches: int = 50,
    prior_precision: Optional[float] = None,
    heldout_indices: Sequence[int] = (),
    candidates: Sequence[float] = DEFAULT_PRIOR_PRECISIONS,
    min_noise_var: float = 1e-4,
) -> LaplacePosterior:
    """The Laplace posterior of a loaded pipeline (module docstring). ``prior_precision=None`` chooses it on the
    eval images ``heldout_indices`` (required then)."""
    if prior_precision is None and not heldout_indices:
        raise ConfigError("choose the prior precision: give a value or held-out images")
    model = pipeline.model
    model.eval()
    geometry = grid_geometry_for(model, resolution)
    num_params = geometry.num_vertices * 3
    h_raw = torch.zeros(num_params, dtype=torch.float64, device=model.device)
    sse, count, num_rays = 0.0, 0, 0
    start = time.perf_counter()
    for step in range(num_batches):
        ray_bundle, batch = pipeline.datamanager.next_train(step)
        jac = ray_jacobians(model, ray_bundle, geometry, with_depth=False)
        h_raw.index_add_(0, jac.param_index, (jac.values[:, :3] ** 2).sum(dim=-1))
        image = batch["image"].to(jac.rgb)[..., :3]
        sse += float(((jac.rgb - image) ** 2).sum())
        count += image.numel()
        num_rays += len(image)
    hessian_seconds = time.perf_counter() - start
    noise_var = max(sse / max(count, 1), min_noise_var)
    h = h_raw / noise_var
    info: dict = {"hessian_seconds": hessian_seconds, "num_batches": num_batches, "train_mse": sse / max(count, 1)}
    if prior_precision is None:
        start = time.perf_counter()
        r, p, v, res = heldout_jacobians(pipeline, heldout_indices, geometry)
        prior_precision, scores = select_prior_precision(
            candidates, h, v.to(h.device), r.to(h.device), p.to(h.device), res.to(h.device), noise_var
        )
        info.update(
            heldout_indices=list(heldout_indices),
            candidates=list(candidates),
            heldout_scores=scores,
            selection_seconds=time.perf_counter() - start,
        )
    return LaplacePosterior(geometry, h, noise_var, float(prior_precision), num_rays, info)


@dataclass
class FitArgs:
    """Arguments of ``prob3d-uncertainty``."""

    load_config: Path
    """The ``config.yml`` of a trained run."""
    output_path: Path = Path("laplace.pt")
    """Where to write the posterior (a torch file)."""
    resolution: int = 32
    """Cells per axis of the perturbation grid."""
    num_batches: int = 50
    """Batches of the run's training rays (its own batch size) accumulated into the curvature."""
    prior_precision: Optional[float] = None
    """Prior precision lambda (1 / scene-unit^2); None: choose it on held-out images (``--heldout-images``)."""
    heldout_images: Optional[Tuple[int, ...]] = None
    """Eval-split images used to choose the prior precision (default: the even-indexed ones)."""
    overwrite: bool = False
    """Replace an existing output file."""


def fit_posterior(
    pipeline,
    resolution: int = 32,
    num_batches: int = 50,
    prior_precision: Optional[float] = None,
    heldout_images: Optional[Sequence[int]] = None,
):
    """:func:`fit_laplace` of a loaded pipeline with ``prob3d-uncertainty``'s checks and defaults (the prior
    precision chosen on the even-indexed eval images unless given)."""
    if resolution < 1 or num_batches < 1:
        raise UnsupportedRunError("--resolution and --num-batches must be positive")
    heldout: Sequence[int] = ()
    if prior_precision is None:
        n = len(pipeline.datamanager.eval_dataset)
        heldout = heldout_images if heldout_images is not None else tuple(range(0, n, 2))
        if not heldout or max(heldout) >= n or min(heldout) < 0:
            raise UnsupportedRunError(f"--heldout-images must index the {n} eval images")
    start = time.perf_counter()
    posterior = fit_laplace(pipeline, resolution, num_batches, prior_precision, heldout)
    posterior.info["total_seconds"] = time.perf_counter() - start
    return posterior


def fit_to_file(args: FitArgs) -> dict:
    """``prob3d-uncertainty``'s work: fit the posterior of ``args.load_config`` and save it to ``args.output_path``;
    return a summary (prior precision, noise variance, rays, seconds)."""
    if args.output_path.exists() and not args.overwrite:
        raise UnsupportedRunError(f"{args.output_path} exists (pass --overwrite to replace it)")
    if args.resolution < 1 or args.num_batches < 1:
        raise UnsupportedRunError("--resolution and --num-batches must be positive")
    _, pipeline, _ = load_pipeline(args.load_config)
    posterior = fit_posterior(pipeline, args.resolution, args.num_batches, args.prior_precision, args.heldout_images)
    posterior.info["config"] = str(args.load_config)
    posterior.save(args.output_path, overwrite=args.overwrite)
    return {
        "prior_precision": posterior.prior_precision,
        "noise_var": posterior.noise_var,
        "num_rays": posterior.num_rays,
        **{k: posterior.info[k] for k in ("hessian_seconds", "total_seconds")},
    }
