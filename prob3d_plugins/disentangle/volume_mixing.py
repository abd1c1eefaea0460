"""Volume mixing of the full and background volumes (thesis ch. 6, eqs 6.2-6.3), and rigid/similarity transforms of
ray samples (the object controls of section 6.2).

Both volumes are evaluated on the *same* ray samples, so sample i of a ray is the same point in both. Per sample, the
full volume has weight ``w_full`` and colour ``c_full``, the background volume ``w_bg`` and ``c_bg``.

**Foreground (eq 6.2).** ``w_fg = w_full - w_bg``. We read the colour part of eq 6.2 in *premultiplied* colour, as
volume mixing [DCH88] does: the light the foreground adds at sample i is ``e_fg = w_full c_full - w_bg c_bg``, so
``c_fg = e_fg / w_fg``. With this reading eq 6.3 on unedited volumes gives back the full render exactly,
``sum w_bg c_bg + w_fg c_fg = sum w_full c_full``. The literal ``c_fg = c_full - c_bg`` would instead give
``sum w_full c_full + 2 w_bg c_bg - w_full c_bg - w_bg c_full``, which is not the full render unless the background is
empty. Where the two volumes agree (``w_fg ~ 0``) the foreground light reduces to ``w_bg (c_full - c_bg)``, the
paper's colour difference (correlated effects such as reflections on the object).

**Negative weights.** ``w_fg < 0`` where the background volume has more mass than the full one. That is mostly the
background surface hidden behind the object, which the full volume never sees (its transmittance is ~0 there) but the
background volume fills in. These weights are *kept, signed,* wherever the foreground is recombined in place: they
remove the hidden background's light, which is what makes the recombination exact. They are *clamped at 0* wherever
the foreground is shown on its own (its image, accumulation and depth), because a negative opacity has no meaning
there, and for the ``occlusion`` composite of a moved foreground (see :func:`recombine`).

**Recolouring (camouflage, semantic editing).** New foreground colours ``cbar`` replace the colour of the
*positive* foreground samples only (the object): their light becomes ``w_fg cbar``. The negative samples keep their
light ``w_full c_full - w_bg c_bg``, which cancels the hidden background with the background's *own* colours
(:func:`recoloured_light`). Multiplying the signed weights by ``cbar`` instead would give
``c_bg(hidden) + cbar (w_object - w_hidden)``: for an opaque object in front of an opaque wall that is the
background whatever ``cbar`` is, so the eq 6.4 loss would be ~0 for any colour field.

**Composites (which to use).** ``signed`` is eq 6.3 as written; it is exact for the foreground *in place* (the
identity transform and recolouring). ``occlusion`` is the default for every other transform: the negative weights
belong to the background behind the object's *old* place, so after a move they would darken the new place and
brighten nothing; instead the moved object occludes what is behind its new place. ``prob3d_plugins/disentangle/
tasks.py`` can also confine a move to the object's box (``transform_composite(confine=True)``, ``--confine``; our
variant, off by default).

**Ablation (Fig. 6.9 c2-c4).** :func:`composition_alternative` gives the thesis' alternatives to eq 6.3 for a
moved object (the full volume's colours or weights in place of the foreground's, or the sum of weights times the
sum of colours), for scoring against the exact edit only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import torch
from nerfstudio.cameras.rays import Frustums, RaySamples
from torch import Tensor

from prob3d_plugins.common.errors import ConfigError, DataError

Composite = Literal["signed", "occlusion"]


@dataclass
class Volume:
    """Per-sample weights ``[..., S, 1]`` and colours ``[..., S, 3]`` of one volume on shared ray samples."""

    weights: Tensor
    """Volume-rendering weights of each sample."""
    colours: Tensor
    """Colour of each sample."""

    @property
    def light(self) -> Tensor:
        """Premultiplied colour ``w * c`` per sample."""
        return self.weights * self.colours


@dataclass
class Foreground:
    """The foreground volume of eq 6.2: signed weights and the premultiplied light it adds per sample."""

    weights: Tensor
    """``w_full - w_bg`` (signed), ``[..., S, 1]``."""
    light: Tensor
    """``w_full c_full - w_bg c_bg``, ``[..., S, 3]``."""

    @property
    def positive_weights(self) -> Tensor:
        """The weights clamped at 0: the foreground on its own."""
        return self.weights.clamp_min(0.0)


def foreground_volume(full: Volume, background: Volume) -> Foreground:
    """Eq 6.2: the foreground as the volumetric difference of the full and background volumes (premultiplied
    colours; see the module docstring)."""
    return Foreground(weights=full.weights - background.weights, light=full.light - background.light)


def render_foreground(fg: Foreground, eps: float = 1e-10) -> dict[str, Tensor]:
    """The foreground shown on its own: its light over non-negative-weight samples, accumulation and expected-depth
    weights (negative weights clamped to 0). Returns ``rgb`` ``[..., 3]`` (clamped to [0, 1]), ``accumulation``
    ``[..., 1]`` and ``weights`` (the clamped per-sample weights, for a depth renderer)."""
    w = fg.positive_weights
    light = torch.where(fg.weights >= 0, fg.light, torch.zeros_like(fg.light))
    return {"rgb": light.sum(dim=-2).clamp(0.0, 1.0), "accumulation": w.sum(dim=-2), "weights": w}


def recoloured_light(fg: Foreground, colours: Tensor) -> Tensor:
    """Premultiplied light ``[..., S, 3]`` of the foreground with new ``colours`` ``[..., S, 3]``: ``w_fg cbar`` on
    its positive samples (the object), its own light on the negative ones (the hidden background, cancelled with
    the background's own colours; see the module docstring). With ``colours`` = the foreground's own colours
    ``fg.light / fg.weights`` it gives back ``fg.light``."""
    return torch.where(fg.weights >= 0, fg.weights * colours, fg.light)


def _accumulated_before(weights: Tensor) -> Tensor:
    """Opacity accumulated strictly before each sample, ``A_i = min(1, sum_{j<i} w_j)``."""
    cum = torch.cumsum(weights, dim=-2) - weights
    return cum.clamp(0.0, 1.0)


def recombine(
    background: Volume,
    fg_weights: Tensor,
    fg_light: Tensor,
    composite: Composite = "signed",
) -> Tensor:
    """Eq 6.3: ``c'(r) = sum_i wbar_bg c_bg + wbar_fg cbar_fg``, with the foreground given premultiplied
    (``fg_light = wbar_fg cbar_fg``). Returns ``[..., 3]``.

    - ``signed``: the equation as written, with the foreground's signed weights. Unedited volumes give back the full
      render exactly, and an identity transform is a no-op.
    - ``occlusion``: eq 6.3 with the modified weights ``wbar_bg = w_bg (1 - A_fg)`` and ``wbar_fg = w_fg^+ (1 - A_bg)``,
      where ``A`` is the opacity each volume has accumulated in front of the sample. A *moved* object then hides the
      background behind its new place (and is hidden by background in front of it) instead of adding light to it;
      its negative weights, which cancelled the background behind its *old* place, are dropped.
    """
    if composite == "signed":
        return (background.light + fg_light).sum(dim=-2)
    if composite != "occlusion":
        raise ConfigError(f"unknown composite {composite!r}; choose signed or occlusion")
    w_fg = fg_weights.clamp_min(0.0)
    light_fg = torch.where(fg_weights >= 0, fg_light, torch.zeros_like(fg_light))
    bg_part = background.light * (1.0 - _accumulated_before(w_fg))
    fg_part = light_fg * (1.0 - _accumulated_before(background.weights))
    return (bg_part + fg_part).sum(dim=-2)


def recombine_weights(background_weights: Tensor, fg_weights: Tensor, composite: Composite = "signed") -> Tensor:
    """Per-sample weights ``[..., S, 1]`` of the composite of :func:`recombine` (for its accumulation and depth)."""
    if composite == "signed":
        return background_weights + fg_weights
    if composite != "occlusion":
        raise ConfigError(f"unknown composite {composite!r}; choose signed or occlusion")
    w_fg = fg_weights.clamp_min(0.0)
    return background_weights * (1.0 - _accumulated_before(w_fg)) + w_fg * (
        1.0 - _accumulated_before(background_weights)
    )


Alternative = Literal["c2-full-colour", "c3-full-weights", "c4-sum-product"]
ALTERNATIVES: tuple = ("c2-full-colour", "c3-full-weights", "c4-sum-product")
"""The alternatives to eq 6.3 of the thesis' composition ablation (Fig. 6.9 c2-c4); c1 is eq 6.3 itself."""


def composition_alternative(
    background: Volume, full_moved: Volume, background_moved: Volume, kind: Alternative, eps: float = 1e-6
) -> tuple[Tensor, Tensor]:
    """Fig. 6.9 (c2-c4), for the ablation only: alternatives to eq 6.3 for a moved foreground. ``background`` is the
    unmoved background volume; ``full_moved`` and ``background_moved`` are both volumes evaluated at ``T^-1(p)``
    (their difference is the moved foreground, ``w_fg``, ``c_fg = e_fg / w_fg`` in our premultiplied reading of
    eq 6.2, 0 where ``|w_fg| < eps``). Returns the light ``[..., 3]`` and per-sample weights ``[..., S, 1]``:

    - ``c2-full-colour``: ``sum_i w_bg c_bg + w_fg c_full`` (the full volume's colour instead of the foreground's);
    - ``c3-full-weights``: ``sum_i w_bg c_bg + w_full c_fg`` (the full volume's weights instead of the foreground's);
    - ``c4-sum-product``: ``sum_i (w_bg + w_fg) (c_bg + c_fg)``."""
    fg = foreground_volume(full_moved, background_moved)
    safe = torch.where(fg.weights.abs() < eps, torch.ones_like(fg.weights), fg.weights)
    c_fg = torch.where(fg.weights.abs() < eps, torch.zeros_like(fg.light), fg.light / safe)
    w_bg, c_bg = background.weights, background.colours
    if kind == "c2-full-colour":
        return (w_bg * c_bg + fg.weights * full_moved.colours).sum(dim=-2), w_bg + fg.weights
    if kind == "c3-full-weights":
        return (w_bg * c_bg + full_moved.weights * c_fg).sum(dim=-2), w_bg + full_moved.weights
    if kind == "c4-sum-product":
        return ((w_bg + fg.weights) * (c_bg + c_fg)).sum(dim=-2), w_bg + fg.weights
    raise ConfigError(f"unknown composition alternative {kind!r}; choose {', '.join(ALTERNATIVES)}")


def default_composite(transform: Similarity, atol: float = 1e-6) -> Composite:
    """``signed`` for the identity (the foreground in place, where eq 6.3 is exact), ``occlusion`` otherwise."""
    return "signed" if transform.is_identity(atol) else "occlusion"


@dataclass
class Similarity:
    """A similarity transform ``T(x) = s R x + t`` of the foreground (in the model's coordinates)."""

    rotation: Tensor
    """``[3, 3]`` rotation matrix R."""
    translation: Tensor
    """``[3]`` translation t."""
    scale: float = 1.0
    """Uniform scale s > 0."""

    @classmethod
    def from_params(
        cls,
        translation: tuple[float, float, float] = (0.0, 0.0, 0.0),
        rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0),
        scale: float = 1.0,
        centre: Optional[tuple[float, float, float]] = None,
    ) -> Similarity:
        """Build T from a translation, XYZ Euler angles (degrees, applied x then y then z) and a scale about
        ``centre`` (the origin when None): ``T(x) = s R (x - c) + c + t``."""
        if scale <= 0:
            raise ConfigError(f"scale must be > 0, got {scale}")
        ax, ay, az = (torch.deg2rad(torch.tensor(a, dtype=torch.float64)) for a in rotation_deg)
        rx = torch.tensor([[1, 0, 0], [0, torch.cos(ax), -torch.sin(ax)], [0, torch.sin(ax), torch.cos(ax)]])
        ry = torch.tensor([[torch.cos(ay), 0, torch.sin(ay)], [0, 1, 0], [-torch.sin(ay), 0, torch.cos(ay)]])
        rz = torch.tensor([[torch.cos(az), -torch.sin(az), 0], [torch.sin(az), torch.cos(az), 0], [0, 0, 1]])
        r = (rz @ ry @ rx).float()
        c = torch.zeros(3) if centre is None else torch.tensor(centre, dtype=torch.float32)
        t = torch.tensor(translation, dtype=torch.float32) + c - scale * (r @ c)
        return cls(rotation=r, translation=t, scale=float(scale))

    @classmethod
    def from_matrix(cls, matrix) -> Similarity:
        """From a 4x4 (or 3x4) similarity matrix ``[s R | t]``."""
        m = torch.as_tensor(matrix, dtype=torch.float64)
        lin = m[:3, :3]
        det = float(torch.linalg.det(lin))
        if det <= 0:
            raise DataError(f"not a similarity transform (det {det:.3g} <= 0)")
        s = det ** (1.0 / 3.0)
        r = lin / s
        if float((r @ r.T - torch.eye(3, dtype=torch.float64)).abs().max()) > 1e-4:
            raise DataError("not a similarity transform (the linear part is not a scaled rotation)")
        return cls(rotation=r.float(), translation=m[:3, 3].float(), scale=float(s))

    def matrix(self) -> Tensor:
        """The 4x4 matrix ``[s R | t]`` (float64)."""
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :3] = self.scale * self.rotation.double()
        m[:3, 3] = self.translation.double()
        return m

    @classmethod
    def identity(cls) -> Similarity:
        """The identity transform."""
        return cls(rotation=torch.eye(3), translation=torch.zeros(3), scale=1.0)

    def is_identity(self, atol: float = 1e-6) -> bool:
        """True when T is the identity (within ``atol``)."""
        return bool((self.matrix() - torch.eye(4, dtype=torch.float64)).abs().max() <= atol)

    def apply(self, points: Tensor) -> Tensor:
        """T(x) for ``[..., 3]`` points."""
        r, t = self.rotation.to(points), self.translation.to(points)
        return self.scale * points @ r.T + t

    def inverse_apply(self, points: Tensor) -> Tensor:
        """T^-1(p) = R^T (p - t) / s for ``[..., 3]`` points."""
        r, t = self.rotation.to(points), self.translation.to(points)
        return ((points - t) @ r) / self.scale


