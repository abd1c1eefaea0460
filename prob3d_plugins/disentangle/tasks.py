"""The manipulations of thesis section 6.2 on a trained ``disentangled-nerf`` model: removal, transformation,
camouflage (eq 6.4), non-negative inpainting (eq 6.5) and semantic editing (eqs 6.6-6.8).

Every task is a *renderer*: a callable ``ray_bundle -> {"rgb", "depth", "accumulation", ...}`` over rays that have
been through the model's collider. Optimising tasks (camouflage, non-negative, semantic) first fit a small field
(``prob3d_plugins/disentangle/edit_fields.py``) on rays of the training cameras; the trained volumes stay frozen.

Several objects: every task edits the model's *active* object (``model.set_active_object(k)``; the CLI's
``--object``), whose foreground is the full volume minus that object's background volume.
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass
from typing import Callable, Dict, Optional, Tuple

import torch
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.cameras.rays import RayBundle, RaySamples
from nerfstudio.model_components.renderers import RGBRenderer
from torch import Tensor

from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.common.progress import track
from prob3d_plugins.disentangle.edit_fields import ColourField, ResidualField
from prob3d_plugins.disentangle.losses import camouflage_loss, non_negative_loss, semantic_loss
from prob3d_plugins.disentangle.model import DisentangledModel
from prob3d_plugins.disentangle.volume_mixing import (
    Alternative,
    Composite,
    Foreground,
    Similarity,
    Volume,
    composition_alternative,
    default_composite,
    foreground_volume,
    recoloured_light,
    recombine,
    recombine_weights,
    render_foreground,
    transform_ray_samples,
)

Renderer = Callable[[RayBundle], Dict[str, Tensor]]


class ManipulationError(Prob3dError, ValueError):
    """A manipulation cannot run (wrong model, bad parameters); the message says why."""


@dataclass
class SampledVolumes:
    """Both volumes and the foreground on the shared samples of a batch of rays."""

    ray_samples: RaySamples
    """The shared samples."""
    full: Volume
    """The full volume."""
    background: Volume
    """The background volume."""
    foreground: Foreground
    """Their difference (eq 6.2)."""


def check_model(model: DisentangledModel) -> None:
    """Raise :class:`ManipulationError` unless the model has both volumes."""
    if not isinstance(model, DisentangledModel) or model.bg_field is None:
        raise ManipulationError(
            "manipulations need a disentangled-nerf model with a background volume "
            f"(got {type(model).__name__}{' without a background volume' if isinstance(model, DisentangledModel) else ''})"
        )


def sample_volumes(
    model: DisentangledModel, ray_bundle: RayBundle, density_fns: Optional[list] = None
) -> SampledVolumes:
    """Sample once and evaluate both volumes (the rays must have nears/fars: pass them through ``model.collider``).
    ``density_fns`` replaces the proposal density functions.

    ``model`` only needs ``sample(ray_bundle, density_fns)`` and ``volumes(ray_samples)`` (a
    :class:`DisentangledModel`, or an analytic scene in the tests)."""
    ray_samples, _, _ = model.sample(ray_bundle, density_fns)
    full, background = model.volumes(ray_samples)
    assert background is not None
    return SampledVolumes(ray_samples, full, background, foreground_volume(full, background))


def eval_background_colour(model: DisentangledModel, device: Optional[torch.device] = None) -> Tensor:
    """The evaluation background colour ``[3]`` (``eval_background_color``) that every renderer here blends behind
    what is not opaque (on ``device``, default the model's)."""
    where = model.device if device is None else device
    return RGBRenderer.get_background_color(model.config.eval_background_color, (3,), where)


def blend_background(light: Tensor, weights: Tensor, colour: Tensor) -> Tensor:
    """What a render shows: its light ``[..., 3]`` (summed over samples) plus the background colour ``[3]`` behind
    what its per-sample ``weights`` ``[..., S, 1]`` leave transparent, ``light + colour (1 - A)`` with
    ``A = clamp(sum_i max(w_i, 0), 0, 1)``. Not clamped, so that the edit objectives keep their gradient."""
    acc = weights.clamp_min(0.0).sum(dim=-2).clamp(0.0, 1.0)
    return light + colour.to(light) * (1.0 - acc)


def _finish(model: DisentangledModel, rgb: Tensor, weights: Tensor, ray_samples: RaySamples) -> Dict[str, Tensor]:
    """Blend the evaluation background behind what is not opaque, and render depth from (clamped) weights."""
    w = weights.clamp_min(0.0)
    acc = w.sum(dim=-2).clamp(0.0, 1.0)
    return {
        "rgb": blend_background(rgb, weights, eval_background_colour(model, rgb.device)).clamp(0.0, 1.0),
        "accumulation": acc,
        "depth": model.renderer_depth(weights=w, ray_samples=ray_samples),
    }


def _foreground_outputs(model: DisentangledModel, fg: Foreground, ray_samples: RaySamples) -> Dict[str, Tensor]:
    shown = render_foreground(fg)
    return {
        "rgb_foreground": shown["rgb"],
        "accumulation_foreground": shown["accumulation"],
        "depth_foreground": model.renderer_depth(weights=shown["weights"], ray_samples=ray_samples),
    }


# ---- removal and recombination --------------------------------------------------------------------------------------


def removal_renderer(model: DisentangledModel) -> Renderer:
    """Object removal: the background volume on its own."""
    check_model(model)

    def render(ray_bundle: RayBundle) -> Dict[str, Tensor]:
        sv = sample_volumes(model, ray_bundle)
        return _finish(model, sv.background.light.sum(dim=-2), sv.background.weights, sv.ray_samples)

    return render


def recombination_renderer(model: DisentangledModel, composite: Composite = "signed") -> Renderer:
    """Eq 6.3 with unedited volumes (background + foreground); equals the full render for ``signed``."""
    return transform_renderer(model, Similarity.from_params(), composite)


def box_intervals(ray_bundle: RayBundle, transform: Similarity, box: Tensor) -> Tuple[Tensor, Tensor]:
    """Where each ray crosses the moved box ``T(box)`` (``box`` ``[2, 3]``, axis-aligned in the object's own
    coordinates, so ``T(box)`` is an oriented box): the distances ``t_in``, ``t_out`` ``[..., 1]`` along the ray,
    clipped to its nears/fars. A ray misses the box when ``t_out <= t_in``.

    The slab test runs on the ray mapped by ``T^-1`` (origin ``T^-1(o)``, direction ``R^T d / s``), which keeps the
    ray's parameter: ``T^-1(o + t d) = T^-1(o) + t R^T d / s``."""
    origins = transform.inverse_apply(ray_bundle.origins)
    directions = (ray_bundle.directions @ transform.rotation.to(origins)) / transform.scale
    tiny = torch.full_like(directions, 1e-12)
    safe = torch.where(directions.abs() < 1e-12, torch.where(directions < 0, -tiny, tiny), directions)
    lo, hi = box[0].to(origins), box[1].to(origins)
    a, b = (lo - origins) / safe, (hi - origins) / safe
    t_in = torch.minimum(a, b).max(dim=-1, keepdim=True).values
    t_out = torch.maximum(a, b).min(dim=-1, keepdim=True).values
    if ray_bundle.nears is not None:
        t_in = torch.maximum(t_in, ray_bundle.nears)
    if ray_bundle.fars is not None:
        t_out = torch.minimum(t_out, ray_bundle.fars)
    return t_in, t_out


def edited_ray_samples(
    model: DisentangledModel, ray_bundle: RayBundle, transform: Similarity, box: Tensor, num_samples: int = 32
) -> RaySamples:
    """Samples of the edited scene: the proposal sampler's samples of the scene as trained, *plus* ``num_samples``
    evenly spaced bins across the part of each ray inside the moved box ``T(box)`` (:func:`box_intervals`), merged
    into one partition of the ray (all bin edges, sorted). The proposal samples stay where they were (the
    background, the surfaces behind the object's old place); the added ones give the moved object, which the
    proposal networks never saw there, as many samples as the box needs. A ray that misses the box gets
    zero-length bins at its far end (zero weight). Rays need nears/fars (pass them through ``model.collider``)."""
    if num_samples < 1:
        raise ManipulationError(f"edit sampling needs at least one added sample, got {num_samples}")
    base, _, _ = model.sample(ray_bundle)
    t_in, t_out = box_intervals(ray_bundle, transform, box)
    far = base.frustums.ends[..., -1, :]
    hit = t_out > t_in
    t_in, t_out = torch.where(hit, t_in, far), torch.where(hit, t_out, far)
    u = torch.linspace(0.0, 1.0, num_samples + 1, device=t_in.device, dtype=t_in.dtype)
    added = t_in + (t_out - t_in) * u
    edges = torch.cat([base.frustums.starts[..., 0], far], dim=-1)
    merged = torch.sort(torch.cat([edges, added], dim=-1), dim=-1).values[..., None]
    return ray_bundle.get_ray_samples(bin_starts=merged[..., :-1, :], bin_ends=merged[..., 1:, :])


def crosses_box(ray_bundle: RayBundle, transform: Similarity, box: Tensor) -> Tensor:
    """``[...]`` bool: the rays that cross the moved box ``T(box)`` (:func:`box_intervals`)."""
    t_in, t_out = box_intervals(ray_bundle, transform, box)
    return (t_out > t_in)[..., 0]


def inside_box(points: Tensor, box: Tensor) -> Tensor:
    """``[..., 1]`` bool: the points ``[..., 3]`` inside the axis-aligned ``box`` ``[2, 3]``."""
    return ((points >= box[0].to(points)) & (points <= box[1].to(points))).all(dim=-1, keepdim=True)


def transform_composite(
    model: DisentangledModel,
    ray_bundle: RayBundle,
    transform: Similarity,
    composite: Optional[Composite] = None,
    bounds: Optional[Tensor] = None,
    edit_sampling: bool = True,
    edit_samples: int = 32,
    confine: bool = False,
) -> Dict:
    """The moved foreground (both volumes at ``T^-1(p)``, then eq 6.2) recombined with the untouched background by
    eq 6.3 on shared samples. ``composite`` None picks :func:`default_composite` (``occlusion`` unless T is the
    identity).

    With ``bounds`` (``[2, 3]``, the object's box before the move) and T not the identity:

    - ``edit_sampling``: the samples are :func:`edited_ray_samples` (the proposal samples plus ``edit_samples``
      across the moved box); otherwise the samples of the unmoved scene.
    - ``confine`` (our variant, not in the thesis; off by default, so the default is the thesis' move of all of
      eq 6.2's foreground): only the foreground inside the box moves. The moved foreground
      is zero at samples whose source ``T^-1(p)`` lies outside the box, and rays that cross neither the box nor the
      moved box render the full volume, unedited. The foreground of eq 6.2 is the difference of two fitted volumes,
      so it is not zero away from the object (floaters, the floor where the two volumes disagree); moving all of it
      moves that too, and on a trained toy scene that costs more whole-image PSNR than anything else (see
      ``docs/methods/disentangle.md``).

    Returns ``rgb`` (no background colour blended), per-sample ``weights``, ``ray_samples`` and the moved
    ``foreground``."""
    composite = default_composite(transform) if composite is None else composite
    edited = bounds is not None and not transform.is_identity()
    if edit_sampling and edited:
        assert bounds is not None
        samples = edited_ray_samples(model, ray_bundle, transform, bounds, edit_samples)
    else:
        samples, _, _ = model.sample(ray_bundle)
    full, background = model.volumes(samples)
    assert background is not None
    moved = transform_ray_samples(samples, transform)
    full_m, bg_m = model.volumes(moved)
    assert bg_m is not None
    fg = foreground_volume(full_m, bg_m)
    if confine and edited:
        assert bounds is not None
        keep = inside_box(moved.frustums.get_positions(), bounds)
        untouched = ~(
            crosses_box(ray_bundle, transform, bounds) | crosses_box(ray_bundle, Similarity.identity(), bounds)
        )
        keep = keep & ~untouched[..., None, None]
        fg = Foreground(torch.where(keep, fg.weights, 0.0), torch.where(keep, fg.light, 0.0))
        ray = untouched[..., None, None]
        background = Volume(
            torch.where(ray, full.weights, background.weights), torch.where(ray, full.colours, background.colours)
        )
    return {
        "rgb": recombine(background, fg.weights, fg.light, composite),
        "weights": recombine_weights(background.weights, fg.weights, composite),
        "ray_samples": samples,
        "foreground": fg,
        "composite": composite,
    }


def transform_renderer(
    model: DisentangledModel,
    transform: Similarity,
    composite: Optional[Composite] = None,
    bounds: Optional[Tensor] = None,
    edit_sampling: bool = True,
    edit_samples: int = 32,
    confine: bool = False,
) -> Renderer:
    """Object transformation (see :func:`transform_composite`; ``composite`` None = ``occlusion`` unless T is the
    identity). Also returns the moved foreground alone (``*_foreground``).

    Edit sampling (with ``bounds``, the object's box) changes only the rays that cross the moved box: every ray is
    rendered on the unmoved scene's samples, and the rays through ``T(bounds)`` are rendered again on the edited
    samples, which replace them. Every other pixel is exactly the render without edit sampling; with ``confine``,
    the pixels whose rays cross neither box are exactly the full render."""
    check_model(model)
    edited = edit_sampling and bounds is not None and not transform.is_identity()

    def one(ray_bundle: RayBundle, sampling: bool) -> Dict[str, Tensor]:
        res = transform_composite(model, ray_bundle, transform, composite, bounds, sampling, edit_samples, confine)
        out = _finish(model, res["rgb"], res["weights"], res["ray_samples"])
        out.update(_foreground_outputs(model, res["foreground"], res["ray_samples"]))
        return out

    def render(ray_bundle: RayBundle) -> Dict[str, Tensor]:
        out = one(ray_bundle, False)
        if edited:
            assert bounds is not None
            hit = crosses_box(ray_bundle, transform, bounds)
            if bool(hit.any()):
                again = one(ray_bundle[hit], True)
                for key, value in again.items():
                    out[key] = out[key].clone()
                    out[key][hit] = value
        return out

    return render


def composition_alternative_renderer(
    model: DisentangledModel,
    transform: Similarity,
    kind: Alternative,
    bounds: Optional[Tensor] = None,
    edit_samples: int = 32,
) -> Renderer:
    """A moved object composited by one of the thesis' alternatives to eq 6.3 (Fig. 6.9 c2-c4,
    :func:`prob3d_plugins.disentangle.volume_mixing.composition_alternative`), on the edited samples when
    ``bounds`` is given (as :func:`transform_renderer`); for the ablation only."""
    check_model(model)

    def render(ray_bundle: RayBundle) -> Dict[str, Tensor]:
        if bounds is not None and not transform.is_identity():
            samples = edited_ray_samples(model, ray_bundle, transform, bounds, edit_samples)
        else:
            samples, _, _ = model.sample(ray_bundle)
        _, background = model.volumes(samples)
        full_m, bg_m = model.volumes(transform_ray_samples(samples, transform))
        assert background is not None and bg_m is not None
        light, weights = composition_alternative(background, full_m, bg_m, kind)
        return _finish(model, light, weights, samples)

    return render


@torch.no_grad()
def foreground_bounds(
    model: DisentangledModel,
    resolution: int = 48,
    opacity: float = 0.5,
    own: float = 0.5,
    quantile: float = 0.01,
    chunk: int = 1 << 16,
) -> Optional[Tensor]:
    """Axis-aligned bounds ``[2, 3]`` of the foreground, from a grid over the scene box: a grid cell is foreground
    where the full volume is opaque there (``1 - exp(-sigma_full * cell) > opacity``) and at least ``own`` of its
    density is the full volume's excess over the background's (``sigma_full - sigma_bg > own * sigma_full``), so
    thin surfaces that both volumes hold (the floor, where their densities differ by large absolute amounts) do not
    count. The bounds are the ``quantile`` / ``1 - quantile`` of those cells per axis (floaters ignored). None when
    the foreground is empty."""
    check_model(model)
    aabb = model.scene_box.aabb.to(model.device)
    axes = [torch.linspace(float(aabb[0, i]), float(aabb[1, i]), resolution, device=model.device) for i in range(3)]
    cell = float((aabb[1] - aabb[0]).max()) / (resolution - 1)
    points = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
    keep = []
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk]
        full = model.field.density_fn(p).reshape(-1)
        bg = model.background_field().density_fn(p).reshape(-1)
        keep.append((1.0 - torch.exp(-full * cell) > opacity) & (full - bg > own * full))
    occupied = points[torch.cat(keep)]
    if len(occupied) == 0:
        return None
    q = torch.tensor([quantile, 1.0 - quantile], device=occupied.device)
    lo_hi = torch.quantile(occupied, q, dim=0)
    return torch.stack([lo_hi[0] - cell, lo_hi[1] + cell])


