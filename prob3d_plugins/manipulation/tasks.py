"""The manipulations of thesis section 6.2 on a trained ``disentangled-nerf`` model: removal, transformation,
camouflage (eq 6.4), non-negative inpainting (eq 6.5) and semantic editing (eqs 6.6-6.8).

Every task is a *renderer*: a callable ``ray_bundle -> {"rgb", "depth", "accumulation", ...}`` over rays that have
been through the model's collider. Optimising tasks (camouflage, non-negative, semantic) first fit a small field
(``prob3d_plugins/fields/edit_fields.py``) on rays of the training cameras; the trained volumes stay frozen.
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass
from typing import Callable, Dict, Optional

import torch
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.cameras.rays import RayBundle, RaySamples
from nerfstudio.model_components.renderers import RGBRenderer
from rich.progress import track
from torch import Tensor

from prob3d_plugins.errors import Prob3dError
from prob3d_plugins.fields.edit_fields import ColourField, ResidualField
from prob3d_plugins.geometry.volume_mixing import (
    Composite,
    Foreground,
    Similarity,
    Volume,
    foreground_volume,
    recombine,
    render_foreground,
    transform_ray_samples,
)
from prob3d_plugins.losses.disentangle_losses import camouflage_loss, non_negative_loss, semantic_loss
from prob3d_plugins.models.disentangled import DisentangledModel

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


def sample_volumes(model: DisentangledModel, ray_bundle: RayBundle) -> SampledVolumes:
    """Sample once and evaluate both volumes (the rays must have nears/fars: pass them through ``model.collider``)."""
    ray_samples, _, _ = model.sample(ray_bundle)
    full, background = model.volumes(ray_samples)
    assert background is not None
    return SampledVolumes(ray_samples, full, background, foreground_volume(full, background))


def _finish(model: DisentangledModel, rgb: Tensor, weights: Tensor, ray_samples: RaySamples) -> Dict[str, Tensor]:
    """Blend the evaluation background behind what is not opaque, and render depth from (clamped) weights."""
    w = weights.clamp_min(0.0)
    acc = w.sum(dim=-2).clamp(0.0, 1.0)
    background = RGBRenderer.get_background_color(model.config.eval_background_color, rgb.shape, rgb.device)
    return {
        "rgb": (rgb + background * (1.0 - acc)).clamp(0.0, 1.0),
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


def transform_renderer(model: DisentangledModel, transform: Similarity, composite: Composite = "signed") -> Renderer:
    """Object transformation: the foreground evaluated at ``T^-1(p)`` (both volumes there, then eq 6.2) and
    recombined with the untouched background by eq 6.3 (``composite``: see
    :func:`prob3d_plugins.geometry.volume_mixing.recombine`). Also returns the moved foreground alone
    (``*_foreground``)."""
    check_model(model)

    def render(ray_bundle: RayBundle) -> Dict[str, Tensor]:
        sv = sample_volumes(model, ray_bundle)
        moved = transform_ray_samples(sv.ray_samples, transform)
        full_m, bg_m = model.volumes(moved)
        assert bg_m is not None
        fg = foreground_volume(full_m, bg_m)
        rgb = recombine(sv.background, fg.weights, fg.light, composite)
        if composite == "signed":
            weights = sv.background.weights + fg.weights
        else:
            weights = sv.background.weights + fg.positive_weights
        out = _finish(model, rgb, weights, sv.ray_samples)
        out.update(_foreground_outputs(model, fg, sv.ray_samples))
        return out

    return render


@torch.no_grad()
def foreground_bounds(
    model: DisentangledModel, resolution: int = 48, rel_threshold: float = 0.2, chunk: int = 1 << 16
) -> Optional[Tensor]:
    """Axis-aligned bounds ``[2, 3]`` of the foreground: grid points of the scene box where the full volume's density
    exceeds the background's by ``rel_threshold`` x the largest excess. None when the foreground is empty."""
    check_model(model)
    aabb = model.scene_box.aabb.to(model.device)
    axes = [torch.linspace(float(aabb[0, i]), float(aabb[1, i]), resolution, device=model.device) for i in range(3)]
    points = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
    excess = []
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk]
        excess.append((model.field.density_fn(p) - model.bg_field.density_fn(p)).reshape(-1))  # type: ignore[union-attr]
    ex = torch.cat(excess).clamp_min(0.0)
    if float(ex.max()) <= 0:
        return None
    occupied = points[ex > rel_threshold * ex.max()]
    return torch.stack([occupied.min(dim=0).values, occupied.max(dim=0).values])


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


