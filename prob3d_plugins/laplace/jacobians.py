"""Per-ray Jacobians of a nerfstudio model's rendered colour and depth with respect to the perturbation grid.

:class:`SamplePerturbation` is a context in which the model's radiance field(s) (``model.field`` and, for the
disentangled model, every object's background volume: ``bg_field`` and, with several objects, ``more_bg_fields``)
see perturbed sample positions: it wraps the instances' ``forward`` (no
model file is edited) and sets ``ray_samples.frustums.offsets`` for the duration of the call. Without an offset
function every call gets zero offsets as fresh autograd leaves (Bayes' Rays' device): one backward pass of an
output summed over the rays then gives every ray's gradient with respect to its own samples' offsets, because a
ray's output depends only on its own samples. :func:`ray_jacobians` scatters those onto the grid vertices with the
trilinear weights, summing within each ray before anything is squared, so the result is the exact Jacobian of each
ray's output with respect to the grid offsets at ``theta = 0``.

Depth: the Jacobian is taken of the expected ray distance ``sum_i w_i t_i / sum_i w_i`` computed from the field's
densities (nerfacto renders the median depth, whose gradient is zero almost everywhere).

Models that call ``model.field`` more than once per render (mip-NeRF's coarse and fine passes through one field)
get zero leaves on every call, all scattered onto the grid; the *last* call is the one whose samples render the
output (``rgb``, or mip-NeRF's ``rgb_fine``). Fields with an integrated positional encoding (mip-NeRF) read the
samples as Gaussians (``Frustums.get_gaussian_blob``, which nerfstudio refuses to offset): within the context the
Gaussians' means are moved by the offsets, their covariances kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import torch
from nerfstudio.cameras.rays import RayBundle, RaySamples
from nerfstudio.field_components.field_heads import FieldHeadNames
from torch import Tensor, nn

from prob3d_plugins.common.errors import DataError
from prob3d_plugins.laplace.perturbation_grid import GridGeometry

OUTPUT_NAMES = ("r", "g", "b", "depth")
"""The outputs whose Jacobians :func:`ray_jacobians` returns, in column order."""


def perturbed_fields(model: nn.Module) -> list[nn.Module]:
    """The radiance fields of a model that the perturbation applies to (the first renders the model's ``rgb``): the
    field, then the disentangled model's background volumes, object 1 first (all K of a several-object run)."""
    fields = [model.field]
    backgrounds = getattr(model, "background_fields", None)
    if callable(backgrounds):
        fields.extend(backgrounds())
    elif getattr(model, "bg_field", None) is not None:
        fields.append(model.bg_field)
    return fields


@dataclass
class FieldCall:
    """One call of a perturbed field: its samples, sample positions, offsets and outputs."""

    ray_samples: RaySamples
    positions: Tensor
    offsets: Tensor
    outputs: dict


class SamplePerturbation:
    """Within this context the model's fields see ``positions + offsets_fn(positions)`` (zero leaves if None)."""

    def __init__(self, model: nn.Module, offsets_fn: Optional[Callable[[Tensor], Tensor]] = None) -> None:
        self.fields = perturbed_fields(model)
        self.offsets_fn = offsets_fn
        self.calls: list[list[FieldCall]] = [[] for _ in self.fields]
        self._saved: list[tuple[nn.Module, bool, object]] = []

    def _wrap(self, k: int, field: nn.Module) -> Callable:
        original = field.forward

        def forward(ray_samples: RaySamples, *args, **kwargs):
            frustums = ray_samples.frustums
            previous = frustums.offsets
            positions = frustums.get_positions().detach()
            if self.offsets_fn is None:
                offsets = torch.zeros_like(positions, requires_grad=True)
            else:
                offsets = self.offsets_fn(positions)
            frustums.offsets = offsets if previous is None else previous + offsets
            had_blob = "get_gaussian_blob" in frustums.__dict__
            frustums.get_gaussian_blob = lambda: _offset_gaussian_blob(frustums)
            try:
                out = original(ray_samples, *args, **kwargs)
            finally:
                frustums.offsets = previous
                if not had_blob:
                    del frustums.get_gaussian_blob
            self.calls[k].append(FieldCall(ray_samples, positions, offsets, out))
            return out

        return forward

    def __enter__(self) -> SamplePerturbation:
        for k, field in enumerate(self.fields):
            self._saved.append((field, "forward" in field.__dict__, field.__dict__.get("forward")))
            field.forward = self._wrap(k, field)
        return self

    def __exit__(self, *exc) -> None:
        for field, had, value in self._saved:
            if had:
                field.forward = value
            else:
                del field.forward
        self._saved.clear()


def _offset_gaussian_blob(frustums):
    """The conical frustums' Gaussians (nerfstudio's ``get_gaussian_blob``) with their means moved by ``offsets``."""
    offsets = frustums.offsets
    frustums.offsets = None
    try:
        blob = type(frustums).get_gaussian_blob(frustums)
    finally:
        frustums.offsets = offsets
    if offsets is not None:
        blob.mean = blob.mean + offsets
    return blob


def rendered(outputs: dict, name: str) -> Tensor:
    """The model's ``name`` output (``rgb`` / ``depth``), or mip-NeRF's fine one (``rgb_fine`` / ``depth_fine``)."""
    return outputs[name] if name in outputs else outputs[f"{name}_fine"]


def expected_depth(call: FieldCall) -> tuple[Tensor, Tensor, Tensor]:
    """Expected ray distance ``[R]``, its weight variance ``[R]`` and the accumulation ``[R]`` of one field call."""
    weights = call.ray_samples.get_weights(call.outputs[FieldHeadNames.DENSITY])[..., 0]
    t = ((call.ray_samples.frustums.starts + call.ray_samples.frustums.ends) / 2)[..., 0]
    acc = weights.sum(dim=-1)
    depth = (weights * t).sum(dim=-1) / (acc + 1e-10)
    var = (weights * (t - depth.detach()[..., None]) ** 2).sum(dim=-1) / (acc + 1e-10)
    return depth, var, acc


@dataclass
class RayJacobians:
    """Sparse Jacobians of a batch of rays: ``values[m, q] = d output_q(ray_index[m]) / d theta[param_index[m]]``."""

    ray_index: Tensor
    """[M] ray of each entry."""
    param_index: Tensor
    """[M] flat parameter (``vertex * 3 + axis``) of each entry."""
    values: Tensor
    """[M, Q] derivative of r, g, b and (unless ``with_depth=False``) the expected depth."""
    rgb: Tensor
    """[R, 3] rendered colour (the model's ``rgb`` output)."""
    depth: Tensor
    """[R] the model's ``depth`` output (its own renderer: median for nerfacto)."""
    expected_depth: Tensor
    """[R] expected ray distance whose Jacobian is taken."""
    weight_variance: Tensor
    """[R] variance of the sample distances under the rendering weights (a baseline uncertainty)."""
    accumulation: Tensor
    """[R] accumulated weight."""
    sample_positions: Tensor
    """[R, S, 3] the field's sample positions."""
    sample_weights: Tensor
    """[R, S] their rendering weights."""
    sample_distances: Tensor
    """[R, S] distance along the ray of each sample's midpoint (``t_i``)."""
    sample_widths: Tensor
    """[R, S] length of each sample's interval (``delta_i``)."""
    directions: Tensor
    """[R, 3] unit ray directions."""


def volume_output(volume: int, name: str) -> str:
    """The output a volume renders: the model's ``name`` for volume 0 (the field), the disentangled model's
    ``{name}_background`` (object 1) or ``{name}_background_k`` for background volume ``k``."""
    return name if volume == 0 else f"{name}_background" + ("" if volume == 1 else f"_{volume}")


def ray_jacobians(
    model: nn.Module, ray_bundle: RayBundle, geometry: GridGeometry, with_depth: bool = True, volume: int = 0
) -> RayJacobians:
    """Render ``ray_bundle`` with zero perturbation leaves and return each ray's sparse Jacobian (module docstring).

    ``with_depth=False`` skips the expected depth's backward pass (3 instead of 4; the curvature and the prior
    precision need the colour only). ``volume``: which of :func:`perturbed_fields` is perturbed and rendered (0: the
    field and the model's ``rgb``; ``k >= 1``: the disentangled model's background volume ``k`` and its
    ``rgb_background`` render, each volume with offsets of its own)."""
    with torch.enable_grad(), SamplePerturbation(model) as pert:
        outputs = model(ray_bundle)
    if not 0 <= volume < len(pert.calls):
        raise DataError(f"volume {volume} of a model with {len(pert.calls)} perturbed field(s)")
    calls = pert.calls[volume]
    if not calls:
        raise RuntimeError("expected one call of the model's field per render or more, got none")
    last = calls[-1]  # the call whose samples render the output (module docstring)
    depth, wvar, acc = expected_depth(last)
    weights = last.ray_samples.get_weights(last.outputs[FieldHeadNames.DENSITY])[..., 0]
    frustums = last.ray_samples.frustums
    rgb = (rendered(outputs, "rgb") if volume == 0 else outputs[volume_output(volume, "rgb")])[..., :3]
    num_rays = rgb.shape[0]
    targets = [rgb[:, 0], rgb[:, 1], rgb[:, 2]] + ([depth] if with_depth else [])
    all_calls = list(calls)
    leaves = [c.offsets for c in all_calls]
    per_output = [
        torch.autograd.grad(q.sum(), leaves, retain_graph=i < len(targets) - 1, allow_unused=True)
        for i, q in enumerate(targets)
    ]
    keys, vals = [], []
    num_vertices = geometry.num_vertices
    for li, leaf in enumerate(leaves):
        grads = [g[li] if g[li] is not None else torch.zeros_like(leaf) for g in per_output]
        g = torch.stack(grads, dim=-2).reshape(-1, len(targets), 3)  # [N, Q, 3]
        samples_per_ray = g.shape[0] // num_rays
        idx, w = geometry.corners(all_calls[li].positions)
        rays = torch.arange(num_rays, device=idx.device).repeat_interleave(samples_per_ray)
        keys.append((rays[:, None] * num_vertices + idx).reshape(-1))
        vals.append((w[:, :, None, None] * g[:, None]).reshape(-1, len(targets), 3))
    key = torch.cat(keys)
    val = torch.cat(vals).double()
    uniq, inverse = torch.unique(key, return_inverse=True)
    summed = torch.zeros(len(uniq), len(targets), 3, dtype=val.dtype, device=val.device)
    summed.index_add_(0, inverse, val)
    ray_index = (uniq // num_vertices).repeat_interleave(3)
    param_index = ((uniq % num_vertices)[:, None] * 3 + torch.arange(3, device=uniq.device)).reshape(-1)
    values = summed.permute(0, 2, 1).reshape(-1, len(targets))
    keep = values.abs().sum(dim=-1) > 0
    return RayJacobians(
        ray_index=ray_index[keep],
        param_index=param_index[keep],
        values=values[keep],
        rgb=rgb.detach(),
        depth=(rendered(outputs, "depth") if volume == 0 else outputs[volume_output(volume, "depth")])
        .detach()
        .reshape(-1),
        expected_depth=depth.detach(),
        weight_variance=wvar.detach(),
        accumulation=acc.detach(),
        sample_positions=last.positions,
        sample_weights=weights.detach(),
        sample_distances=((frustums.starts + frustums.ends) / 2)[..., 0].detach(),
        sample_widths=(frustums.ends - frustums.starts)[..., 0].detach(),
        directions=ray_bundle.directions.detach(),
    )
