"""K-Planes regularisers (thesis sec. 5.2.2): plane TV, time smoothness and sparse transients.

Each takes plane tensors ``[P, C, H, W]`` (one tensor per scale, as held by
:class:`~prob3d_plugins.fields.kplanes_encoding.KPlanesEncoding`) and returns a scalar.

**Normalisation.** We use *means*: each term is the mean over planes, channels and grid cells of one scale, and the
scales are averaged. The original repository (sarafridov/K-Planes) *sums* over scales and planes, and its TV also
runs over all planes a second time (so space planes count twice, and space-time planes are smoothed along time too);
the nerfstudio plugin averages like us. To convert an original weight ``w`` to ours, multiply it by about
``num_planes x num_scales`` (the terms it summed): ~x36 for NeRF-synthetic settings (3 planes, 3 scales, counted
twice, x4 for the two directions) and ~x72 for D-NeRF settings, as worked out in ``../shared/ANCHORS.md``; the
per-method weights in ``prob3d_plugins/method_configs/kplanes.py`` are already in our normalisation.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor


def plane_tv(space_planes: Sequence[Tensor], time_planes: Sequence[Tensor] = ()) -> Tensor:
    """Total variation of the planes (eq 5.3), averaged over scales.

    Space planes get the 2D form: mean squared difference between neighbours along both axes. Space-time planes
    ``[P, C, T, W]`` get the 1D form along space only (dim -1); their smoothness along time is
    :func:`time_smoothness`.
    """
    terms = []
    for planes in space_planes:
        dh = planes[..., 1:, :] - planes[..., :-1, :]
        dw = planes[..., :, 1:] - planes[..., :, :-1]
        terms.append(dh.square().mean() + dw.square().mean())
    for planes in time_planes:
        dw = planes[..., :, 1:] - planes[..., :, :-1]
        terms.append(dw.square().mean())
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
