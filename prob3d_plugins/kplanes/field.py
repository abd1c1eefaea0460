"""K-Planes radiance field and proposal density field (thesis sec. 5.2).

Decoders (``decoder=``):

- ``"explicit"``: a learned colour basis (eqs 5.6-5.7). ``sigma = trunc_exp(f . b_sigma - 1)`` with a bias-free
  linear ``b_sigma``; an MLP maps the raw unit view direction (3 values, no SH encoding, plus the appearance code)
  to 3 x M basis values ``b_i(d)`` and ``rgb_i = sigmoid(f . b_i(d))``. As in the reference
  (sarafridov/K-Planes ``plenoxels/models/kplane_field.py``), whose explicit proposal networks are linear too
  (:class:`KPlanesDensityField` with ``linear=True``).
- ``"hybrid"``: ``g_sigma(f) -> (sigma, f_hat)`` and ``rgb = g_rgb(f_hat, SH(d)[, appearance])`` (eq 5.8), with
  ``sigma = trunc_exp(x - 1)`` as in the reference (the same activation as the explicit decoder).

Both are pure torch (nerfstudio's ``MLP`` / ``SHEncoding`` with ``implementation="torch"``); with
``implementation="tcnn"`` and tinycudann installed, nerfstudio's tcnn versions are used. nerfstudio's torch
``SHEncoding`` expects unit directions while tcnn expects ``(d + 1) / 2``; we pass each what it expects (nerfacto
passes the shifted directions to both, nerfstudio issues #3463/#3315).

Appearance codes (``appearance_dim > 0``) feed only the colour branch, so they cannot change geometry. Training
rays use their image's code; evaluation rays (other images) use the mean code, or a code set with
:meth:`KPlanesField.set_test_appearance` (Phototourism-style test-time optimisation).
"""

from __future__ import annotations

from typing import Literal, Optional, Sequence

import torch
from nerfstudio.cameras.rays import RaySamples
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.field_components.activations import trunc_exp
from nerfstudio.field_components.encodings import SHEncoding
from nerfstudio.field_components.field_heads import FieldHeadNames
from nerfstudio.field_components.mlp import MLP
from nerfstudio.field_components.spatial_distortions import SpatialDistortion
from nerfstudio.fields.base_field import Field
from nerfstudio.utils.external import TCNN_EXISTS
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor, nn

from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.kplanes.encoding import KPlanesEncoding, Reduce, fast_path

Decoder = Literal["explicit", "hybrid"]
Implementation = Literal["tcnn", "torch"]


def decoder_mlp(
    in_dim: int,
    num_layers: int,
    width: int,
    out_dim: int,
    out_activation: Optional[nn.Module] = None,
    implementation: Implementation = "torch",
    linear: bool = False,
) -> nn.Module:
    """A ReLU MLP with ``num_layers`` linear layers and no biases, like the tinycudann fully fused MLPs of the
    reference implementation (nerfstudio's torch ``MLP`` always has biases). ``linear`` drops the hidden ReLUs (the
    reference's ``activation: None`` networks). Uses nerfstudio's tcnn MLP when ``implementation == "tcnn"`` and
    tinycudann is installed."""
    if implementation == "tcnn" and TCNN_EXISTS:
        return MLP(
            in_dim,
            num_layers,
            width,
            out_dim,
            activation=None if linear else nn.ReLU(),
            out_activation=out_activation,
            implementation="tcnn",
        )
    layers: list[nn.Module] = []
    dims = [in_dim] + [width] * (num_layers - 1) + [out_dim]
    for i in range(num_layers):
        layers.append(nn.Linear(dims[i], dims[i + 1], bias=False))
        if i < num_layers - 1 and not linear:
            layers.append(nn.ReLU())
    if out_activation is not None:
        layers.append(out_activation)
    return BiasFreeMLP(*layers)


