"""The two-part camouflage score (issue 34; thesis Fig. 6.6): camouflage changes the object's colours and keeps its
shape, so it is scored on both.

- :func:`colour_match`: PSNR of the edited render against the background render (the removal) inside the object's
  mask: how well the object's new colours hide it.
- :func:`shape_kept`: the edited scene's accumulation and depth on the object's pixels (where the unedited
  foreground is opaque) against the unedited scene's there, which shows the object (Fig. 6.6 (e): the disparity of
  the camouflaged scene still shows the object). Removal scores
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
    accumulation_unedited: Tensor,
    depth_unedited: Tensor,
    accumulation_foreground: Tensor,
    mask: Tensor,
    opacity: float = 0.5,
    accumulation_tol: float = 0.1,
    depth_tol: float = 0.05,
) -> Dict[str, float]:
    """Shape kept: the edited scene's ``accumulation`` and ``depth`` (``[..., 1]``) against the unedited scene's,
    on the object's pixels: ``mask`` where the unedited foreground's accumulation exceeds ``opacity``, so that the
    unedited scene shows the object there (its depth is the object's). The unedited *scene's* depth, not the
    foreground's own: eq 6.2's foreground carries positive weight behind the object too (where the two fitted
    volumes disagree), which pulls its expected depth back by several per cent on a trained run.

    - ``shape_kept``: the share of those pixels whose edited accumulation is at least the unedited one minus
      ``accumulation_tol`` *and* whose depth is within ``depth_tol`` (relative) of the unedited one;
    - ``accumulation_kept``: mean of ``min(A_edit, A) / A``;
    - ``depth_error``: mean ``|d_edit - d| / d``;
    - ``object_pixels``: how many pixels were scored (the rest are NaN when there are none)."""
    on = object_pixels(accumulation_foreground, opacity) & mask.bool()
    n = int(on.sum())
    if n == 0:
        return {"shape_kept": NAN, "accumulation_kept": NAN, "depth_error": NAN, "object_pixels": 0}
    a_edit, a_ref = accumulation[..., 0][on], accumulation_unedited[..., 0][on]
    d_edit, d_ref = depth[..., 0][on], depth_unedited[..., 0][on]
    rel = (d_edit - d_ref).abs() / d_ref.abs().clamp_min(1e-6)
    kept = (a_edit >= a_ref - accumulation_tol) & (rel <= depth_tol)
    return {
        "shape_kept": float(kept.float().mean()),
        "accumulation_kept": float((torch.minimum(a_edit, a_ref) / a_ref.clamp_min(1e-6)).mean()),
        "depth_error": float(rel.mean()),
        "object_pixels": n,
    }


def camouflage_score(
    edited: Dict[str, Tensor],
    unedited: Dict[str, Tensor],
    background_rgb: Tensor,
    mask: Tensor,
    opacity: float = 0.5,
) -> Dict[str, float]:
    """Both parts for one view: ``edited`` holds the edited render's ``rgb``, ``accumulation`` and ``depth``;
    ``unedited`` the unedited scene's ``accumulation``, ``depth`` and ``accumulation_foreground``;
    ``background_rgb`` is the background render (removal); ``mask`` the object's mask; ``opacity`` picks the
    object's pixels (:func:`shape_kept`)."""
    out = {"colour_match": colour_match(edited["rgb"], background_rgb, mask)}
    out.update(
        shape_kept(
            edited["accumulation"],
            edited["depth"],
            unedited["accumulation"],
            unedited["depth"],
            unedited["accumulation_foreground"],
            mask,
            opacity,
        )
    )
    return out
