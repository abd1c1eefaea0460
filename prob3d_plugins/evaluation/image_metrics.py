"""The image metrics of prob3d, one definition each.

:func:`ssim`: torchmetrics' SSIM with its defaults, the one ``ns-eval`` reports.

:func:`psnr`: the one PSNR of prob3d: ``-10 log10(MSE / data_range^2)`` over all pixels and channels (nerfstudio's and
torchmetrics' definition), optionally restricted to a pixel mask.

Every module that reports a PSNR (the removal and uncertainty evaluations, the protocol's ``psnr_unmasked``, the
models' training metrics, the benchmarks) calls :func:`psnr` or :func:`psnr_from_mse`. The MSE is floored at
:data:`MIN_MSE` so that a perfect image gives 100 dB instead of infinity. The Nerfbusters protocol's masked PSNR
(:func:`prob3d_plugins.evaluation.protocol_metrics.masked_psnr`) is a different quantity, the mean over colour
channels of per-channel PSNRs, and stays separate (it calls :func:`psnr_from_mse` per channel).
"""

from __future__ import annotations

import math
from typing import Optional, Union

import numpy as np
import torch
from torch import Tensor
from torchmetrics.functional.image import structural_similarity_index_measure

__all__ = ["MIN_MSE", "psnr", "psnr_from_mse", "ssim"]

MIN_MSE = 1e-10
"""Floor of the mean squared error (a perfect image scores ``-10 log10(1e-10)`` = 100 dB at data range 1)."""

ArrayLike = Union[Tensor, np.ndarray]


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
    ``get_image_metrics_and_images`` compute it for ``ns-eval`` (``models/kplanes.py``, ``models/triplane_latent.py``).
    Images need at least 11 px a side."""
    p = torch.as_tensor(np.asarray(pred) if not isinstance(pred, torch.Tensor) else pred).detach().float().cpu()
    t = torch.as_tensor(np.asarray(truth) if not isinstance(truth, torch.Tensor) else truth).detach().float().cpu()
    if p.dim() == 3:
        p, t = p[None], t[None]
    if min(p.shape[1], p.shape[2]) < 11:
        raise ValueError(f"ssim needs images of at least 11 px a side (the 11-px window), got {tuple(p.shape[1:3])}")
    return float(structural_similarity_index_measure(p.permute(0, 3, 1, 2), t.permute(0, 3, 1, 2), data_range=1.0))
