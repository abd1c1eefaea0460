"""Fit, save and load the post-hoc Laplace posterior of a trained nerfstudio pipeline over the perturbation grid.

:func:`fit_laplace` takes the diagonal GGN of the whole training set's colour likelihood
(:func:`~prob3d_plugins.laplace.curvature.accumulate_curvature`: every training ray, or ``num_batches`` random
training batches scaled to the full set, with its Monte-Carlo error) and the noise variance (the rays' mean squared
colour residual). The prior precision is fixed, or chosen on held-out *training* views: the training images
``heldout_images`` (by default :func:`default_heldout_views`, about one in eight) are left out of a second curvature
``h_fit``, and ``lambda`` maximises the held-out log-likelihood of those views' pixels under ``N(0, 1 / (h_fit +
lambda))`` (:func:`~prob3d_plugins.laplace.laplace.interior_prior_precision`, on a log grid widened until the choice
is interior; a one-line warning if it is not). The evaluation views are never used. The posterior then uses ``h``
(every view) with that ``lambda``. :func:`fit_posterior` adds ``prob3d-uncertainty``'s checks and defaults, and
:func:`fit_to_file` (settings :class:`FitArgs`) is that command's work: load a run, fit, save the posterior and a JSON
summary (the chosen ``lambda``, the grid, the scores, the MAP check of
:func:`~prob3d_plugins.laplace.laplace.map_check`) beside it.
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
from prob3d_plugins.common.files import atomic_save, atomic_write_json
from prob3d_plugins.laplace.curvature import accumulate_curvature, sampling_masks, training_rays
from prob3d_plugins.laplace.jacobians import perturbed_fields, ray_jacobians
from prob3d_plugins.laplace.laplace import (
    heldout_log_likelihood,
    interior_prior_precision,
    linearised_variance,
    map_check,
    posterior_variance,
)
from prob3d_plugins.laplace.methods import UnsupportedRunError, load_pipeline
from prob3d_plugins.laplace.perturbation_grid import GridGeometry, grid_geometry_for

DEFAULT_PRIOR_PRECISIONS = tuple(float(x) for x in np.logspace(-2, 8, 21))
"""Candidate prior precisions (per offset coordinate, in 1 / scene-unit^2) for the held-out choice (widened
automatically while the best one is at an end)."""


@dataclass
class LaplacePosterior:
    """The diagonal Laplace posterior ``N(0, diag(1 / (h + lambda)))`` over the grid offsets (eq. 2.3)."""

    geometry: GridGeometry
    """Where the grid lies."""
    h: Tensor
    """[V * 3] diagonal GGN of the whole training set's colour likelihood (already divided by ``noise_var``)."""
    noise_var: float
    """Colour noise variance ``sigma_n^2``."""
    prior_precision: float
    """``lambda = sigma_prior^-2``."""
    num_rays: int = 0
    """Training rays whose Jacobians were taken."""
    info: dict = field(default_factory=dict)
    """How it was made (method, timings, the held-out views and scores, the training set's ray count)."""
    h_stderr: Optional[Tensor] = None
    """[V * 3] Monte-Carlo standard error of ``h`` (zeros: every training ray was used; None: not recorded)."""
    backgrounds: list = field(default_factory=list)
    """Disentangled runs: the posterior of each background volume (object 1 first) over offsets of its own, from
    its masked likelihood (eq 6.1), with the same grid and prior precision; empty for other runs."""

    def volume(self, k: int) -> LaplacePosterior:
        """Volume ``k``'s posterior: this one for 0 (the field), background ``k`` for ``k >= 1``."""
        if k == 0:
            return self
        if not 1 <= k <= len(self.backgrounds):
            raise DataError(f"this posterior has {len(self.backgrounds)} background volume(s), not {k}")
        return self.backgrounds[k - 1]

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
        """Atomic write of a torch file (refuses to replace an existing file unless ``overwrite``); the curvature
        vectors are stored as their non-zero entries (the touched vertices: a 256^3 grid's file stays small)."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise OutputExistsError(f"{path} exists (pass --overwrite to replace it)")
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "format": "prob3d-laplace-v1",
            "resolution": self.geometry.resolution,
            "aabb": self.geometry.aabb.cpu(),
            "contracted": self.geometry.spatial_distortion is not None,
            "h": _sparse(self.h),
            "noise_var": self.noise_var,
            "prior_precision": self.prior_precision,
            "num_rays": self.num_rays,
            "info": self.info,
            "h_stderr": None if self.h_stderr is None else _sparse(self.h_stderr),
            "backgrounds": [
                {
                    "h": _sparse(b.h),
                    "h_stderr": _sparse(b.h_stderr),
                    "noise_var": b.noise_var,
                    "num_rays": b.num_rays,
                    "info": b.info,
                }
                for b in self.backgrounds
            ],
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
        lam = float(data["prior_precision"])
        size = geometry.num_vertices * 3
        backgrounds = [
            cls(
                geometry,
                _dense(b["h"], size),
                float(b["noise_var"]),
                lam,
                int(b["num_rays"]),
                dict(b.get("info", {})),
                _dense(b["h_stderr"], size),
            )
            for b in data.get("backgrounds", [])
        ]
        return cls(
            geometry,
            _dense(data["h"], size),
            float(data["noise_var"]),
            lam,
            int(data["num_rays"]),
            dict(data["info"]),
            None if data.get("h_stderr") is None else _dense(data["h_stderr"], size),
            backgrounds,
        )


def _sparse(values: Tensor) -> dict:
    """A mostly-zero vector as its non-zero entries (the touched vertices of a fine grid): ``{"size", "index",
    "values"}``."""
    index = values.nonzero()[:, 0]
    return {"size": len(values), "index": index.cpu(), "values": values[index].double().cpu()}


def _dense(stored, size: int) -> Tensor:
    """The float64 vector of :func:`_sparse` (or a dense tensor, as files before issue 33 hold it)."""
    if isinstance(stored, Tensor):
        return stored.double()
    if int(stored["size"]) != size:
        raise DataError(f"the posterior file holds {stored['size']} parameters, the grid has {size}")
    out = torch.zeros(size, dtype=torch.float64)
    out[stored["index"]] = stored["values"].double()
    return out


def default_heldout_views(num_train_images: int) -> tuple[int, ...]:
    """About one training image in eight (at least one), evenly spread and away from the ends of the capture: the
    views held out of ``h_fit`` to choose the prior precision on."""
    if num_train_images < 2:
        raise UnsupportedRunError(
            f"the run has {num_train_images} training image(s): choosing the prior precision needs at least 2 "
            "(one held out); pass --prior-precision"
        )
    k = max(1, round(num_train_images / 8))
    return tuple(sorted({int(round(x)) for x in np.linspace(0, num_train_images - 1, k + 2)[1:-1]}))


def heldout_jacobians(
    pipeline, indices: Sequence[int], geometry: GridGeometry, rays_per_image: Optional[int] = 4096, chunk: int = 1024
):
    """Colour Jacobians and residuals of the pixels of the pipeline's *training* images ``indices`` (inside their
    sampling masks; at most ``rays_per_image`` of them per image, drawn without replacement with a fixed seed; None:
    every pixel): ``(ray_index, param_index, values [M, 3], residuals [N, 3])``."""
    model = pipeline.model
    dataset = pipeline.datamanager.train_dataset
    generator = torch.Generator().manual_seed(0)
    rays_all, params_all, vals_all, res_all = [], [], [], []
    offset = 0
    for i in indices:
        bundle = training_rays(dataset, int(i), model.device)
        image = dataset.get_image_float32(int(i))[..., :3]
        mask = sampling_masks(dataset, int(i))
        pixels = torch.arange(image.shape[0] * image.shape[1]) if mask is None else mask.reshape(-1).nonzero()[:, 0]
        if rays_per_image is not None and len(pixels) > rays_per_image:
            pixels = pixels[torch.randperm(len(pixels), generator=generator)[:rays_per_image]].sort().values
        bundle, image = bundle.flatten()[pixels.to(model.device)], image.reshape(-1, 3)[pixels]
        for s in range(0, len(bundle), chunk):
            sub = bundle[s : s + chunk]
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
    num_batches: Optional[int] = 50,
    prior_precision: Optional[float] = None,
    heldout_images: Sequence[int] = (),
    candidates: Sequence[float] = DEFAULT_PRIOR_PRECISIONS,
    min_noise_var: float = 1e-4,
    heldout_rays_per_image: Optional[int] = 4096,
) -> LaplacePosterior:
    """The Laplace posterior of a loaded pipeline (module docstring). ``num_batches=None``: the curvature over every
    training ray; else over that many random training batches scaled to the full set. ``prior_precision=None``
    chooses it on the *training* images ``heldout_images`` (required then), which the curvature it is scored with
    leaves out."""
    if prior_precision is None and not heldout_images:
        raise ConfigError("choose the prior precision: give a value or held-out training images")
    model = pipeline.model
    model.eval()
    geometry = grid_geometry_for(model, resolution)
    start = time.perf_counter()
    held = tuple(int(i) for i in heldout_images) if prior_precision is None else ()
    curv = accumulate_curvature(pipeline, geometry, num_batches, held, min_noise_var)
    hessian_seconds = time.perf_counter() - start
    seen = curv.h > 0
    rel = (curv.h_stderr[seen] / curv.h[seen]).median() if bool(seen.any()) else torch.tensor(0.0)
    info: dict = {
        "hessian_seconds": hessian_seconds,
        "num_batches": num_batches,
        "curvature": curv.mode,
        "num_train_rays": curv.num_train_rays,
        "train_mse": curv.train_mse,
        "h_median_relative_stderr": float(rel),
    }
    if prior_precision is None:
        start = time.perf_counter()
        r, p, v, res = (
            t.to(curv.h.device) for t in heldout_jacobians(pipeline, held, geometry, heldout_rays_per_image)
        )

        def score(lam: float) -> float:
            var = linearised_variance(v, r, p, posterior_variance(curv.h_fit, lam), len(res))
            return heldout_log_likelihood(res, var, curv.noise_var)

        prior_precision, grid, scores, at_edge = interior_prior_precision(score, candidates)
        info.update(
            heldout_train_images=list(held),
            heldout_rays=len(res),
            candidates=grid,
            heldout_scores=scores,
            prior_precision_at_edge=at_edge,
            selection_seconds=time.perf_counter() - start,
        )
    info.update(map_check(curv.gradient, curv.h, float(prior_precision)))
    # a random subset's gradient estimate is noisy even at an exact minimum: about sqrt(N / n) posterior stds
    info["map_noise_floor_in_stds"] = 0.0 if curv.mode == "every-ray" else (curv.num_train_rays / curv.num_rays) ** 0.5
    backgrounds = []
    for k in range(1, len(perturbed_fields(model))):  # a disentangled run's background volumes
        bg = accumulate_curvature(pipeline, geometry, num_batches, (), min_noise_var, volume=k)
        backgrounds.append(
            LaplacePosterior(
                geometry,
                bg.h,
                bg.noise_var,
                float(prior_precision),
                bg.num_rays,
                {"num_train_rays": bg.num_train_rays},
                bg.h_stderr,
            )
        )
        info[f"background_{k}_noise_var"] = bg.noise_var
    return LaplacePosterior(
        geometry, curv.h, curv.noise_var, float(prior_precision), curv.num_rays, info, curv.h_stderr, backgrounds
    )


@dataclass
class FitArgs:
    """Arguments of ``prob3d-uncertainty``."""

    load_config: Path
    """The ``config.yml`` of a trained run."""
    output_path: Path = Path("laplace.pt")
    """Where to write the posterior (a torch file); a JSON summary (the chosen prior precision, its grid and held-out
    scores, the curvature's Monte-Carlo error) goes beside it with the suffix ``.json``."""
    resolution: int = 32
    """Cells per axis of the perturbation grid."""
    num_batches: Optional[int] = 50
    """Random batches of the run's training rays (its own batch size) whose curvature, scaled to the whole training
    set, estimates the full-data curvature; None: every training ray (exact, one epoch of Jacobians)."""
    prior_precision: Optional[float] = None
    """Prior precision lambda (1 / scene-unit^2); None: choose it on held-out training images (``--heldout-images``)."""
    heldout_images: Optional[Tuple[int, ...]] = None
    """Training images held out of the curvature that the prior precision is scored with (default: about one in
    eight, evenly spread). The evaluation images are never used."""
    overwrite: bool = False
    """Replace existing output files."""


def fit_posterior(
    pipeline,
    resolution: int = 32,
    num_batches: Optional[int] = 50,
    prior_precision: Optional[float] = None,
    heldout_images: Optional[Sequence[int]] = None,
):
    """:func:`fit_laplace` of a loaded pipeline with ``prob3d-uncertainty``'s checks and defaults (the prior
    precision chosen on :func:`default_heldout_views` of the training images unless given)."""
    if resolution < 1 or (num_batches is not None and num_batches < 1):
        raise UnsupportedRunError("--resolution and --num-batches must be positive")
    heldout: Sequence[int] = ()
    if prior_precision is None:
        n = len(pipeline.datamanager.train_dataset)
        heldout = tuple(heldout_images) if heldout_images is not None else default_heldout_views(n)
        if not heldout or max(heldout) >= n or min(heldout) < 0 or len(set(heldout)) >= n:
            raise UnsupportedRunError(f"--heldout-images must index some, not all, of the {n} training images")
    start = time.perf_counter()
    posterior = fit_laplace(pipeline, resolution, num_batches, prior_precision, heldout)
    posterior.info["total_seconds"] = time.perf_counter() - start
    return posterior


def summary(posterior: LaplacePosterior) -> dict:
    """The JSON summary of a fit: the prior precision (and how it was chosen), noise, rays, Monte-Carlo error,
    seconds."""
    keys = (
        "config",
        "curvature",
        "num_batches",
        "num_train_rays",
        "h_median_relative_stderr",
        "heldout_train_images",
        "heldout_rays",
        "candidates",
        "heldout_scores",
        "prior_precision_at_edge",
        "map_gradient_norm",
        "map_newton_step_rms",
        "map_newton_step_in_stds_median",
        "map_newton_step_in_stds_max",
        "map_noise_floor_in_stds",
        "hessian_seconds",
        "selection_seconds",
        "total_seconds",
    )
    return {
        "prior_precision": posterior.prior_precision,
        "noise_var": posterior.noise_var,
        "num_rays": posterior.num_rays,
        "resolution": posterior.geometry.resolution,
        **{k: posterior.info[k] for k in keys if k in posterior.info},
    }


def fit_to_file(args: FitArgs) -> dict:
    """``prob3d-uncertainty``'s work: fit the posterior of ``args.load_config``, save it to ``args.output_path`` and
    its :func:`summary` beside it (``.json``); return the short summary the command prints."""
    json_path = args.output_path.with_suffix(".json")
    for path in (args.output_path, json_path):
        if path.exists() and not args.overwrite:
            raise UnsupportedRunError(f"{path} exists (pass --overwrite to replace it)")
    if args.resolution < 1 or (args.num_batches is not None and args.num_batches < 1):
        raise UnsupportedRunError("--resolution and --num-batches must be positive")
    _, pipeline, _ = load_pipeline(args.load_config)
    posterior = fit_posterior(pipeline, args.resolution, args.num_batches, args.prior_precision, args.heldout_images)
    posterior.info["config"] = str(args.load_config)
    posterior.save(args.output_path, overwrite=args.overwrite)
    atomic_write_json(json_path, summary(posterior), indent=2)
    return {
        "prior_precision": posterior.prior_precision,
        "noise_var": posterior.noise_var,
        "num_rays": posterior.num_rays,
        **{k: posterior.info[k] for k in ("hessian_seconds", "total_seconds")},
    }
