"""Metrics of the two-video evaluation protocol (thesis sec. 5.5), as pure tensor functions.

Per evaluation image, with ``visible`` = (pseudo-)GT point seen by >= 1 training-video camera:

- mask = visible AND the evaluated model's depth < threshold (2 x the largest camera distance; 2.0 in nerfstudio's
  normalised box), :func:`protocol_mask`;
- coverage = mask pixels / visible pixels (0 when the model predicts infinite depth everywhere);
- PSNR per colour channel over the masked pixels, averaged over the channels;
- ``ssim`` and ``lpips`` as the released code computes them (``launch_nerf.py`` with the branch's
  ``SSIMModule``/``LPIPSModule``): render and GT are first multiplied by the mask (zero outside it), then the
  per-pixel maps are computed on those images and averaged over the mask (SSIM: torchmetrics' full SSIM image,
  averaged over channels; LPIPS: the spatial AlexNet LPIPS map);
- ``ssim_in_context`` and ``lpips_in_context`` (ours): the same maps computed on the *unmasked* images, averaged over
  the mask (pixels near the mask border see their real neighbours instead of black);
- depth MSE and disparity error ``mean |1/d - 1/d_gt|`` (ray distances, normalised units);
- normal angle (degrees) mean, median and the fractions below 11.25, 22.5 and 30 degrees.

Images are (H, W, 3) in [0, 1], depths (H, W) or (H, W, 1), normals (H, W, 3) unit vectors, masks (H, W) bool. A
metric over an empty mask is NaN (the image is left out of that metric's average; see :func:`aggregate`); result
files write it as JSON ``null`` (:func:`json_safe`).
"""

from __future__ import annotations

import math
from typing import Callable, Iterable, Mapping, Optional

import torch
from torch import Tensor

from prob3d_plugins.common.image_metrics import (  # noqa: F401  (the masked image metrics, shared with disentangle)
    NAN,
    lpips_in_context,
    masked_lpips,
    masked_mean,
    masked_psnr,
    masked_ssim,
    ssim_in_context,
    ssim_map,
)
from prob3d_plugins.common.image_metrics import psnr as image_psnr

NORMAL_THRESHOLDS_DEG = (11.25, 22.5, 30.0)
"""Thresholds of the normal-accuracy fractions (Table 5.3)."""
PROTOCOL_KEYS = (
    "psnr",
    "ssim",
    "lpips",
    "coverage",
    "depth_mse",
    "disparity",
    "normals_mean",
    "normals_median",
    "normals_11.25",
    "normals_22.5",
    "normals_30",
    "psnr_unmasked",
    "ssim_in_context",
    "lpips_in_context",
)
"""Metric keys, in the order of Table 5.3 (``lpips`` only when the LPIPS backbone is available offline)."""


def _flat(x: Tensor) -> Tensor:
    return x.reshape(x.shape[0], x.shape[1]) if x.dim() == 3 and x.shape[-1] == 1 else x


def protocol_mask(visibility: Tensor, depth: Tensor, threshold: float = 2.0, min_views: int = 1) -> Tensor:
    """Evaluation mask (sec. 5.5): seen by >= ``min_views`` training cameras AND model depth below ``threshold``."""
    return (_flat(visibility) >= min_views) & (_flat(depth) < threshold)


def coverage(mask: Tensor, visible: Tensor) -> float:
    """Fraction of the visible pixels that the model renders within the depth threshold (sec. 5.5)."""
    total = int(visible.sum())
    return float((mask & visible).sum()) / total if total > 0 else NAN


def psnr(pred: Tensor, gt: Tensor) -> float:
    """Plain PSNR over all pixels and channels (nerfstudio's definition), for ``psnr_unmasked``
    (:func:`prob3d_plugins.common.image_metrics.psnr`)."""
    return float(image_psnr(pred, gt))


def depth_mse(depth: Tensor, gt_depth: Tensor, mask: Tensor) -> float:
    """Mean squared depth error over the masked pixels."""
    return masked_mean((_flat(depth) - _flat(gt_depth)) ** 2, mask)


