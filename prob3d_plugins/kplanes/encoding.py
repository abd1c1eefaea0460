"""Multiscale k-planes: C(d, 2) feature planes per scale, combined by Hadamard product (eq 5.2), concatenated over scales.

For d = 3 these are tri-planes (xy, xz, yz); for d = 4 hex-planes (three space planes xy, xz, yz and three
space-time planes xt, yt, zt). Only the spatial axes are multiscaled; the time resolution is the same at every scale
(thesis sec. 5.2.2). Space planes are initialised U(0.1, 0.5) and planes that contain time to 1, so that at
initialisation every point is static.

Planes of one scale with the same shape live in one tensor ``[P, C, H, W]`` and are sampled with a single batched
``grid_sample`` (bilinear, ``align_corners=True``, border padding) instead of one call per plane as in nerfstudio's
``KPlanesEncoding`` (``python benchmarks/kplanes_benchmark.py throughput`` compares the two). The plane for the axis pair (a, b) has
``W = res[a]`` and ``H = res[b]``, so on space-time planes time runs along H (dim -2) and space along W (dim -1).

The one-call-per-plane form stays callable as :func:`_reference_plane_features`:
``tests/test_throughput_equality.py`` checks that both give the same values and gradients.
"""

from __future__ import annotations

import itertools
from typing import Literal, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.common.fast_paths import fast_path, set_fast_path

Reduce = Literal["product", "sum"]

__all__ = ["KPlanesEncoding", "PlaneGroup", "Reduce", "fast_path", "set_fast_path"]


def _reference_plane_features(planes: Tensor, pairs: Sequence[tuple[int, int]], x: Tensor) -> Tensor:
    """Features ``[P, C, N]``: one bilinear ``grid_sample`` per plane ``planes[p]`` at the coordinates ``x[:, pairs[p]]``
    (the form of nerfstudio's ``KPlanesEncoding``)."""
    out = []
    for p, (a, b) in enumerate(pairs):
        grid = torch.stack([x[:, a], x[:, b]], dim=-1).view(1, 1, -1, 2)
        feat = F.grid_sample(planes[p : p + 1], grid, mode="bilinear", padding_mode="border", align_corners=True)
        out.append(feat.view(planes.shape[1], -1))
    return torch.stack(out)


