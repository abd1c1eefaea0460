"""Floaters measured in 3D against the exact mesh of a toy scene (what Nerfbusters claims to change).

The two-video protocol scores 2D proxies (masked PSNR, depth, coverage). On a ``prob3d-make-scene`` scene the truth
is known everywhere, so we also measure, in the model's own frame (the mesh is mapped there with the parser's
``dataparser_transform`` and ``dataparser_scale``):

- **floater weight** (``floater_weight_seen``): along the evaluation cameras' rays, the share of the rendering weight
  that lies farther than ``band`` from the true surface at points that at least one training camera's frustum holds
  (sec. 5.5's visibility, no occlusion test); ``floater_weight_all`` drops the frustum condition. The weights come
  from our own quadrature of the density field on ``samples_per_ray`` uniform samples between the ray's entry and
  exit of the scene box, so every model is scored the same way whatever its sampler;
- **floater volume** (``floater_opacity_mean``, ``floater_volume``): on a regular grid over the scene box, the points
  of *free space the training cameras see* (farther than ``band`` from the surface, in front of the surface a training
  camera saw: the occlusion-aware frustum test with exact depth maps ray-cast from the mesh), their mean voxel opacity
  ``1 - exp(-sigma * voxel)`` and that opacity integrated over the volume (world units^3);
- **surface kept** (``surface_kept``, ``surface_kept_object``): of the true surface points that a training camera
  sees (the whole scene, and the main object alone), the share where the model is opaque: opacity
  ``1 - exp(-integral of sigma)`` >= 0.5 on the segment of length ``2 band`` along the surface normal.

``band`` is in the dataset's (world) units; distances use a k-d tree over dense surface samples (spacing at most
``band / 4``). Ray casting uses trimesh (embree when installed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch
import trimesh
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.model_components.ray_samplers import UniformSampler
from nerfstudio.utils.math import intersect_aabb
from scipy.spatial import cKDTree
from torch import Tensor

from prob3d_plugins.common.errors import DataError
from prob3d_plugins.common.files import read_json
from prob3d_plugins.protocol.visibility import FrustumCameras, frustum_visibility_counts

DensityFn = Callable[[Tensor], Tensor]
"""(N, 3) model-frame points -> (N, 1) or (N,) densities."""
MAIN_OBJECT = "object"
"""Name of a toy scene's main object (``scenes.kinds.main_object``)."""


@dataclass
class SceneTruth:
    """The exact surface of a toy scene in a model's frame."""

    mesh: trimesh.Trimesh
    """Every object of the scene, concatenated, in the model's frame."""
    object_mesh: trimesh.Trimesh
    """The main object alone, in the model's frame."""
    scale: float
    """Model units per world unit (``dataparser_scale``)."""


def scene_meshes(data: Path) -> list:
    """The placed objects (``SceneObject``) of the first frame of a ``prob3d-make-scene`` dataset, rebuilt from its
    manifest (``prob3d_scene.json``: the generator is deterministic in its options)."""
    from prob3d_plugins.scenes.generate import KINDS
    from prob3d_plugins.scenes.writer import MANIFEST

    path = Path(data) / MANIFEST
    if not path.is_file():
        raise DataError(f"{data}: no {MANIFEST}; 3D floater metrics need a prob3d-make-scene scene (exact mesh)")
    manifest = read_json(path)
    kind = manifest.get("kind")
    if kind not in KINDS or kind in ("two-videos", "collection"):
        raise DataError(f"{path}: 3D floater metrics support static prob3d-make-scene kinds, not {kind!r}")
    options = KINDS[kind](out=Path(data), **manifest["params"])
    return list(options.specs()[0].frames[0].objects)


