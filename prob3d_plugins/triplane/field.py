"""The two shared decoders of the triplane-latent model (poster: "latent decoder D1", "triplane decoder D2").

- :class:`LatentDecoder` (D1): a small conv net that maps a compressed latent grid ``Z [C, r, r]`` (bounded to
  [-1, 1] by the model) to a triplane ``[3, F, R, R]`` with ``R = r * 2^num_upsamples``: conv, then per level
  nearest upsampling x2 and two 3x3 convs (SiLU), then a 1x1 conv to ``3F`` channels split into the xy, xz and yz
  planes (the channel layout SSDNeRF uses when it reshapes ``(3, 6, 128, 128)`` codes to 18 channels).
- :class:`TriplaneDecoder` (D2): bilinear ``grid_sample`` of each plane at the projected sample positions
  (``align_corners=False``, border padding, as SSDNeRF), the three F-d features **concatenated** (3F-d), then an MLP
  (SiLU) to density (softplus, shifted so that an all-zero feature gives a low density) and RGB (sigmoid).

Concatenation, not the Hadamard product (K-Planes): (i) the latents start at ~0 (uniform +-1e-4 as SSDNeRF), and a
product of near-zero plane features has near-zero gradient with respect to every plane, so auto-decoding would
stall at the start; with concatenation every plane gets an O(1) gradient; (ii) with a compressed latent the planes
are tiny (F = 8), and a product of F-d features is an F-d feature (it can only express axis-separable functions per
channel), while concatenation keeps 3F inputs and lets the MLP combine planes; (iii) it is SSDNeRF's choice, whose
guidance settings we follow. The product is available (``feature_mode="product"``) for comparison.

No view dependence: the toy collections are diffuse (a direction input would only add variance to the posterior).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Tuple, Type

import torch
import torch.nn.functional as F
from nerfstudio.configs.base_config import InstantiateConfig
from torch import Tensor, nn

from prob3d_plugins.common.fast_paths import fast_path


@dataclass
class LatentDecoderConfig(InstantiateConfig):
    """D1: latent grid -> triplane."""

    _target: Type = field(default_factory=lambda: LatentDecoder)
    """Target class to instantiate."""
    latent_channels: int = 8
    """C: channels of the latent grid."""
    hidden_channels: int = 64
    """Channels of the conv layers."""
    num_upsamples: int = 2
    """Upsampling levels (x2 each): plane resolution R = r * 2^num_upsamples."""
    plane_features: int = 8
    """F: feature channels per plane."""


class LatentDecoder(nn.Module):
    """D1 (see the module docstring). Input ``[B, C, r, r]``, output ``[B, 3, F, R, R]``."""

    def __init__(self, config: LatentDecoderConfig) -> None:
        super().__init__()
        self.config = config
        h = config.hidden_channels
        layers: list[nn.Module] = [nn.Conv2d(config.latent_channels, h, 3, padding=1), nn.SiLU()]
        for _ in range(config.num_upsamples):
            layers += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(h, h, 3, padding=1), nn.SiLU()]
            layers += [nn.Conv2d(h, h, 3, padding=1), nn.SiLU()]
        layers.append(nn.Conv2d(h, 3 * config.plane_features, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, z: Tensor) -> Tensor:
        """Triplanes ``[B, 3, F, R, R]`` of latents ``[B, C, r, r]``."""
        out = self.net(z)
        b, _, r1, r2 = out.shape
        return out.reshape(b, 3, self.config.plane_features, r1, r2)


@dataclass
class TriplaneDecoderConfig(InstantiateConfig):
    """D2: triplane features at a point -> (density, RGB)."""

    _target: Type = field(default_factory=lambda: TriplaneDecoder)
    """Target class to instantiate."""
    plane_features: int = 8
    """F: feature channels per plane (must equal D1's)."""
    hidden_dim: int = 64
    """Width of the MLP."""
    num_layers: int = 2
    """Hidden layers of the MLP."""
    feature_mode: Literal["concat", "product"] = "concat"
    """How the three plane features are combined (see the module docstring for why concatenation)."""
    density_bias: float = -4.0
    """Added to the density logit before softplus (a low initial density: empty space renders white)."""


PLANE_AXES: Tuple[Tuple[int, int], ...] = ((0, 1), (0, 2), (1, 2))
"""Coordinate pairs of the xy, xz and yz planes."""


_AXES_FLAT = torch.tensor([a for axes in PLANE_AXES for a in axes])


def sample_planes(planes: Tensor, points: Tensor) -> Tensor:
    """Bilinear features ``[3, N, F]`` of one triplane ``[3, F, R, R]`` at ``points [N, 3]`` in [-1, 1]^3.

    The three planes are sampled in one batched ``grid_sample`` on a ``[3, 1, N, 2]`` grid built with one
    ``index_select`` (faster on the CPU than a ``[3, N, 1, 2]`` grid stacked from three column gathers, same values:
    :func:`_reference_sample_planes`, ``tests/test_throughput_equality.py``)."""
    if not fast_path():
        return _reference_sample_planes(planes, points)
    n = points.shape[0]
    coords = points.index_select(1, _AXES_FLAT.to(points.device)).view(n, len(PLANE_AXES), 2)
    grids = coords.permute(1, 0, 2).unsqueeze(1)  # [3, 1, N, 2]
    feats = F.grid_sample(planes, grids, mode="bilinear", padding_mode="border", align_corners=False)
    return feats[:, :, 0].permute(0, 2, 1)


def _reference_sample_planes(planes: Tensor, points: Tensor) -> Tensor:
    """:func:`sample_planes` as it was before issue 31 (kept for the equality test)."""
    grids = torch.stack([points[:, list(axes)] for axes in PLANE_AXES])[:, :, None, :]  # [3, N, 1, 2]
    feats = F.grid_sample(planes, grids, mode="bilinear", padding_mode="border", align_corners=False)
    return feats[..., 0].permute(0, 2, 1)


class TriplaneDecoder(nn.Module):
    """D2 (see the module docstring)."""

    def __init__(self, config: TriplaneDecoderConfig) -> None:
        super().__init__()
        self.config = config
        width = 3 * config.plane_features if config.feature_mode == "concat" else config.plane_features
        layers: list[nn.Module] = []
        for _ in range(config.num_layers):
            layers += [nn.Linear(width, config.hidden_dim), nn.SiLU()]
            width = config.hidden_dim
        self.trunk = nn.Sequential(*layers)
        self.head = nn.Linear(width, 4)

    def combine(self, feats: Tensor) -> Tensor:
        """``[3, N, F]`` plane features -> the MLP input ``[N, 3F]`` (concat) or ``[N, F]`` (product)."""
        if self.config.feature_mode == "concat":
            return feats.permute(1, 0, 2).reshape(feats.shape[1], -1)
        return feats[0] * feats[1] * feats[2]

    def forward(self, planes: Tensor, points: Tensor) -> Tuple[Tensor, Tensor]:
        """(density ``[N, 1]``, rgb ``[N, 3]``) of one triplane at ``points [N, 3]`` in [-1, 1]^3."""
        out = self.head(self.trunk(self.combine(sample_planes(planes, points))))
        density = F.softplus(out[:, :1] + self.config.density_bias) * 10.0
        return density, torch.sigmoid(out[:, 1:])
