"""The data pass of the Laplace fit: the diagonal GGN of the *whole* training set's colour likelihood.

The curvature of eq. (2.3) is a sum over every training ray, ``h_j = sum_{r in D} sum_c J_rcj^2 / sigma_n^2``
(:func:`~prob3d_plugins.laplace.laplace.diagonal_ggn`), so the posterior is a property of the data and the trained
run, not of how many rays a command happened to look at. :func:`accumulate_curvature` gets it in one of two ways:

- **every training ray** (``num_batches=None``): every pixel of every training image (inside its sampling mask, if
  the data set has masks), in chunks of the run's training batch size: exact, and as slow as one epoch of
  Jacobians;
- **a random subset scaled to the full set** (``num_batches=B``, the default of ``prob3d-uncertainty``): ``B`` of the
  run's own training batches (``datamanager.next_train``: pixels drawn uniformly, with replacement, over the training
  images' sampling masks), each batch's sum scaled by ``N / n_b`` (``N`` training rays in all, ``n_b`` in the
  batch), then averaged over the batches. Each scaled batch sum is an unbiased estimate of the full sum, so the
  estimate does not depend on ``B`` beyond its Monte-Carlo error, which is reported (``h_stderr``: the standard
  error of the mean over the batches, per parameter).

(A raw sum over ``B`` batches, the curvature before issue 33, grows like ``B``: every std shrank like
``1 / sqrt(B)`` and every interval, coverage and clean-up mask moved with the flag.)

Held-out training views (the prior precision's split, :mod:`prob3d_plugins.laplace.posterior`): the same pass also
returns ``h_fit``, the curvature of the training rays of the *other* views, scaled to those views' ray count, so
that ``lambda`` can be scored on views the curvature did not see. The posterior itself uses ``h`` (every view).

MAP check (issue 33): the Laplace approximation expands the loss around a minimum, where its gradient
``g_j = sum_r sum_c (f_rc - c_rc) J_rcj / sigma_n^2`` is zero. The same pass estimates ``g`` (scaled like ``h``), so
that :func:`~prob3d_plugins.laplace.laplace.map_check` can say how far the optimum of the quadratic model lies from
the trained model, in posterior stds.

Disentangled runs (``volume=k >= 1``): background volume ``k`` has offsets and a curvature of its own, from the
likelihood it was trained with (eq 6.1): its render ``rgb_background`` on the training rays outside object ``k``'s
mask (the batch's ``fg_mask``), each ray weighted by ``1 - fg_mask_k``, with a noise variance of its own.

The noise variance ``sigma_n^2`` is the mean squared colour residual of the rays seen (its maximum-likelihood value).
The model is in eval mode (no training-only randomness) and its weights are not touched. Each batch is accumulated
over the parameters it touches only (no dense temporary per batch), so a 256^3 grid (Bayes' Rays' resolution: 257^3
x 3 parameters, 0.4 GB per float64 vector, four of them) fits in a few GB.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Optional, Sequence

import torch
from nerfstudio.cameras.rays import RayBundle
from torch import Tensor

from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.laplace.jacobians import ray_jacobians
from prob3d_plugins.laplace.perturbation_grid import GridGeometry


def sampling_masks(dataset, index: int) -> Optional[Tensor]:
    """``[H, W]`` bool mask of the pixels nerfstudio's pixel sampler draws from in training image ``index`` (None:
    every pixel; the data set has no masks)."""
    if dataset._dataparser_outputs.mask_filenames is None:
        return None
    return dataset.get_data(index)["mask"][..., 0].bool()


def training_rays(dataset, index: int, device) -> RayBundle:
    """``[H, W]`` rays of training image ``index``, their ``camera_indices`` that image's (as in training)."""
    bundle = dataset.cameras[index : index + 1].to(device).generate_rays(camera_indices=0, keep_shape=True)
    bundle.camera_indices = torch.full_like(bundle.camera_indices, index)
    return bundle


def training_ray_counts(dataset) -> Tensor:
    """``[num_images]`` number of training rays of each training image (pixels inside its sampling mask)."""
    counts = []
    for i in range(len(dataset)):
        mask = sampling_masks(dataset, i)
        if mask is None:
            counts.append(int(dataset.cameras.height[i]) * int(dataset.cameras.width[i]))
        else:
            counts.append(int(mask.sum()))
    return torch.tensor(counts, dtype=torch.long)


@dataclass
class CurvatureEstimate:
    """The diagonal GGN of the training set (module docstring) and what it was estimated from."""

    h: Tensor
    """[P] curvature of every training ray's colour likelihood (divided by ``noise_var``)."""
    h_stderr: Tensor
    """[P] Monte-Carlo standard error of ``h`` (zeros when every ray was used)."""
    h_fit: Tensor
    """[P] curvature of the training rays outside the held-out views, scaled to those views (``h`` if none)."""
    gradient: Tensor
    """[P] gradient of the training set's colour loss at the trained model (``theta = 0``), divided by ``noise_var``."""
    noise_var: float
    """``sigma_n^2``: the rays' mean squared colour residual (at least ``min_noise_var``)."""
    train_mse: float
    """The rays' mean squared colour residual."""
    num_rays: int
    """Training rays whose Jacobians were taken."""
    num_train_rays: int
    """``N``: training rays in the whole training set (the sum is scaled to these)."""
    mode: str
    """``"every-ray"`` or ``"random-subset"``."""