def scene_truth(data: Path, dataparser_transform: Tensor, dataparser_scale: float) -> SceneTruth:
    """The scene's meshes mapped to the model's frame: ``p_model = scale * (T[:3, :3] p + T[:3, 3])``."""
    transform = np.asarray(dataparser_transform, dtype=np.float64)[:3, :4]
    to_model = np.eye(4)
    to_model[:3, :4] = transform * float(dataparser_scale)
    meshes, objects = [], []
    for obj in scene_meshes(data):
        mesh = obj.mesh.copy()
        mesh.apply_transform(np.asarray(obj.pose, dtype=np.float64))
        mesh.apply_transform(to_model)
        meshes.append(mesh)
        if obj.name == MAIN_OBJECT:
            objects.append(mesh)
    if not objects:
        raise DataError(f"{data}: the scene has no object named {MAIN_OBJECT!r}")
    return SceneTruth(trimesh.util.concatenate(meshes), trimesh.util.concatenate(objects), float(dataparser_scale))


def truth_of_pipeline(pipeline, data: Optional[Path] = None) -> SceneTruth:
    """:func:`scene_truth` for a loaded pipeline (its training split's parser outputs; ``data``: the dataset folder,
    default the datamanager's)."""
    outputs = pipeline.datamanager.train_dataparser_outputs
    folder = Path(data) if data is not None else Path(pipeline.datamanager.config.data)
    return scene_truth(folder, outputs.dataparser_transform, float(outputs.dataparser_scale))


# ----------------------------------------------------------------------------------------------------------------
def _ray_caster(mesh: trimesh.Trimesh):
    return mesh.ray  # embree's RayMeshIntersector when embreex is installed


