"""The two-part camouflage score (issue 34; thesis Fig. 6.6): camouflage changes the object's colours and keeps its
shape, so it is scored on both.

- :func:`colour_match`: PSNR of the edited render against the background render (the removal) inside the object's
  mask: how well the object's new colours hide it.
- :func:`shape_kept`: the edited scene's accumulation and depth on the object's pixels against the *unedited
  foreground's* (Fig. 6.6 (e): the disparity of the camouflaged scene still shows the object). Removal scores
  badly here (its depth is that of the background behind the object, its accumulation 0 in front of empty space),
  camouflage and the identity well.

Pure functions of ``[H, W, C]`` (or ``[N, C]``) tensors; masks are bool ``[H, W]`` (or ``[N]``).
"""

from __future__ import annotations

from typing import Dict

import torch
from torch import Tensor

from prob3d_plugins.common.image_metrics import NAN, masked_psnr


def colour_match(edited: Tensor, background: Tensor, mask: Tensor) -> float:
    """Colour match: per-channel PSNR of ``edited`` against ``background`` over ``mask``, averaged over channels
    (``inf`` where they agree exactly, NaN for an empty mask)."""
    return masked_psnr(edited, background, mask.bool())


def object_pixels(accumulation_foreground: Tensor, opacity: float = 0.5) -> Tensor:
    """The object's pixels: where the unedited foreground's accumulation exceeds ``opacity`` (``[...]`` bool)."""
    return accumulation_foreground[..., 0] > opacity


def shape_kept(
    accumulation: Tensor,
    depth: Tensor,
    accumulation_foreground: Tensor,
    depth_foreground: Tensor,
    mask: Tensor,
    opacity: float = 0.5,
    accumulation_tol: float = 0.1,
    depth_tol: float = 0.05,
) -> Dict[str, float]:
    """Shape kept: the edited scene's ``accumulation`` and ``depth`` (``[..., 1]``) against the unedited
    foreground's, on the object's pixels (``mask`` and the unedited foreground's accumulation > ``opacity``).

    - ``shape_kept``: the share of those pixels whose edited accumulation is at least the foreground's minus
      ``accumulation_tol`` *and* whose depth is within ``depth_tol`` (relative) of the foreground's;
    - ``accumulation_kept``: mean of ``min(A_edit, A_fg) / A_fg``;
    - ``depth_error``: mean ``|d_edit - d_fg| / d_fg``;
    - ``object_pixels``: how many pixels were scored (the rest are NaN when there are none)."""
    on = object_pixels(accumulation_foreground, opacity) & mask.bool()
    n = int(on.sum())
    if n == 0:
        return {"shape_kept": NAN, "accumulation_kept": NAN, "depth_error": NAN, "object_pixels": 0}
    a_edit, a_ref = accumulation[..., 0][on], accumulation_foreground[..., 0][on]
    d_edit, d_ref = depth[..., 0][on], depth_foreground[..., 0][on]
    rel = (d_edit - d_ref).abs() / d_ref.abs().clamp_min(1e-6)
    kept = (a_edit >= a_ref - accumulation_tol) & (rel <= depth_tol)
    return {
        "shape_kept": float(kept.float().mean()),
        "accumulation_kept": float((torch.minimum(a_edit, a_ref) / a_ref).mean()),
        "depth_error": float(rel.mean()),
        "object_pixels": n,
    }


def camouflage_score(
    edited: Dict[str, Tensor], unedited: Dict[str, Tensor], background_rgb: Tensor, mask: Tensor
) -> Dict[str, float]:
    """Both parts for one view: ``edited`` holds the edited render's ``rgb``, ``accumulation`` and ``depth``;
    ``unedited`` the unedited scene's ``accumulation_foreground`` and ``depth_foreground``; ``background_rgb`` is
    the background render (removal); ``mask`` the object's mask."""
    out = {"colour_match": colour_match(edited["rgb"], background_rgb, mask)}
    out.update(
        shape_kept(
            edited["accumulation"],
            edited["depth"],
            unedited["accumulation_foreground"],
            unedited["depth_foreground"],
            mask,
        )
    )
    return out
