"""K-Planes regularisers (thesis sec. 5.2.2): plane TV, time smoothness and sparse transients.

Each takes plane tensors ``[P, C, H, W]`` (one tensor per scale, as held by
:class:`~prob3d_plugins.kplanes.encoding.KPlanesEncoding`) and returns a scalar.

**Normalisation.** We use *means*, and each term is the original repository's *sum* divided by a fixed count, so a
weight converts exactly (:func:`weight_from_original`). The original (sarafridov/K-Planes, ``plenoxels/runners/
regularization.py`` at commit 67f9cd1) sums over scales and planes: its plane TV ``compute_plane_tv = 2 * (mean_h +
mean_w)`` runs over the space planes and then over all planes again (so space planes count twice and space-time
planes get the 2D form once, along time too), its time smoothness and L1-time terms sum over scales x the three
space-time planes, and the proposal terms sum over both proposal networks. Ours:

- :func:`plane_tv` = mean over scales of [mean over space planes of (mean_h + mean_w) + 1/2 mean over space-time
  planes of (mean_h + mean_w)] = original / (12 x scales);
- :func:`time_smoothness`, :func:`sparse_transients` = mean over scales and space-time planes = original / (3 x scales);
- proposal-network terms: the mean over the networks (each single-scale) = original / (12 or 3 x networks).

The per-method weights in ``method_configs/kplanes.py`` are the original weights converted with these factors.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor


def plane_tv(space_planes: Sequence[Tensor], time_planes: Sequence[Tensor] = ()) -> Tensor:
    """Total variation of the planes (eq 5.3), in our mean normalisation (the original's sum / (12 x scales)).

    Per scale: the mean over space planes of ``mean_h + mean_w`` (mean squared differences between neighbours along
    each axis) plus half of the same for the space-time planes (the original smooths them once, the space planes
    twice); averaged over scales. ``time_planes[s]`` belongs to the scale of ``space_planes[s]``.
    """
    if time_planes and len(time_planes) != len(space_planes):
        raise ValueError(f"{len(space_planes)} scales of space planes but {len(time_planes)} of space-time planes")

    def tv2d(planes: Tensor) -> Tensor:
        dh = planes[..., 1:, :] - planes[..., :-1, :]
        dw = planes[..., :, 1:] - planes[..., :, :-1]
        return dh.square().mean() + dw.square().mean()

    terms = []
    for s, planes in enumerate(space_planes):
        term = tv2d(planes)
        if time_planes:
            term = term + 0.5 * tv2d(time_planes[s])
        terms.append(term)
    if not terms:
        return torch.zeros(())
    return torch.stack(terms).mean()


def time_smoothness(time_planes: Sequence[Tensor]) -> Tensor:
    """Smoothness in time (eq 5.4): mean squared 1D Laplacian ``P[t-1] - 2 P[t] + P[t+1]`` along time (dim -2)."""
    terms = []
    for planes in time_planes:
        lap = planes[..., :-2, :] - 2 * planes[..., 1:-1, :] + planes[..., 2:, :]
        terms.append(lap.square().mean())
    if not terms:
        return torch.zeros(())
    return torch.stack(terms).mean()


def sparse_transients(time_planes: Sequence[Tensor]) -> Tensor:
    """Sparse transients (eq 5.5): L1 distance of the space-time planes from 1 (mean ``|1 - P|``).

    A space-time plane equal to 1 leaves the space features unchanged under the Hadamard product, i.e. static.
    """
    terms = [(1.0 - planes).abs().mean() for planes in time_planes]
    if not terms:
        return torch.zeros(())
    return torch.stack(terms).mean()


ORIGINAL_COUNTS = {"plane_tv": 12, "time_smoothness": 3, "l1_time_planes": 3}
"""Per scale (field) or per proposal network: how many of our mean terms the original sums (see the module docstring)."""


def weight_from_original(term: str, original_weight: float, num_scales: int, num_proposal_networks: int = 2) -> float:
    """Our weight for ``term`` given the original repository's weight for it.

    ``term`` is a loss-coefficient name of ``KPlanesModelConfig`` (``plane_tv``, ``time_smoothness``,
    ``l1_time_planes``, each optionally with ``_proposal_net``). Field terms scale with the number of scales, proposal
    terms with the number of proposal networks (single-scale each).
    """
    base = term.removesuffix("_proposal_net")
    if base not in ORIGINAL_COUNTS:
        raise ValueError(f"no original normalisation known for loss term {term!r}; known: {sorted(ORIGINAL_COUNTS)}")
    count = num_proposal_networks if term.endswith("_proposal_net") else num_scales
    return original_weight * ORIGINAL_COUNTS[base] * count
