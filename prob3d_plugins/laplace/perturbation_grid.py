"""The spatial perturbation field of deduced NeRF uncertainty (Bayes' Rays, Goli et al. 2024): a regular grid of 3D
offsets over the scene, trilinearly interpolated, zero at the trained model.

The grid covers the model's scene box (``aabb``), or, for models with a scene contraction, the contracted cube
``[-2, 2]^3`` (the grid then lives in contracted space; the offsets it interpolates are world-space offsets added
to the sample positions the field sees). Points outside are clamped onto the border cells. Vertex ``(i, j, k)`` has
the flat index ``(i * (R + 1) + j) * (R + 1) + k`` for ``R = resolution`` cells per axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from nerfstudio.field_components.spatial_distortions import SpatialDistortion
from torch import Tensor


@dataclass
class GridGeometry:
    """Where the perturbation grid lies in space."""

    resolution: int
    """Cells per axis (the grid has ``resolution + 1`` vertices per axis)."""
    aabb: Tensor
    """``[2, 3]`` box (min, max) the grid spans, in the coordinates of :meth:`normalise`."""
    spatial_distortion: Optional[SpatialDistortion] = None
    """The field's scene contraction, if any (then ``aabb`` is the contracted cube ``[-2, 2]^3``)."""

    @property
    def num_vertices(self) -> int:
        """Number of grid vertices."""
        return (self.resolution + 1) ** 3

    def normalise(self, positions: Tensor) -> Tensor:
        """World positions ``[..., 3]`` -> grid coordinates in ``[0, resolution]`` (clamped)."""
        x = positions
        if self.spatial_distortion is not None:
            x = self.spatial_distortion(x)
        aabb = self.aabb.to(x)
        u = (x - aabb[0]) / (aabb[1] - aabb[0])
        return u.clamp(0.0, 1.0) * self.resolution

    def corners(self, positions: Tensor) -> tuple[Tensor, Tensor]:
        """Flat vertex indices ``[N, 8]`` (long) and trilinear weights ``[N, 8]`` of the points ``[..., 3]``."""
        u = self.normalise(positions.reshape(-1, 3).detach())
        r = self.resolution
        lo = u.floor().clamp(max=r - 1)
        frac = u - lo
        lo = lo.long()
        idx, w = [], []
        for corner in range(8):
            bits = [(corner >> 2) & 1, (corner >> 1) & 1, corner & 1]
            ijk = [lo[:, a] + bits[a] for a in range(3)]
            idx.append((ijk[0] * (r + 1) + ijk[1]) * (r + 1) + ijk[2])
            ww = torch.ones_like(frac[:, 0])
            for a in range(3):
                ww = ww * (frac[:, a] if bits[a] else 1.0 - frac[:, a])
            w.append(ww)
        return torch.stack(idx, dim=-1), torch.stack(w, dim=-1)

    def interpolate(self, values: Tensor, positions: Tensor) -> Tensor:
        """Trilinear interpolation of per-vertex ``values`` (``[V]`` or ``[V, C]``) at ``positions [..., 3]``."""
        idx, w = self.corners(positions)
        v = values[idx]  # [N, 8] or [N, 8, C]
        out = (v * (w if v.dim() == 2 else w[..., None])).sum(dim=1)
        return out.reshape(*positions.shape[:-1], *values.shape[1:])


def grid_geometry_for(model: torch.nn.Module, resolution: int) -> GridGeometry:
    """The perturbation grid of a nerfstudio model: its scene box, or the contracted cube if its field contracts."""
    distortion = getattr(getattr(model, "field", None), "spatial_distortion", None)
    if distortion is not None:
        aabb = torch.tensor([[-2.0, -2.0, -2.0], [2.0, 2.0, 2.0]])
    else:
        aabb = model.scene_box.aabb.detach().float().cpu()
    return GridGeometry(resolution=resolution, aabb=aabb, spatial_distortion=distortion)
