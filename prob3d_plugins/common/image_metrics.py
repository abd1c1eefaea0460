"""The image metrics of prob3d, one definition each.

:func:`ssim`: torchmetrics' SSIM with its defaults, the one ``ns-eval`` reports.

:func:`psnr`: the one PSNR of prob3d: ``-10 log10(MSE / data_range^2)`` over all pixels and channels (nerfstudio's and
torchmetrics' definition), optionally restricted to a pixel mask.

Every module that reports a PSNR (the removal and uncertainty evaluations, the protocol's ``psnr_unmasked``, the
models' training metrics, the benchmarks) calls :func:`psnr` or :func:`psnr_from_mse`. The MSE is floored at
:data:`MIN_MSE` so that a perfect image gives 100 dB instead of infinity. The Nerfbusters protocol's masked PSNR
(:func:`prob3d_plugins.protocol.metrics.masked_psnr`) is a different quantity, the mean over colour
channels of per-channel PSNRs, and stays separate (it calls :func:`psnr_from_mse` per channel).

The masked image metrics as the released Nerfbusters code computes them (:func:`masked_psnr`, :func:`masked_ssim`,
:func:`masked_lpips`: render and GT multiplied by the mask first, maps averaged over the mask) and our in-context
variants live here too, because the two-video protocol and the disentanglement's in-mask scores both use them.
Images are (H, W, 3) in [0, 1], masks (H, W) bool; a metric over an empty mask is NaN.
"""

from __future__ import annotations

import math
from typing import Callable, Optional, Union

import numpy as np
import torch
from torch import Tensor
from torchmetrics.functional.image import structural_similarity_index_measure

from prob3d_plugins.common.errors import DataError

__all__ = [
    "MIN_MSE",
    "NAN",
    "lpips_in_context",
    "masked_lpips",
    "masked_mean",
    "masked_psnr",
    "masked_ssim",
    "psnr",
    "psnr_from_mse",
    "ssim",
    "ssim_in_context",
    "ssim_map",
]

MIN_MSE = 1e-10
"""Floor of the mean squared error (a perfect image scores ``-10 log10(1e-10)`` = 100 dB at data range 1)."""

ArrayLike = Union[Tensor, np.ndarray]

NAN = float("nan")
"""A metric over an empty mask (left out of averages)."""


def psnr_from_mse(mse: Union[Tensor, float], data_range: float = 1.0, min_mse: float = MIN_MSE) -> Union[Tensor, float]:
    """``-10 log10(max(mse, min_mse)) + 20 log10(data_range)``: a tensor (elementwise, differentiable, on its
    device) for a tensor ``mse``, else a float."""
    offset = 20.0 * math.log10(data_range)
    if isinstance(mse, Tensor):
        return -10.0 * torch.log10(mse.clamp_min(min_mse)) + offset
    return float(-10.0 * math.log10(max(float(mse), min_mse)) + offset)


def psnr(
    pred: ArrayLike, gt: ArrayLike, mask: Optional[ArrayLike] = None, data_range: float = 1.0
) -> Union[Tensor, float]:
    """PSNR of ``pred`` against ``gt`` (same shape, e.g. ``[H, W, 3]``) over all pixels and channels, or only over
    the pixels where the boolean ``mask`` (the leading dimensions, e.g. ``[H, W]``) is true.

    Torch inputs give a 0-dim tensor (so it can be logged or differentiated as nerfstudio's metrics are); NumPy
    inputs a float. The MSE is computed in the inputs' dtype.
    """
    if isinstance(pred, Tensor):
        err = (pred - gt.to(pred)) ** 2
        if mask is not None:
            err = err[torch.as_tensor(mask, device=err.device, dtype=torch.bool)]
        return psnr_from_mse(err.mean(), data_range)
    err = (np.asarray(pred) - np.asarray(gt)) ** 2
    if mask is not None:
        err = err[np.asarray(mask, dtype=bool)]
    return psnr_from_mse(float(np.mean(err)), data_range)