def disparity_error(depth: Tensor, gt_depth: Tensor, mask: Tensor, eps: float = 1e-6) -> float:
    """Mean absolute disparity error ``|1/d - 1/d_gt|`` over the masked pixels."""
    d, g = _flat(depth).clamp_min(eps), _flat(gt_depth).clamp_min(eps)
    return masked_mean((1.0 / d - 1.0 / g).abs(), mask)


def normal_angles_deg(normals: Tensor, gt_normals: Tensor) -> Tensor:
    """(H, W) angle in degrees between two normal maps (each renormalised; zero vectors give 90 degrees)."""
    n = torch.nn.functional.normalize(normals.float(), dim=-1)
    g = torch.nn.functional.normalize(gt_normals.float(), dim=-1)
    cos = (n * g).sum(dim=-1).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.acos(cos))


def normal_metrics(normals: Tensor, gt_normals: Tensor, mask: Tensor) -> dict[str, float]:
    """Normal angle mean, median and fractions below 11.25, 22.5, 30 degrees over the masked pixels."""
    keys = ["normals_mean", "normals_median"] + [f"normals_{t:g}" for t in NORMAL_THRESHOLDS_DEG]
    if not bool(mask.any()):
        return dict.fromkeys(keys, NAN)
    theta = normal_angles_deg(normals, gt_normals)[mask]
    out = {"normals_mean": float(theta.mean()), "normals_median": float(theta.median())}
    for t in NORMAL_THRESHOLDS_DEG:
        out[f"normals_{t:g}"] = float((theta < t).float().mean())
    return out


def image_metrics(
    rgb: Tensor,
    depth: Tensor,
    normals: Tensor,
    gt_rgb: Tensor,
    gt_depth: Tensor,
    gt_normals: Tensor,
    visibility: Tensor,
    threshold: float = 2.0,
    min_views: int = 1,
    spatial_lpips: Optional[Callable[[Tensor, Tensor], Tensor]] = None,
) -> tuple[dict[str, float], Tensor]:
    """All protocol metrics of one evaluation image, and its (H, W) evaluation mask.

    ``depth``/``gt_depth`` are ray distances in the model's (normalised) units, ``normals``/``gt_normals`` unit
    vectors in one world frame, ``visibility`` the training-camera counts of the GT points. ``lpips`` and
    ``lpips_in_context`` are present only when ``spatial_lpips`` is given.
    """
    rgb, gt_rgb = rgb[..., :3].float().clamp(0, 1), gt_rgb[..., :3].float()
    visible = _flat(visibility) >= min_views
    mask = protocol_mask(visibility, depth, threshold, min_views)
    out = {
        "psnr": masked_psnr(rgb, gt_rgb, mask),
        "ssim": masked_ssim(rgb, gt_rgb, mask),
        "coverage": coverage(mask, visible),
        "depth_mse": depth_mse(depth, gt_depth, mask),
        "disparity": disparity_error(depth, gt_depth, mask),
        **normal_metrics(normals, gt_normals, mask),
        "psnr_unmasked": psnr(rgb, gt_rgb),
        "ssim_in_context": ssim_in_context(rgb, gt_rgb, mask),
    }
    if spatial_lpips is not None:
        out["lpips"] = masked_lpips(rgb, gt_rgb, mask, spatial_lpips)
        out["lpips_in_context"] = lpips_in_context(rgb, gt_rgb, mask, spatial_lpips)
    return {k: out[k] for k in PROTOCOL_KEYS if k in out}, mask


def aggregate(per_image: Iterable[Mapping[str, float]], get_std: bool = True) -> dict[str, float]:
    """nerfstudio's layout: ``{key: mean, key_std: std}`` over images, ignoring NaN (empty-mask) entries.

    A metric that is NaN on every image stays NaN. The std is the unbiased one (torch's default, as nerfstudio).
    """
    rows = list(per_image)
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    result: dict[str, float] = {}
    for key in keys:
        values = torch.tensor([float(r[key]) for r in rows if key in r and not math.isnan(float(r[key]))])
        result[key] = float(values.mean()) if len(values) else NAN
        if get_std:
            result[f"{key}_std"] = float(values.std()) if len(values) > 1 else (0.0 if len(values) else NAN)
    return result


def json_safe(value):
    """``value`` with every NaN float replaced by None (JSON ``null``; Python's ``NaN`` is not valid JSON)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value