class BiasFreeMLP(nn.Sequential):
    """The torch MLP of :func:`decoder_mlp`: an ``nn.Sequential`` (same children, same state-dict keys) whose forward
    applies each hidden ReLU in place on its linear layer's fresh output (one activation tensor fewer to allocate
    and write per layer; a linear layer's backward does not need its output, so autograd allows it). Values and
    gradients are those of the plain ``nn.Sequential`` (its forward runs while the fast path is off)."""

    chunk_rows: int = 4096
    """Rows per chunk of a forward without autograd on the CPU (the hidden activations stay in cache: ~2.5x faster
    for the proposal networks' 8 -> 64 -> 1 MLP at 64k points; each row's value is the same)."""

    def forward(self, x: Tensor) -> Tensor:  # type: ignore[override]
        if not fast_path():
            return super().forward(x)
        no_grad = not torch.is_grad_enabled() or not (
            x.requires_grad or any(p.requires_grad for p in self.parameters())
        )
        if no_grad and x.device.type == "cpu" and x.dim() == 2 and x.shape[0] > 2 * self.chunk_rows:
            first = self._layers(x[: self.chunk_rows])
            out = first.new_empty(x.shape[0], first.shape[1])
            out[: self.chunk_rows] = first
            for start in range(self.chunk_rows, x.shape[0], self.chunk_rows):
                out[start : start + self.chunk_rows] = self._layers(x[start : start + self.chunk_rows])
            return out
        return self._layers(x)

    def _layers(self, x: Tensor) -> Tensor:
        fresh = False  # whether x is a tensor this forward made (never modify the caller's input)
        for layer in self:
            if isinstance(layer, nn.ReLU) and fresh:
                x = torch.relu_(x)
            else:
                x = layer(x)
                fresh = isinstance(layer, nn.Linear)
        return x


def kplanes_inputs(
    positions: Tensor, times: Optional[Tensor], aabb: Tensor, spatial_distortion: Optional[SpatialDistortion], dims: int
) -> tuple[Tensor, Tensor]:
    """Map sample positions (and times in [0, 1]) to k-planes coordinates in [-1, 1]^d.

    Returns the coordinates and a ``[..., 1]`` mask of the points inside the grid (outside points get zero density).
    With a spatial distortion (scene contraction to the radius-2 ball / [-2, 2] cube) positions are contracted and
    halved; otherwise they are normalised by the scene box.
    """
    if spatial_distortion is not None:
        x = spatial_distortion(positions) / 2.0
    else:
        x = SceneBox.get_normalized_positions(positions, aabb) * 2.0 - 1.0
    if fast_path():
        inside = x.abs().amax(dim=-1, keepdim=True) < 1.0  # the same test in two passes over x instead of four
    else:
        inside = ((x > -1.0) & (x < 1.0)).all(dim=-1, keepdim=True)
    if dims == 4:
        if times is None:
            raise ConfigError("this k-planes field is dynamic (4D) but the samples carry no times")
        t = times.expand(*x.shape[:-1], 1) * 2.0 - 1.0
        x = torch.cat([x, t], dim=-1)
    return x, inside


