"""Image metrics with one definition for the whole project, the one ``ns-eval`` reports."""

from __future__ import annotations

import numpy as np
import torch
from torchmetrics.functional.image import structural_similarity_index_measure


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
