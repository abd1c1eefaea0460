"""Where Nerfbusters places its 32^3 density cubes (thesis sec. 5.6, "cube sampling"): an occupancy grid of the
scene, importance sampling from it mixed with uniform sampling, and the cube sizes.

- :class:`OccupancyGrid`: a low-resolution grid (20^3 in the paper, 100^3 in the released code) over an axis-aligned
  box, holding an exponential moving average of the training rays' sample weights (or of their densities clamped to
  [0, 1]). Every update first decays the grid (``decay``, 0.5 as released) and then adds the new values; samples
  falling into one cell add up (the released code keeps only one of them).
- :func:`sample_cube_centres`: a fraction of the centres drawn from the grid (a cell with probability proportional
  to its value, then a uniform point inside the cell), the rest uniformly in the box; the released code picks one of
  the two per step with probability 1/2, which has the same expectation.
- :func:`cube_sizes`: side lengths as a fraction of the box extent, uniform in ``scale_range`` (1-10%).
- :func:`cube_points`: the (N, R, R, R, 3) sample positions of the cubes, centred and kept inside the box.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor, nn

from prob3d_plugins.common.errors import ConfigError


class OccupancyGrid(nn.Module):
    """EMA occupancy grid over ``aabb`` (2, 3): where the scene has density, for importance-sampled cubes."""

    values: Tensor

    def __init__(self, aabb: Tensor, resolution: int = 20, decay: float = 0.5) -> None:
        super().__init__()
        if resolution < 1:
            raise ConfigError(f"grid resolution must be >= 1, got {resolution}")
        self.resolution = int(resolution)
        self.decay = float(decay)
        self.register_buffer("aabb", torch.as_tensor(aabb, dtype=torch.float32).reshape(2, 3).clone())
        self.register_buffer("values", torch.ones((resolution,) * 3))

    def cell_index(self, positions: Tensor) -> Tuple[Tensor, Tensor]:
        """(N, 3) integer cells of (N, 3) positions and a mask of those inside the box."""
        unit = (positions - self.aabb[0]) / (self.aabb[1] - self.aabb[0])
        inside = ((unit >= 0) & (unit < 1)).all(dim=-1)
        return (unit * self.resolution).long().clamp(0, self.resolution - 1), inside

    @torch.no_grad()
    def update(self, positions: Tensor, values: Tensor) -> None:
        """Decay the grid, then add ``values`` (N,) (weights, or densities clamped to [0, 1]) at ``positions`` (N, 3)."""
        idx, inside = self.cell_index(positions.reshape(-1, 3).to(self.values.device))
        vals = values.reshape(-1).to(self.values)[inside].clamp_min(0)
        idx = idx[inside]
        self.values.mul_(self.decay)
        self.values.index_put_((idx[:, 0], idx[:, 1], idx[:, 2]), vals, accumulate=True)

    def sample(self, count: int, generator: Optional[torch.Generator] = None) -> Tensor:
        """(count, 3) points: a cell with probability proportional to its value, then uniformly inside it."""
        flat = self.values.reshape(-1).clamp_min(0)
        if float(flat.sum()) <= 0:
            flat = torch.ones_like(flat)
        cells = torch.multinomial(flat.cpu(), count, replacement=True, generator=generator).to(self.values.device)
        r = self.resolution
        ijk = torch.stack([cells // (r * r), (cells // r) % r, cells % r], dim=-1).float()
        jitter = torch.rand(count, 3, generator=generator).to(self.values.device)
        unit = (ijk + jitter) / r
        return self.aabb[0] + unit * (self.aabb[1] - self.aabb[0])


def uniform_points(aabb: Tensor, count: int, generator: Optional[torch.Generator] = None) -> Tensor:
    """(count, 3) points uniform in the box ``aabb`` (2, 3)."""
    return aabb[0] + torch.rand(count, 3, generator=generator).to(aabb.device) * (aabb[1] - aabb[0])


def sample_cube_centres(
    grid: Optional[OccupancyGrid],
    aabb: Tensor,
    count: int,
    importance_fraction: float = 0.5,
    generator: Optional[torch.Generator] = None,
) -> Tensor:
    """(count, 3) cube centres: ``round(importance_fraction * count)`` from the grid, the rest uniform in ``aabb``."""
    n_imp = round(importance_fraction * count) if grid is not None else 0
    parts = []
    if n_imp > 0:
        parts.append(grid.sample(n_imp, generator))  # type: ignore[union-attr]
    if count - n_imp > 0:
        parts.append(uniform_points(aabb, count - n_imp, generator))
    return torch.cat(parts, dim=0)


def cube_sizes(
    aabb: Tensor,
    count: int,
    scale_range: Tuple[float, float] = (0.01, 0.10),
    generator: Optional[torch.Generator] = None,
) -> Tensor:
    """(count,) cube side lengths: U(scale_range) times the box's largest extent (1-10% of the scene)."""
    lo, hi = scale_range
    if not 0 < lo <= hi:
        raise ConfigError(f"cube scale range must satisfy 0 < low <= high, got {scale_range}")
    extent = float((aabb[1] - aabb[0]).max())
    return (lo + (hi - lo) * torch.rand(count, generator=generator)).to(aabb.device) * extent


def cube_points(centres: Tensor, sizes: Tensor, resolution: int = 32, aabb: Optional[Tensor] = None) -> Tensor:
    """(N, R, R, R, 3) voxel-centre positions of axis-aligned cubes; with ``aabb`` the cubes are shifted to fit in it.

    Index order is (x, y, z), the layout of the cube prior's training data.
    """
    half = sizes.reshape(-1, 1) / 2
    if aabb is not None:
        centres = torch.maximum(torch.minimum(centres, aabb[1] - half), aabb[0] + half)
    steps = (torch.arange(resolution, device=centres.device, dtype=centres.dtype) + 0.5) / resolution - 0.5
    gx, gy, gz = torch.meshgrid(steps, steps, steps, indexing="ij")
    unit = torch.stack([gx, gy, gz], dim=-1)  # (R, R, R, 3) in [-0.5, 0.5]
    return centres[:, None, None, None, :] + unit[None] * sizes.reshape(-1, 1, 1, 1, 1)