def first_hits(mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(N,) distance along each unit ``direction`` to the first surface hit (inf: none)."""
    t = np.full(len(origins), np.inf)
    locations, index_ray, _ = _ray_caster(mesh).intersects_location(origins, directions, multiple_hits=False)
    if len(index_ray):
        dist = np.linalg.norm(locations - origins[index_ray], axis=1)
        np.minimum.at(t, index_ray, dist)
    return t


def truth_depth_maps(mesh: trimesh.Trimesh, cameras) -> list[Tensor]:
    """Exact z-depth maps (0 = no surface) of nerfstudio ``cameras`` (model frame), ray-cast from the mesh."""
    maps = []
    for i in range(len(cameras)):
        cam = cameras[i : i + 1]
        bundle = cam.generate_rays(camera_indices=0)
        origins = bundle.origins.reshape(-1, 3).double().numpy()
        dirs = bundle.directions.reshape(-1, 3).double().numpy()
        t = first_hits(mesh, origins, dirs)
        forward = -cam.camera_to_worlds[0, :3, 2].double().numpy()
        z = np.where(np.isfinite(t), t * (dirs @ forward), 0.0)
        maps.append(torch.from_numpy(z.reshape(bundle.shape[:2]).astype(np.float32)))
    return maps


class SurfaceDistance:
    """Distance to a mesh's surface from a k-d tree over dense area-uniform surface samples."""

    def __init__(self, mesh: trimesh.Trimesh, spacing: float, max_samples: int = 3_000_000, seed: int = 0) -> None:
        count = int(min(max_samples, max(10_000, math.ceil(mesh.area / spacing**2))))
        points, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
        self.spacing = math.sqrt(mesh.area / count)
        """Mean spacing of the samples (an upper bound on the distances' error, about)."""
        self.tree = cKDTree(points)

    def __call__(self, points: np.ndarray, upper: float = np.inf) -> np.ndarray:
        dist, _ = self.tree.query(points, k=1, distance_upper_bound=upper, workers=-1)
        return dist


def _density(fn: DensityFn, points: Tensor, chunk: int) -> Tensor:
    out = []
    with torch.no_grad():
        for start in range(0, points.shape[0], chunk):
            out.append(fn(points[start : start + chunk]).reshape(-1).float().cpu())
    return torch.cat(out) if out else torch.zeros(0)


def floater_weights(
    density_fn: DensityFn,
    truth: SceneTruth,
    eval_cameras,
    train_frustums: FrustumCameras,
    aabb: Tensor,
    band: float,
    distance: SurfaceDistance,
    samples_per_ray: int = 192,
    pixel_stride: int = 2,
    chunk: int = 1 << 16,
) -> dict[str, float]:
    """``floater_weight_seen`` / ``floater_weight_all`` (see the module docstring) over the evaluation rays."""
    band_m = band * truth.scale
    off_seen = off_all = total = 0.0
    sampler = UniformSampler(num_samples=samples_per_ray, train_stratified=False)
    for i in range(len(eval_cameras)):
        bundle = eval_cameras[i : i + 1].generate_rays(camera_indices=0)
        origins = bundle.origins[::pixel_stride, ::pixel_stride].reshape(-1, 3).float()
        dirs = bundle.directions[::pixel_stride, ::pixel_stride].reshape(-1, 3).float()
        near, far = intersect_aabb(origins, dirs, aabb.float().reshape(6))  # misses: near == far
        hit = far > near
        origins, dirs, near, far = origins[hit], dirs[hit], near[hit], far[hit]
        rays = RayBundle(origins, dirs, torch.ones_like(near[:, None]), nears=near[:, None], fars=far[:, None])
        samples = sampler(rays)  # bins of equal length between near and far, evaluated at their midpoints
        points = samples.frustums.get_positions()
        flat = points.reshape(-1, 3)
        sigma = _density(density_fn, flat, chunk).reshape(*points.shape[:-1], 1).clamp_min(0.0)
        weights = samples.get_weights(sigma).reshape(-1)
        keep = weights > 1e-6  # distances only where weight is
        idx = torch.nonzero(keep).reshape(-1)
        d = distance(flat[idx].double().numpy(), upper=2 * band_m)
        off = torch.from_numpy(d > band_m)
        seen = frustum_visibility_counts(flat[idx], train_frustums) >= 1
        w = weights[idx]
        off_all += float((w * off).sum())
        off_seen += float((w * (off & seen)).sum())
        total += float(weights.sum())
    return {
        "floater_weight_seen": off_seen / max(total, 1e-12),
        "floater_weight_all": off_all / max(total, 1e-12),
        "eval_weight_total": total,
    }


def floater_volume(
    density_fn: DensityFn,
    truth: SceneTruth,
    train_seen: FrustumCameras,
    aabb: Tensor,
    band: float,
    distance: SurfaceDistance,
    grid: int = 96,
    chunk: int = 1 << 16,
    occlusion_tolerance: float = 0.02,
) -> dict[str, float]:
    """``floater_opacity_mean`` and ``floater_volume`` over the seen free space (see the module docstring).
    ``train_seen`` must carry the training cameras' exact depth maps (the occlusion test)."""
    lo, hi = aabb[0].double(), aabb[1].double()
    axes = [lo[k] + (torch.arange(grid, dtype=torch.float64) + 0.5) * (hi[k] - lo[k]) / grid for k in range(3)]
    points = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
    voxel = (hi - lo) / grid
    band_m = band * truth.scale
    d = distance(points.numpy(), upper=2 * band_m)
    far_from_surface = torch.from_numpy(d > band_m)
    seen = (
        frustum_visibility_counts(points.float(), train_seen, occlusion=True, occlusion_tolerance=occlusion_tolerance)
        >= 1
    )
    free = far_from_surface & seen
    idx = torch.nonzero(free).reshape(-1)
    sigma = _density(density_fn, points[idx].float(), chunk).clamp_min(0.0)
    step = float(voxel.mean())
    opacity = 1.0 - torch.exp(-sigma * step)
    voxel_world = float(voxel.prod()) / truth.scale**3
    return {
        "floater_opacity_mean": float(opacity.mean()) if len(idx) else 0.0,
        "floater_volume": float(opacity.sum()) * voxel_world,
        "seen_free_volume": float(len(idx)) * voxel_world,
    }


def surface_kept(
    density_fn: DensityFn,
    mesh: trimesh.Trimesh,
    train_seen: FrustumCameras,
    band: float,
    scale: float,
    num_points: int = 20_000,
    steps: int = 16,
    seed: int = 0,
    occlusion_tolerance: float = 0.02,
) -> float:
    """Share of the training-seen surface points of ``mesh`` where the model is opaque (see the module docstring)."""
    points, faces = trimesh.sample.sample_surface(mesh, num_points, seed=seed)
    normals = mesh.face_normals[faces]
    p = torch.from_numpy(points).float()
    seen = frustum_visibility_counts(p, train_seen, occlusion=True, occlusion_tolerance=occlusion_tolerance) >= 1
    if not bool(seen.any()):
        return float("nan")
    p, n = p[seen], torch.from_numpy(normals).float()[seen]
    band_m = band * scale
    offsets = (torch.arange(steps, dtype=torch.float32) + 0.5) / steps * 2 * band_m - band_m
    segment = p[:, None] + n[:, None] * offsets[None, :, None]
    sigma = _density(density_fn, segment.reshape(-1, 3), 1 << 16).reshape(segment.shape[:2]).clamp_min(0.0)
    opacity = 1.0 - torch.exp(-sigma.sum(dim=1) * (2 * band_m / steps))
    return float((opacity >= 0.5).float().mean())


def floater_metrics(
    density_fn: DensityFn,
    truth: SceneTruth,
    train_cameras,
    eval_cameras,
    aabb: Tensor,
    band: float = 0.1,
    grid: int = 96,
    samples_per_ray: int = 192,
    pixel_stride: int = 2,
    surface_points: int = 20_000,
) -> dict[str, float]:
    """Every 3D metric of the module docstring for a density field (model frame), given the training cameras
    (nerfstudio ``Cameras``, the training video's), the evaluation cameras and the scene box."""
    distance = SurfaceDistance(truth.mesh, spacing=band * truth.scale / 4)
    frustums = FrustumCameras.from_cameras(train_cameras)
    seen_cams = FrustumCameras.from_cameras(train_cameras, truth_depth_maps(truth.mesh, train_cameras))
    out = {"floater_band": band, "floater_grid": grid, "floater_samples_per_ray": samples_per_ray}
    out.update(
        floater_weights(density_fn, truth, eval_cameras, frustums, aabb, band, distance, samples_per_ray, pixel_stride)
    )
    out.update(floater_volume(density_fn, truth, seen_cams, aabb, band, distance, grid))
    out["surface_kept"] = surface_kept(density_fn, truth.mesh, seen_cams, band, truth.scale, surface_points)
    out["surface_kept_object"] = surface_kept(
        density_fn, truth.object_mesh, seen_cams, band, truth.scale, surface_points
    )
    return out


def scene_density_fn(model) -> DensityFn:
    """The density a model renders with, at model-frame points: its own ``scene_density`` where it defines one (a
    model that changes its field's density while it renders, such as ``prob3d-uncertainty-clean``'s masked runs),
    else its field's ``density_fn``."""
    own = getattr(model, "scene_density", None)
    return own if callable(own) else model.field.density_fn


def floater_metrics_of_pipeline(pipeline, band: float = 0.1, **kwargs) -> dict[str, float]:
    """:func:`floater_metrics` of a loaded two-video pipeline: the density it renders with
    (:func:`scene_density_fn`), its training-video cameras, its evaluation split's cameras and its scene box."""
    model = pipeline.model
    train = pipeline.datamanager.train_dataset
    cameras = train.cameras
    mask = (train.metadata or {}).get("training_video_mask")
    if mask is not None:
        cameras = cameras[torch.tensor(mask, dtype=torch.bool)]
    device = model.device
    fn = scene_density_fn(model)

    def density_fn(points: Tensor) -> Tensor:
        return fn(points.to(device)).detach()

    truth = truth_of_pipeline(pipeline)
    return floater_metrics(
        density_fn,
        truth,
        cameras,
        pipeline.datamanager.eval_dataset.cameras,
        model.scene_box.aabb.detach().cpu(),
        band,
        **kwargs,
    )
