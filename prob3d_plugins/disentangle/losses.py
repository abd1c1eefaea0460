"""Losses of volumetric disentanglement and its manipulations (thesis ch. 6). Pure tensor functions.

Shapes: colours ``[N, 3]`` (rays) or ``[B, 3, H, W]`` (images); masks ``[N, 1]`` / ``[B, 1, H, W]`` with 1 = object.
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F
from torch import Tensor


def masked_rgb_loss(pred: Tensor, target: Tensor, mask: Tensor, eps: float = 1e-8) -> Tensor:
    """Eq 6.1, the background volume's loss: ``L_bg = ||(1 - m) * (c - c_hat)||^2``, averaged over the unmasked
    rays (so its scale matches the full volume's MSE whatever the object's size). Masked rays (m = 1) get exactly
    zero gradient. Returns 0 when every ray is masked."""
    keep = 1.0 - mask.to(pred)
    se = ((pred - target) ** 2 * keep).sum()
    return se / (keep.sum() * pred.shape[-1] + eps)


def camouflage_loss(composite: Tensor, background: Tensor) -> Tensor:
    """Eq 6.4: ``L_camouflage = ||c_hat(r) - c_hat_bg(r)||^2`` (mean over rays and channels): the composite, whose
    foreground weights are fixed and whose foreground colours are optimised, should look like the background."""
    return F.mse_loss(composite, background.detach())


def non_negative_loss(full: Tensor, residual: Tensor, background: Tensor) -> Tensor:
    """Eq 6.5: ``L_non-negative = ||c_hat_full(r) + c_hat_residual(r) - c_hat_bg(r)||^2`` (mean): a residual volume
    that can only add light (``residual >= 0``) should turn the full scene into the background."""
    return F.mse_loss(full.detach() + residual, background.detach())


def cosine_similarity(a: Tensor, b: Tensor) -> Tensor:
    """CLIP's ``sim``: cosine similarity of embeddings along the last dimension."""
    return F.cosine_similarity(a, b, dim=-1)


def semantic_loss(
    composite: Tensor,
    background: Tensor,
    mask: Tensor,
    encode_image: Callable[[Tensor], Tensor],
    text_embedding: Tensor,
) -> dict[str, Tensor]:
    """Eqs 6.6-6.8, CLIP-guided editing of the foreground's colours. ``composite`` is x_hat (eq 6.3 with only the
    foreground colours free), ``background`` x_hat_bg, ``mask`` m; images ``[B, 3, H, W]`` in [0, 1].
    ``encode_image`` maps images to embeddings (it resizes and normalises for its encoder).

    - text (6.6): ``1 - sim(x_hat m + x_hat_bg (1 - m), t)``;
    - context (6.7): ``1 - sim(x_hat m + x_hat_bg (1 - m), x_hat_bg (1 - m))``;
    - keep (6.8): ``||x_hat (1 - m) - x_hat_bg (1 - m)||^2`` (mean).

    Returns the three terms and their sum under ``total``."""
    bg = background.detach()
    m = mask.to(composite)
    blended = composite * m + bg * (1.0 - m)
    e_blend = encode_image(blended)
    with torch.no_grad():
        e_context = encode_image(bg * (1.0 - m))
    terms = {
        "text": (1.0 - cosine_similarity(e_blend, text_embedding.to(e_blend))).mean(),
        "context": (1.0 - cosine_similarity(e_blend, e_context)).mean(),
        "keep": F.mse_loss(composite * (1.0 - m), bg * (1.0 - m)),
    }
    terms["total"] = terms["text"] + terms["context"] + terms["keep"]
    return terms