class KPlanesField(Field):
    """K-Planes radiance field (see the module docstring)."""

    def __init__(
        self,
        aabb: Tensor,
        num_images: int,
        resolution: Sequence[int] = (128, 128, 128),
        num_components: int = 32,
        multiscale: Sequence[int] = (1, 2, 4),
        reduce: Reduce = "product",
        decoder: Decoder = "hybrid",
        spatial_distortion: Optional[SpatialDistortion] = None,
        appearance_dim: int = 0,
        geo_feat_dim: int = 15,
        hidden_dim: int = 64,
        hidden_dim_color: int = 64,
        explicit_layers: int = 1,
        explicit_width: int = 128,
        implementation: Implementation = "torch",
    ) -> None:
        super().__init__()
        self.register_buffer("aabb", aabb)
        self.num_images = num_images
        self.dims = len(resolution)
        self.decoder = decoder
        self.spatial_distortion = spatial_distortion
        self.implementation = implementation
        self.encoding = KPlanesEncoding(resolution, num_components, multiscale, reduce)
        self.direction_encoding = SHEncoding(levels=4, implementation=implementation)
        feat = self.encoding.out_dim
        self.appearance_dim = appearance_dim
        self.appearance_embedding = nn.Embedding(num_images, appearance_dim) if appearance_dim > 0 else None
        self._test_appearance: Optional[Tensor] = None
        self._warned_unseen = False
        dir_dim = self.direction_encoding.get_out_dim()
        if decoder == "hybrid":
            self.sigma_net = decoder_mlp(feat, 2, hidden_dim, geo_feat_dim + 1, implementation=implementation)
            self.color_net = decoder_mlp(
                dir_dim + geo_feat_dim + appearance_dim, 3, hidden_dim_color, 3, nn.Sigmoid(), implementation
            )
        elif decoder == "explicit":
            self.sigma_basis = nn.Linear(feat, 1, bias=False)
            self.color_basis = decoder_mlp(
                3 + appearance_dim, explicit_layers + 1, explicit_width, 3 * feat, implementation=implementation
            )
        else:
            raise ConfigError(f"decoder must be 'explicit' or 'hybrid', got {decoder!r}")

    # --- geometry ----------------------------------------------------------------------------------------------
    def features(self, ray_samples: RaySamples, static_only: bool = False) -> tuple[Tensor, Tensor]:
        """k-planes features ``f(q)`` of the samples and their inside-the-grid mask."""
        x, inside = kplanes_inputs(
            ray_samples.frustums.get_positions(), ray_samples.times, self.aabb, self.spatial_distortion, self.dims
        )
        return self.encoding(x, static_only=static_only), inside

    def get_density(self, ray_samples: RaySamples, static_only: bool = False) -> tuple[Tensor, Tensor]:
        """Density ``[..., 1]`` and the features passed on to the colour decoder."""
        feats, inside = self.features(ray_samples, static_only)
        if self.decoder == "hybrid":
            h = self.sigma_net(feats.reshape(-1, feats.shape[-1])).reshape(*feats.shape[:-1], -1)
            density = trunc_exp(h[..., :1].float() - 1.0)
            geo = h[..., 1:]
        else:
            density = trunc_exp(self.sigma_basis(feats).float() - 1.0)
            geo = feats
        return density * inside, geo

    # --- colour --------------------------------------------------------------------------------------------------
    def set_test_appearance(self, code: Optional[Tensor]) -> None:
        """Use ``code`` (``[appearance_dim]``) for evaluation rays instead of the mean code (None resets)."""
        self._test_appearance = code

    def mean_appearance(self) -> Tensor:
        """The mean of the training images' appearance codes."""
        assert self.appearance_embedding is not None
        return self.appearance_embedding.weight.mean(dim=0)

    def appearance(self, camera_indices: Tensor) -> Tensor:
        """Appearance codes ``[..., A]`` for samples of the given camera indices."""
        assert self.appearance_embedding is not None
        shape = (*camera_indices.shape, self.appearance_dim)
        if not self.training:
            code = self._test_appearance if self._test_appearance is not None else self.mean_appearance()
            return code.expand(shape)
        idx = camera_indices.long()
        unseen = idx >= self.num_images
        if unseen.any():
            if not self._warned_unseen:
                self._warned_unseen = True
                CONSOLE.print(
                    f"[yellow]k-planes: image index {int(idx.max())} has no appearance code (only {self.num_images}); using the mean code"
                )
            codes = self.appearance_embedding(idx.clamp(max=self.num_images - 1))
            return torch.where(unseen[..., None], self.mean_appearance().expand(shape), codes)
        return self.appearance_embedding(idx)

    def get_outputs(
        self, ray_samples: RaySamples, density_embedding: Optional[Tensor] = None
    ) -> dict[FieldHeadNames, Tensor]:
        """RGB of the samples from the features returned by :meth:`get_density`."""
        assert density_embedding is not None
        directions = ray_samples.frustums.directions
        lead = directions.shape[:-1]
        if self.decoder == "explicit":
            d = directions.reshape(-1, 3)  # the reference feeds the raw direction to the colour basis
        else:
            sh_in = (directions + 1.0) / 2.0 if self.implementation == "tcnn" else directions
            d = self.direction_encoding(sh_in.reshape(-1, 3))
        extra = []
        if self.appearance_embedding is not None:
            assert ray_samples.camera_indices is not None
            extra.append(self.appearance(ray_samples.camera_indices.squeeze(-1)).reshape(-1, self.appearance_dim))
        feats = density_embedding.reshape(d.shape[0], -1)
        if self.decoder == "hybrid":
            rgb = self.color_net(torch.cat([d, feats, *extra], dim=-1))
        else:
            basis = self.color_basis(torch.cat([d, *extra], dim=-1)).reshape(d.shape[0], 3, feats.shape[-1])
            rgb = torch.sigmoid((basis * feats[:, None, :]).sum(dim=-1))
        return {FieldHeadNames.RGB: rgb.reshape(*lead, 3).to(directions)}

    def forward_static(self, ray_samples: RaySamples) -> dict[FieldHeadNames, Tensor]:
        """Field outputs with the space-time planes set to 1: the static part of a dynamic scene."""
        density, geo = self.get_density(ray_samples, static_only=True)
        out = self.get_outputs(ray_samples, geo)
        out[FieldHeadNames.DENSITY] = density
        return out


