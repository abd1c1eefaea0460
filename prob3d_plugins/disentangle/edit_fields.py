"""Small fields optimised by the manipulations of thesis section 6.2, on top of a trained disentangled model.

- :class:`ColourField`: new foreground colours ``cbar_fg(x)`` or, with ``view_dependent``, ``cbar_fg(x, d)``
  (camouflage, eq 6.4; semantic editing, eqs 6.6-6.8). Geometry is not part of it: the foreground's weights stay
  those of the trained volumes. The thesis' colour field is a NeRF's (position and view direction); a field of
  position only cannot show a different background to each view, which caps camouflage in front of a textured
  background that the object hides at different places from different views.
- :class:`ResidualField`: a residual volume (density and colour) that can only *add* light (non-negative
  inpainting, eq 6.5): its weights are >= 0 by volume rendering and its colours lie in [0, 1] (sigmoid).

Both are a multi-resolution hash grid (nerfstudio's ``HashEncoding``, pure torch by default) and a small MLP over
positions normalised to the scene box.
"""

from __future__ import annotations

from typing import Literal, Optional

import torch
from nerfstudio.field_components.activations import trunc_exp
from nerfstudio.field_components.encodings import HashEncoding, SHEncoding
from nerfstudio.field_components.mlp import MLP
from torch import Tensor, nn

from prob3d_plugins.common.errors import ConfigError


class _GridMLP(nn.Module):
    def __init__(
        self,
        aabb: Tensor,
        out_dim: int,
        num_levels: int = 8,
        max_res: int = 256,
        log2_hashmap_size: int = 16,
        hidden_dim: int = 32,
        implementation: Literal["tcnn", "torch"] = "torch",
        direction_levels: int = 0,
    ) -> None:
        super().__init__()
        self.register_buffer("aabb", aabb.clone().float())
        self.encoding = HashEncoding(
            num_levels=num_levels,
            min_res=16,
            max_res=max_res,
            log2_hashmap_size=log2_hashmap_size,
            features_per_level=2,
            implementation=implementation,
        )
        self.direction_encoding = SHEncoding(levels=direction_levels) if direction_levels > 0 else None
        extra = 0 if self.direction_encoding is None else self.direction_encoding.get_out_dim()
        self.mlp = MLP(
            in_dim=self.encoding.get_out_dim() + extra,
            num_layers=2,
            layer_width=hidden_dim,
            out_dim=out_dim,
            implementation="torch",
        )

    def features(self, positions: Tensor, directions: Optional[Tensor] = None) -> Tensor:
        lo, hi = self.aabb[0].to(positions), self.aabb[1].to(positions)
        x = ((positions - lo) / (hi - lo)).clamp(0.0, 1.0)
        h = self.encoding(x.reshape(-1, 3))
        if self.direction_encoding is not None:
            if directions is None:
                raise ConfigError("a view-dependent colour field needs the ray directions")
            d = torch.nn.functional.normalize(directions.expand_as(positions).reshape(-1, 3), dim=-1)
            h = torch.cat([h, self.direction_encoding(d)], dim=-1)
        return self.mlp(h).reshape(*positions.shape[:-1], -1)


class ColourField(_GridMLP):
    """Colours in [0, 1] at 3D positions (no density): ``forward(positions [..., 3], directions) -> [..., 3]``.

    ``view_dependent`` adds the view direction (spherical harmonics of degree ``direction_levels - 1``, as in
    nerfacto's colour head) to the MLP's input; without it ``directions`` is ignored."""

    def __init__(self, aabb: Tensor, view_dependent: bool = False, direction_levels: int = 4, **kwargs) -> None:
        super().__init__(aabb, out_dim=3, direction_levels=direction_levels if view_dependent else 0, **kwargs)
        self.view_dependent = view_dependent

    def forward(self, positions: Tensor, directions: Optional[Tensor] = None) -> Tensor:
        return torch.sigmoid(self.features(positions, directions))


class ResidualField(_GridMLP):
    """A residual volume: ``forward(positions) -> (density [..., 1] >= 0, colour [..., 3] in [0, 1])``.

    ``init_density`` sets the starting density (low, so the residual starts near zero light)."""

    def __init__(self, aabb: Tensor, init_density: float = 1e-2, **kwargs) -> None:
        super().__init__(aabb, out_dim=4, **kwargs)
        self.log_init = float(torch.log(torch.tensor(init_density)))

    def forward(self, positions: Tensor) -> tuple[Tensor, Tensor]:
        h = self.features(positions)
        return trunc_exp(h[..., :1] + self.log_init), torch.sigmoid(h[..., 1:])