def _every_ray_batches(pipeline, batch_size: int) -> Iterator[tuple]:
    """(ray bundle, target colours, foreground masks or None) chunks covering every training ray once."""
    dataset = pipeline.datamanager.train_dataset
    device = pipeline.model.device
    for i in range(len(dataset)):
        bundle = training_rays(dataset, int(i), device)
        data = dataset.get_data(i)
        image, fg = data["image"][..., :3], data.get("fg_mask")
        mask = sampling_masks(dataset, i)
        if mask is None:
            bundle, image = bundle.flatten(), image.reshape(-1, 3)
            fg = None if fg is None else fg.reshape(-1, fg.shape[-1])
        else:
            bundle, image, fg = bundle[mask.to(device)], image[mask], None if fg is None else fg[mask]
        for s in range(0, len(bundle), batch_size):
            yield bundle[s : s + batch_size], image[s : s + batch_size], None if fg is None else fg[s : s + batch_size]


def _random_batches(pipeline, num_batches: int) -> Iterator[tuple]:
    for step in range(num_batches):
        ray_bundle, batch = pipeline.datamanager.next_train(step)
        yield ray_bundle, batch["image"][..., :3], batch.get("fg_mask")


def accumulate_curvature(
    pipeline,
    geometry: GridGeometry,
    num_batches: Optional[int] = 50,
    heldout_images: Sequence[int] = (),
    min_noise_var: float = 1e-4,
    volume: int = 0,
) -> CurvatureEstimate:
    """The training set's diagonal GGN over ``geometry``'s offsets (module docstring): every training ray
    (``num_batches=None``) or ``num_batches`` random training batches scaled to the full set; ``h_fit`` leaves out
    the rays of the training images ``heldout_images``; ``volume``: 0, the field, or a disentangled run's background
    volume ``k`` (its masked likelihood)."""
    model = pipeline.model
    model.eval()
    dataset = pipeline.datamanager.train_dataset
    counts = training_ray_counts(dataset)
    held = torch.zeros(len(counts), dtype=torch.bool)
    held[list(heldout_images)] = True
    if bool(held.all()):
        raise ConfigError("every training image is held out: keep at least one for the curvature")
    n_all, n_fit = int(counts.sum()), int(counts[~held].sum())
    num_params = geometry.num_vertices * 3
    dev = model.device
    total = torch.zeros(num_params, dtype=torch.float64, device=dev)
    squares = torch.zeros_like(total)
    fit = torch.zeros_like(total)
    grad = torch.zeros_like(total)
    sse, values, rays, fit_rays, batches = 0.0, 0.0, 0, 0, 0
    every = num_batches is None
    if every:
        size = int(pipeline.datamanager.config.train_num_rays_per_batch)
        source = _every_ray_batches(pipeline, size)
    else:
        if num_batches < 1:
            raise ConfigError("the number of training batches must be positive")
        source = _random_batches(pipeline, num_batches)
    held_dev = held.to(dev)
    for ray_bundle, image, fg_mask in source:
        jac = ray_jacobians(model, ray_bundle, geometry, with_depth=False, volume=volume)
        n_b = len(ray_bundle)
        if volume == 0:
            weight = torch.ones(n_b, dtype=torch.float64, device=dev)
        elif fg_mask is None:
            raise ConfigError("a background volume's curvature needs the foreground masks (fg_mask) of its data")
        else:
            weight = 1.0 - fg_mask[..., volume - 1].reshape(-1).double().to(dev)
        g2 = (jac.values[:, :3] ** 2).sum(dim=-1) * weight[jac.ray_index]
        touched, where = torch.unique(jac.param_index, return_inverse=True)  # the batch's parameters only
        batch_sum = torch.zeros(len(touched), dtype=total.dtype, device=dev).index_add_(0, where, g2)
        cams = ray_bundle.camera_indices.reshape(-1).long().to(dev)
        in_fit = ~held_dev[cams]
        keep = in_fit[jac.ray_index]
        fit.index_add_(0, jac.param_index[keep], g2[keep])
        image = image.to(jac.rgb)
        residual = (jac.rgb - image).double() * weight[:, None]  # (f - c), zero on the rays out of the likelihood
        grad.index_add_(0, jac.param_index, (jac.values[:, :3] * residual[jac.ray_index]).sum(dim=-1))
        if every:
            total.index_add_(0, touched, batch_sum)
        else:
            scaled = batch_sum * (n_all / n_b)
            total.index_add_(0, touched, scaled)
            squares.index_add_(0, touched, scaled**2)
        sse += float((residual**2).sum())
        values += 3 * float(weight.sum())
        rays += n_b
        fit_rays += int(in_fit.sum())
        batches += 1
    if every:
        h_raw, stderr = total, torch.zeros_like(total)
        h_fit_raw = fit
    else:
        h_raw = total / batches
        var = (squares / batches - h_raw**2).clamp_min(0) * batches / max(batches - 1, 1)
        stderr = (var / batches).sqrt()
        h_fit_raw = fit * (n_fit / max(fit_rays, 1))
    grad_scale = 1.0 if every else n_all / max(rays, 1)
    train_mse = sse / max(values, 1)
    noise_var = max(train_mse, min_noise_var)
    return CurvatureEstimate(
        h=h_raw / noise_var,
        h_stderr=stderr / noise_var,
        h_fit=h_fit_raw / noise_var if held.any() else h_raw / noise_var,
        gradient=grad * grad_scale / noise_var,
        noise_var=noise_var,
        train_mse=train_mse,
        num_rays=rays,
        num_train_rays=n_all,
        mode="every-ray" if every else "random-subset",
    )