def warn_if_outside(model: DisentangledModel, transform: Similarity, bounds: Optional[Tensor]) -> bool:
    """Warn (and return True) when the transformed foreground bounds leave the scene box: the fields are empty
    outside it, so that part of the object would vanish."""
    if bounds is None:
        return False
    corners = torch.stack(
        [torch.stack([bounds[i, 0], bounds[j, 1], bounds[k, 2]]) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    )
    moved = transform.apply(corners.cpu())
    aabb = model.scene_box.aabb.cpu()
    outside = ((moved < aabb[0] - 1e-4) | (moved > aabb[1] + 1e-4)).any(dim=-1)
    if bool(outside.any()):
        lo, hi = moved.min(dim=0).values.tolist(), moved.max(dim=0).values.tolist()
        warnings.warn(
            "the transform moves the foreground (bounds "
            f"{[round(v, 3) for v in lo]} .. {[round(v, 3) for v in hi]}) partly outside the scene box "
            f"{[round(v, 3) for v in aabb[0].tolist()]} .. {[round(v, 3) for v in aabb[1].tolist()]}; that part "
            "renders empty",
            stacklevel=2,
        )
        return True
    return False


# ---- optimised edits ------------------------------------------------------------------------------------------------


def random_rays(cameras: Cameras, num_rays: int, generator: torch.Generator, device: torch.device) -> RayBundle:
    """``num_rays`` rays through random pixels of random cameras."""
    n = len(cameras)
    idx = torch.randint(n, (num_rays,), generator=generator)
    h = cameras.height[idx, 0].float()
    w = cameras.width[idx, 0].float()
    u = torch.rand(num_rays, generator=generator)
    v = torch.rand(num_rays, generator=generator)
    coords = torch.stack([v * h, u * w], dim=-1)
    bundle = cameras.generate_rays(camera_indices=idx[:, None], coords=coords)
    return bundle.to(device)


@dataclass
class EditResult:
    """What an optimised edit produced."""

    renderer: Renderer
    """Renders the edited scene."""
    field: torch.nn.Module
    """The optimised field (saved next to the renders)."""
    losses: list
    """The loss at every optimisation step."""


def optimise(
    module: torch.nn.Module,
    loss_fn: Callable[[int], Tensor],
    steps: int,
    lr: float,
    desc: str = "edit",
    progress: bool = False,
) -> list:
    """Adam on ``module``'s parameters for ``steps`` steps of ``loss_fn(step)``; returns the losses."""
    opt = torch.optim.Adam(module.parameters(), lr=lr, eps=1e-15)
    losses = []
    steps_iter = track(range(steps), description=desc, transient=True) if progress else range(steps)
    for step in steps_iter:
        opt.zero_grad(set_to_none=True)
        loss = loss_fn(step)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses


def _frozen(sv: SampledVolumes) -> SampledVolumes:
    """The volumes detached (the trained model stays fixed while an edit field is optimised)."""
    bg = Volume(sv.background.weights.detach(), sv.background.colours.detach())
    fg = Foreground(sv.foreground.weights.detach(), sv.foreground.light.detach())
    full = Volume(sv.full.weights.detach(), sv.full.colours.detach())
    return SampledVolumes(sv.ray_samples, full, bg, fg)


def recoloured_foreground(colours: ColourField, sv: SampledVolumes) -> Foreground:
    """The foreground with its weights as trained and the colours of ``colours`` on its object samples; the hidden
    background keeps its own light (:func:`prob3d_plugins.disentangle.volume_mixing.recoloured_light`)."""
    fv = _frozen(sv).foreground
    fr = sv.ray_samples.frustums
    return Foreground(fv.weights, recoloured_light(fv, colours(fr.get_positions(), fr.directions)))


def camouflage_colours(colours: ColourField, sv: SampledVolumes) -> Tensor:
    """Eq 6.3 with the foreground weights fixed and its colours from ``colours`` (``[..., 3]``, no background colour
    blended): ``sum_i w_bg c_bg + w_fg^+ cbar + (negative samples' own light)``."""
    fg = recoloured_foreground(colours, sv)
    return recombine(_frozen(sv).background, fg.weights, fg.light, "signed")


def shown_composite(colours: ColourField, sv: SampledVolumes, background_colour: Tensor) -> Tensor:
    """The recoloured composite as the renderer shows it: :func:`camouflage_colours` with ``background_colour``
    ``[3]`` blended behind what the composite's weights (eq 6.3's, ``w_bg + w_fg`` = the full volume's) leave
    transparent."""
    fz = _frozen(sv)
    weights = recombine_weights(fz.background.weights, fz.foreground.weights, "signed")
    return blend_background(camouflage_colours(colours, sv), weights, background_colour)


def shown_background(sv: SampledVolumes, background_colour: Tensor) -> Tensor:
    """The background volume's render as removal shows it (``c_hat_bg`` of eqs 6.4 and 6.6-6.8): its light with
    ``background_colour`` blended behind it (detached)."""
    bg = _frozen(sv).background
    return blend_background(bg.light.sum(dim=-2), bg.weights, background_colour)


def camouflage_objective(colours: ColourField, sv: SampledVolumes, background_colour: Tensor) -> Tensor:
    """Eq 6.4 on a batch of sampled rays: the recoloured composite against the background render, *both as the
    renderer shows them*, with ``background_colour`` (the evaluation background, :func:`eval_background_colour`)
    blended behind what each leaves transparent. Without it an object in front of empty space is fitted to the
    background volume's light alone (0 there) and comes out black, while removal shows the background colour."""
    return camouflage_loss(shown_composite(colours, sv, background_colour), shown_background(sv, background_colour))


def recoloured_outputs(colours: ColourField, sv: SampledVolumes) -> Dict[str, Tensor]:
    """The recoloured composite ``rgb`` and the recoloured foreground alone (``rgb_foreground``,
    ``accumulation_foreground``, ``weights_foreground``), before any background colour is blended in."""
    fg = recoloured_foreground(colours, sv)
    shown = render_foreground(fg)
    return {
        "rgb": recombine(_frozen(sv).background, fg.weights, fg.light, "signed"),
        "rgb_foreground": shown["rgb"],
        "accumulation_foreground": shown["accumulation"],
        "weights_foreground": shown["weights"],
    }


def recoloured_renderer(model: DisentangledModel, colours: ColourField) -> Renderer:
    """Renders eq 6.3 with the foreground's weights as trained and its colours from ``colours``; the foreground
    outputs show the new colours."""

    def render(ray_bundle: RayBundle) -> Dict[str, Tensor]:
        sv = sample_volumes(model, ray_bundle)
        res = recoloured_outputs(colours, sv)
        out = _finish(model, res["rgb"], sv.background.weights + sv.foreground.weights, sv.ray_samples)
        out["rgb_foreground"] = res["rgb_foreground"]
        out["accumulation_foreground"] = res["accumulation_foreground"]
        out["depth_foreground"] = model.renderer_depth(weights=res["weights_foreground"], ray_samples=sv.ray_samples)
        return out

    return render


def camouflage(
    model: DisentangledModel,
    cameras: Cameras,
    steps: int = 300,
    num_rays: int = 1024,
    lr: float = 1e-2,
    seed: int = 0,
    progress: bool = True,
    view_dependent: bool = False,
) -> EditResult:
    """Object camouflage (eq 6.4): fix the foreground's weights (so its depth) and optimise its colours so that the
    composite matches the background render (both with the evaluation background colour blended in), on random rays
    of ``cameras``. ``view_dependent``: the colour field also takes the view direction."""
    check_model(model)
    gen = torch.Generator().manual_seed(seed)
    colours = ColourField(model.scene_box.aabb, view_dependent=view_dependent).to(model.device)
    background_colour = eval_background_colour(model)

    def loss_fn(step: int) -> Tensor:
        rays = model.collider(random_rays(cameras, num_rays, gen, model.device))
        with torch.no_grad():
            sv = sample_volumes(model, rays)
        return camouflage_objective(colours, sv, background_colour)

    losses = optimise(colours, loss_fn, steps, lr, "camouflage", progress)

    return EditResult(recoloured_renderer(model, colours), colours, losses)


def residual_light(residual: ResidualField, ray_samples: RaySamples) -> Tensor:
    """The residual volume rendered on the shared samples: ``sum_i w_res c_res >= 0`` (``[..., 3]``)."""
    density, colour = residual(ray_samples.frustums.get_positions())
    return (ray_samples.get_weights(density) * colour).sum(dim=-2)


def non_negative(
    model: DisentangledModel,
    cameras: Cameras,
    steps: int = 300,
    num_rays: int = 1024,
    lr: float = 1e-2,
    seed: int = 0,
    progress: bool = True,
) -> EditResult:
    """Non-negative 3D inpainting (eq 6.5): a residual volume, which can only add light, optimised so that
    full + residual matches the background (the full and the background renders as shown, with the evaluation
    background colour blended in; the residual adds light on top, as see-through AR does)."""
    check_model(model)
    gen = torch.Generator().manual_seed(seed)
    residual = ResidualField(model.scene_box.aabb).to(model.device)
    background_colour = eval_background_colour(model)

    def loss_fn(step: int) -> Tensor:
        rays = model.collider(random_rays(cameras, num_rays, gen, model.device))
        with torch.no_grad():
            sv = sample_volumes(model, rays)
            full = blend_background(sv.full.light.sum(dim=-2), sv.full.weights, background_colour)
        return non_negative_loss(
            full, residual_light(residual, sv.ray_samples), shown_background(sv, background_colour)
        )

    losses = optimise(residual, loss_fn, steps, lr, "non-negative", progress)

    def render(ray_bundle: RayBundle) -> Dict[str, Tensor]:
        sv = sample_volumes(model, ray_bundle)
        res = residual_light(residual, sv.ray_samples)
        out = _finish(model, sv.full.light.sum(dim=-2) + res, sv.full.weights, sv.ray_samples)
        out["rgb_residual"] = res.clamp(0.0, 1.0)
        out["rgb_residual_raw"] = res
        return out

    return EditResult(render, residual, losses)


def render_image(renderer: Renderer, model: DisentangledModel, cameras: Cameras, index: int) -> Dict[str, Tensor]:
    """Render one camera as ``[H, W, C]`` images (rays in chunks of the model's eval chunk size)."""
    bundle = cameras.generate_rays(camera_indices=index, keep_shape=True).to(model.device)
    h, w = bundle.shape
    flat = bundle.flatten()
    chunk = model.config.eval_num_rays_per_chunk
    parts: Dict[str, list] = {}
    for s in range(0, len(flat), chunk):
        out = renderer(model.collider(flat[s : s + chunk]))
        for k, v in out.items():
            parts.setdefault(k, []).append(v)
    return {k: torch.cat(v).reshape(h, w, -1) for k, v in parts.items()}


def semantic(
    model: DisentangledModel,
    cameras: Cameras,
    encoder,
    prompt: str,
    steps: int = 200,
    resolution: int = 64,
    lr: float = 1e-2,
    seed: int = 0,
    progress: bool = True,
    view_dependent: bool = False,
) -> EditResult:
    """Semantic editing (eqs 6.6-6.8): optimise the foreground colours (weights fixed) so that CLIP finds the
    composite, with the background outside the foreground mask, close to ``prompt`` and to the background context.

    Each step renders one random camera at ``resolution`` pixels on its longer side (the thesis renders 252x189 and
    feeds a 128x128 grid to CLIP at 224). The mask m is the foreground's rendered opacity (so it exists for any view).
    ``encoder`` is a :class:`prob3d_plugins.disentangle.clip_model.ClipEncoder`. Both images carry the evaluation
    background colour where they are transparent, as rendered. ``view_dependent``: the colour field also takes the
    view direction."""
    check_model(model)
    if not prompt.strip():
        raise ManipulationError("semantic editing needs a non-empty --prompt")
    gen = torch.Generator().manual_seed(seed)
    colours = ColourField(model.scene_box.aabb, view_dependent=view_dependent).to(model.device)
    background_colour = eval_background_colour(model)
    small = _rescaled(cameras, resolution)
    with torch.no_grad():
        text = encoder.encode_text([prompt]).to(model.device)

    def loss_fn(step: int) -> Tensor:
        index = int(torch.randint(len(small), (1,), generator=gen))
        bundle = small.generate_rays(camera_indices=index, keep_shape=True).to(model.device)
        h, w = bundle.shape
        rays = model.collider(bundle.flatten())
        with torch.no_grad():
            sv = sample_volumes(model, rays)
        return semantic_objective(colours, sv, (h, w), encoder.encode_image, text, background_colour)["total"]

    losses = optimise(colours, loss_fn, steps, lr, "semantic", progress)

    return EditResult(recoloured_renderer(model, colours), colours, losses)


def semantic_objective(
    colours: ColourField,
    sv: SampledVolumes,
    shape: tuple[int, int],
    encode_image: Callable[[Tensor], Tensor],
    text: Tensor,
    background_colour: Tensor,
) -> Dict[str, Tensor]:
    """Eqs 6.6-6.8 on the sampled rays of one image of ``shape`` (H, W): the recoloured composite x_hat, the
    background x_hat_bg (both as rendered, ``background_colour`` ``[3]`` blended behind what each leaves
    transparent) and the mask m = the foreground's opacity (clamped to [0, 1])."""
    h, w = shape
    bg = shown_background(sv, background_colour)
    mask = render_foreground(_frozen(sv).foreground)["accumulation"].clamp(0.0, 1.0)
    comp = shown_composite(colours, sv, background_colour)

    def img(x: Tensor) -> Tensor:
        return x.reshape(h, w, -1).permute(2, 0, 1)[None]

    return semantic_loss(img(comp), img(bg), img(mask), encode_image, text)


def _rescaled(cameras: Cameras, resolution: int) -> Cameras:
    """A copy of the cameras with the longer image side at ``resolution`` pixels (never upscaled)."""
    longest = float(max(int(cameras.width.max()), int(cameras.height.max())))
    cams = copy.deepcopy(cameras)
    if resolution < longest:
        cams.rescale_output_resolution(resolution / longest)
    return cams