class PlaneGroup(nn.Module):
    """Planes of one scale that share a shape: ``planes[p]`` belongs to the axis pair ``pairs[p]``."""

    def __init__(
        self,
        pairs: Sequence[tuple[int, int]],
        shape: tuple[int, int],
        num_components: int,
        init: str,
        init_range: tuple[float, float] = (0.1, 0.5),
    ) -> None:
        super().__init__()
        self.pairs = [tuple(p) for p in pairs]
        data = torch.empty(len(self.pairs), num_components, shape[0], shape[1])
        if init == "ones":
            nn.init.ones_(data)
        else:
            nn.init.uniform_(data, *init_range)
        self.planes = nn.Parameter(data)
        self.register_buffer("index", torch.tensor(self.pairs, dtype=torch.long), persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        """Features ``[P, C, N]`` of points ``x`` ``[N, d]`` in [-1, 1] on every plane of the group."""
        # A [P, 1, N, 2] sampling grid (x -> W, y -> H) is ~1.3x faster on CPU than [P, N, 1, 2].
        if fast_path():  # index_select of the 2P columns: ~4x faster than advanced indexing on the CPU, same values
            coords = x.index_select(1, self.index.flatten()).view(-1, len(self.pairs), 2).permute(1, 0, 2).unsqueeze(1)
        else:
            coords = x[:, self.index].permute(1, 0, 2).unsqueeze(1)
        feats = F.grid_sample(self.planes, coords, mode="bilinear", padding_mode="border", align_corners=True)
        return feats.squeeze(2)


class KPlanesEncoding(nn.Module):
    """Multiscale k-planes encoding of points in [-1, 1]^d (d = 3 or 4, the last axis is time when d = 4).

    Args:
        resolution: base resolution per axis, e.g. ``(64, 64, 64)`` or ``(64, 64, 64, 25)``.
        num_components: features per plane (M in the thesis).
        multiscale: multipliers of the spatial resolution, one scale each, e.g. ``(1, 2, 4)``.
        reduce: ``"product"`` (the Hadamard product of eq 5.2) or ``"sum"`` (the ablation of Table 5.1).
        space_init: range of the uniform initialisation of the space planes (the reference's proposal networks use
            (0.1, 0.15)).
    """

    def __init__(
        self,
        resolution: Sequence[int],
        num_components: int = 32,
        multiscale: Sequence[int] = (1, 2, 4),
        reduce: Reduce = "product",
        space_init: tuple[float, float] = (0.1, 0.5),
    ) -> None:
        super().__init__()
        self.dims = len(resolution)
        if self.dims not in (3, 4):
            raise ConfigError(f"k-planes supports 3 or 4 dimensions, got resolution {tuple(resolution)}")
        if reduce not in ("product", "sum"):
            raise ConfigError(f"reduce must be 'product' or 'sum', got {reduce!r}")
        self.num_components = num_components
        self.multiscale = tuple(multiscale)
        self.reduce = reduce
        self.base_resolution = tuple(int(r) for r in resolution)
        pairs = list(itertools.combinations(range(self.dims), 2))
        self.space_pairs = [p for p in pairs if 3 not in p]
        self.time_pairs = [p for p in pairs if 3 in p]
        self.scales = nn.ModuleList()
        for s in self.multiscale:
            res = [r * s for r in self.base_resolution[:3]] + list(self.base_resolution[3:])
            groups = nn.ModuleDict()
            groups["space"] = _grouped(self.space_pairs, res, num_components, "uniform", space_init)
            if self.time_pairs:
                groups["time"] = _grouped(self.time_pairs, res, num_components, "ones")
            self.scales.append(groups)

    @property
    def out_dim(self) -> int:
        """Feature length: ``num_components`` per scale."""
        return self.num_components * len(self.multiscale)

    def space_planes(self) -> list[Tensor]:
        """Per scale, the ``[3, C, H, W]`` tensor of the space planes."""
        return [g["space"].planes for g in self.scales]

    def time_planes(self) -> list[Tensor]:
        """Per scale, the ``[3, C, T, W]`` tensor of the space-time planes (empty list in 3D)."""
        return [g["time"].planes for g in self.scales if "time" in g]

    def forward(self, x: Tensor, static_only: bool = False) -> Tensor:
        """Features ``[..., C * S]`` of points ``x`` ``[..., d]`` in [-1, 1].

        With ``static_only`` the space-time planes are taken to be 1 (the static part of a dynamic scene).
        """
        shape = x.shape[:-1]
        flat = x.reshape(-1, self.dims)
        outs = []
        for groups in self.scales:
            planes = list(groups["space"](flat).unbind(0))
            if "time" in groups and not static_only:
                planes += list(groups["time"](flat).unbind(0))
            combined = planes[0]
            for feat in planes[1:]:  # pairwise products back-propagate faster than torch.prod
                combined = combined * feat if self.reduce == "product" else combined + feat
            outs.append(combined)  # [C, N]
        return torch.cat(outs, dim=0).T.reshape(*shape, self.out_dim)


def _grouped(
    pairs: list[tuple[int, int]],
    res: list[int],
    num_components: int,
    init: str,
    init_range: tuple[float, float] = (0.1, 0.5),
) -> PlaneGroup:
    """One group for planes of one shape; the space planes of a scale are square, the time planes T x R."""
    shapes = {(res[b], res[a]) for a, b in pairs}
    if len(shapes) != 1:
        raise ConfigError(
            f"planes {pairs} must share a shape for grouping; got {sorted(shapes)} (use equal spatial resolutions)"
        )
    return PlaneGroup(pairs, shapes.pop(), num_components, init, init_range)