def _optimise(
    module: torch.nn.Module, loss_fn: Callable[[int], Tensor], steps: int, lr: float, desc: str, progress: bool
) -> list:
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


def camouflage_colours(colours: ColourField, sv: SampledVolumes) -> Tensor:
    """Eq 6.3 with the foreground weights fixed (detached) and its colours from ``colours``."""
    positions = sv.ray_samples.frustums.get_positions()
    light_fg = sv.foreground.weights.detach() * colours(positions)
    return recombine(
        Volume(sv.background.weights.detach(), sv.background.colours.detach()),
        sv.foreground.weights.detach(),
        light_fg,
        "signed",
    )


def recoloured_renderer(model: DisentangledModel, colours: ColourField) -> Renderer:
    """Renders eq 6.3 with the foreground's weights as trained and its colours from ``colours``."""

    def render(ray_bundle: RayBundle) -> Dict[str, Tensor]:
        sv = sample_volumes(model, ray_bundle)
        out = _finish(model, camouflage_colours(colours, sv), sv.background.weights + sv.foreground.weights,
                      sv.ray_samples)
        out.update(_foreground_outputs(model, sv.foreground, sv.ray_samples))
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
) -> EditResult:
    """Object camouflage (eq 6.4): fix the foreground's weights (so its depth) and optimise its colours so that the
    composite matches the background render, on random rays of ``cameras``."""
    check_model(model)
    gen = torch.Generator().manual_seed(seed)
    colours = ColourField(model.scene_box.aabb).to(model.device)

    def loss_fn(step: int) -> Tensor:
        rays = model.collider(random_rays(cameras, num_rays, gen, model.device))
        with torch.no_grad():
            sv = sample_volumes(model, rays)
        return camouflage_loss(camouflage_colours(colours, sv), sv.background.light.sum(dim=-2))

    losses = _optimise(colours, loss_fn, steps, lr, "camouflage", progress)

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
    full + residual matches the background."""
    check_model(model)
    gen = torch.Generator().manual_seed(seed)
    residual = ResidualField(model.scene_box.aabb).to(model.device)

    def loss_fn(step: int) -> Tensor:
        rays = model.collider(random_rays(cameras, num_rays, gen, model.device))
        with torch.no_grad():
            sv = sample_volumes(model, rays)
        return non_negative_loss(
            sv.full.light.sum(dim=-2), residual_light(residual, sv.ray_samples), sv.background.light.sum(dim=-2)
        )

    losses = _optimise(residual, loss_fn, steps, lr, "non-negative", progress)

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
) -> EditResult:
    """Semantic editing (eqs 6.6-6.8): optimise the foreground colours (weights fixed) so that CLIP finds the
    composite, with the background outside the foreground mask, close to ``prompt`` and to the background context.

    Each step renders one random camera at ``resolution`` pixels on its longer side (the thesis renders 252x189 and
    feeds a 128x128 grid to CLIP at 224). The mask m is the foreground's rendered opacity (so it exists for any view).
    ``encoder`` is a :class:`prob3d_plugins.manipulation.clip_model.ClipEncoder`."""
    check_model(model)
    if not prompt.strip():
        raise ManipulationError("semantic editing needs a non-empty --prompt")
    gen = torch.Generator().manual_seed(seed)
    colours = ColourField(model.scene_box.aabb).to(model.device)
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
            bg = sv.background.light.sum(dim=-2)
            mask = render_foreground(sv.foreground)["accumulation"].clamp(0.0, 1.0)
        comp = camouflage_colours(colours, sv)

        def img(x: Tensor) -> Tensor:
            return x.reshape(h, w, -1).permute(2, 0, 1)[None]

        return semantic_loss(img(comp), img(bg), img(mask), encoder.encode_image, text)["total"]

    losses = _optimise(colours, loss_fn, steps, lr, "semantic", progress)

    return EditResult(recoloured_renderer(model, colours), colours, losses)


def _rescaled(cameras: Cameras, resolution: int) -> Cameras:
    """A copy of the cameras with the longer image side at ``resolution`` pixels (never upscaled)."""
    longest = float(max(int(cameras.width.max()), int(cameras.height.max())))
    cams = copy.deepcopy(cameras)
    if resolution < longest:
        cams.rescale_output_resolution(resolution / longest)
    return cams