def ssim(pred, truth) -> float:
    """Mean SSIM of images ``[N, H, W, 3]`` or one ``[H, W, 3]`` (numpy or torch, data range 1): torchmetrics'
    ``structural_similarity_index_measure`` with its defaults (11-px Gaussian window, sigma 1.5), as the models'
    ``get_image_metrics_and_images`` compute it for ``ns-eval`` (``kplanes/model.py``, ``triplane/model.py``).
    Images need at least 11 px a side."""
    p = torch.as_tensor(np.asarray(pred) if not isinstance(pred, torch.Tensor) else pred).detach().float().cpu()
    t = torch.as_tensor(np.asarray(truth) if not isinstance(truth, torch.Tensor) else truth).detach().float().cpu()
    if p.dim() == 3:
        p, t = p[None], t[None]
    if min(p.shape[1], p.shape[2]) < 11:
        raise DataError(f"ssim needs images of at least 11 px a side (the 11-px window), got {tuple(p.shape[1:3])}")
    return float(structural_similarity_index_measure(p.permute(0, 3, 1, 2), t.permute(0, 3, 1, 2), data_range=1.0))


def masked_psnr(pred: Tensor, gt: Tensor, mask: Tensor) -> float:
    """PSNR of each colour channel over the masked pixels, averaged over channels (images in [0, 1]).

    Not :func:`prob3d_plugins.common.image_metrics.psnr` with a mask: the Nerfbusters protocol averages the three
    per-channel PSNRs (``mean_c -10 log10(MSE_c)``), which is at least the PSNR of the pooled MSE (Jensen) and equal
    to it only when the channels' errors are equal; its reported numbers use this definition."""
    if not bool(mask.any()):
        return NAN
    err = ((pred[mask] - gt[mask]) ** 2).mean(dim=0)  # (3,) per-channel MSE
    return float(psnr_from_mse(err).mean())


def ssim_map(pred: Tensor, gt: Tensor) -> Tensor:
    """(H, W) SSIM map (torchmetrics' full SSIM image, Gaussian window 11, sigma 1.5), averaged over channels."""
    _, full = structural_similarity_index_measure(
        pred.permute(2, 0, 1)[None].float(), gt.permute(2, 0, 1)[None].float(), data_range=1.0, return_full_image=True
    )
    return full[0].mean(dim=0)


def masked_mean(values: Tensor, mask: Tensor) -> float:
    """Mean of a (H, W) map over the masked pixels (NaN when the mask is empty)."""
    return float(values[mask].mean()) if bool(mask.any()) else NAN


def _zero_outside(image: Tensor, mask: Tensor) -> Tensor:
    return image * mask[..., None].to(image.dtype)


def masked_ssim(pred: Tensor, gt: Tensor, mask: Tensor) -> float:
    """The released SSIM: the SSIM map of the mask-multiplied images, averaged over the mask."""
    return masked_mean(ssim_map(_zero_outside(pred, mask), _zero_outside(gt, mask)), mask)


def ssim_in_context(pred: Tensor, gt: Tensor, mask: Tensor) -> float:
    """Ours: the SSIM map of the unmasked images, averaged over the mask."""
    return masked_mean(ssim_map(pred, gt), mask)


def _lpips_map(pred: Tensor, gt: Tensor, spatial_lpips: Callable[[Tensor, Tensor], Tensor]) -> Tensor:
    lp = spatial_lpips(pred.permute(2, 0, 1)[None].float(), gt.permute(2, 0, 1)[None].float())
    return lp.reshape(pred.shape[0], pred.shape[1]).cpu()


def masked_lpips(pred: Tensor, gt: Tensor, mask: Tensor, spatial_lpips: Callable[[Tensor, Tensor], Tensor]) -> float:
    """The released LPIPS: the spatial LPIPS map of the mask-multiplied images, averaged over the mask.

    ``spatial_lpips`` maps two (1, 3, H, W) images in [0, 1] to (1, 1, H, W).
    """
    if not bool(mask.any()):
        return NAN
    return masked_mean(_lpips_map(_zero_outside(pred, mask), _zero_outside(gt, mask), spatial_lpips), mask)


def lpips_in_context(
    pred: Tensor, gt: Tensor, mask: Tensor, spatial_lpips: Callable[[Tensor, Tensor], Tensor]
) -> float:
    """Ours: the spatial LPIPS map of the unmasked images, averaged over the mask."""
    if not bool(mask.any()):
        return NAN
    return masked_mean(_lpips_map(pred, gt, spatial_lpips), mask)