def transform_ray_samples(ray_samples: RaySamples, transform: Similarity) -> RaySamples:
    """Ray samples at ``T^-1(p)`` (section 6.2, object transformation): origins map through T^-1, directions through
    R^T, and distances along the ray divide by s. Every sample then sits at T^-1 of its original position, and
    ``get_weights`` on the new samples integrates density over the shrunk intervals, so a scaled object keeps its
    optical thickness. Camera indices and other metadata are kept."""
    fr = ray_samples.frustums
    r = transform.rotation.to(fr.origins)
    origins = transform.inverse_apply(fr.origins)
    directions = fr.directions @ r
    s = transform.scale
    new = Frustums(
        origins=origins,
        directions=directions,
        starts=fr.starts / s,
        ends=fr.ends / s,
        pixel_area=fr.pixel_area / (s * s),
        offsets=None if fr.offsets is None else (fr.offsets @ r) / s,
    )
    return RaySamples(
        frustums=new,
        camera_indices=ray_samples.camera_indices,
        deltas=None if ray_samples.deltas is None else ray_samples.deltas / s,
        spacing_starts=ray_samples.spacing_starts,
        spacing_ends=ray_samples.spacing_ends,
        spacing_to_euclidean_fn=ray_samples.spacing_to_euclidean_fn,
        metadata=ray_samples.metadata,
        times=ray_samples.times,
    )