class KPlanesDensityField(Field):
    """Proposal density field: single-scale k-planes (few features) and a tiny MLP, ``sigma = trunc_exp(x - 1)``.

    As in the reference: planes initialised U(0.1, 0.15) (space-time planes 1), a 64-wide MLP with one hidden layer,
    linear (no ReLU) when ``linear`` (the reference's explicit models).

    Unlike nerfstudio's ``Field.density_fn``, :meth:`density_fn` uses the ``times`` it is given, so dynamic
    proposal networks see time.
    """

    def __init__(
        self,
        aabb: Tensor,
        resolution: Sequence[int] = (128, 128, 128),
        num_components: int = 8,
        spatial_distortion: Optional[SpatialDistortion] = None,
        hidden_dim: int = 64,
        reduce: Reduce = "product",
        linear: bool = False,
    ) -> None:
        super().__init__()
        self.register_buffer("aabb", aabb)
        self.dims = len(resolution)
        self.spatial_distortion = spatial_distortion
        self.encoding = KPlanesEncoding(resolution, num_components, (1,), reduce, space_init=(0.1, 0.15))
        self.sigma_net = decoder_mlp(num_components, 2, hidden_dim, 1, linear=linear)

    def density_at(self, positions: Tensor, times: Optional[Tensor] = None) -> Tensor:
        """Density ``[..., 1]`` at world positions (and times)."""
        x, inside = kplanes_inputs(positions, times, self.aabb, self.spatial_distortion, self.dims)
        feats = self.encoding(x)
        h = self.sigma_net(feats.reshape(-1, feats.shape[-1])).reshape(*feats.shape[:-1], 1)
        return trunc_exp(h.float() - 1.0) * inside

    def density_fn(self, positions: Tensor, times: Optional[Tensor] = None) -> Tensor:
        """Density at positions and times (times are used, not dropped)."""
        return self.density_at(positions, times)

    def get_density(self, ray_samples: RaySamples) -> tuple[Tensor, None]:
        """Density of ray samples."""
        return self.density_at(ray_samples.frustums.get_positions(), ray_samples.times), None

    def get_outputs(self, ray_samples: RaySamples, density_embedding: Optional[Tensor] = None) -> dict:
        """A density field has no other outputs."""
        return {}
