"""Ray-cast renderer: exact depth, normals and masks of posed meshes with trimesh + embree.

The objects of a frame are merged, at their poses, into one world-space mesh with one embree BVH (cached: a static
scene builds it once; a dynamic one once per frame), so each pixel costs one ray cast whatever the object count.

Outputs, per pixel:
- ``rgb``: albedo x (ambient + diffuse Lambert) under one directional light, view-independent; misses get the
  background colour. With ``shadows=True`` every hit point also casts an embree shadow ray towards the light, and
  points whose shadow ray hits any surface get the ambient term only (hard shadows of a directional light);
- ``depth``: **z-depth** (distance along the camera's optical axis, not along the ray) in scene units, 0 for misses.
  This is nerfstudio's convention for depth images (its depth losses multiply by the ray's direction norm to get ray
  distance);
- ``normal``: world-space unit geometric (face) normal, oriented towards the camera, 0 for misses;
- ``alpha``: True where any surface was hit;
- ``object_id``: index of the hit object, -1 for misses.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import trimesh

from prob3d_plugins.scenes.cameras import Camera
from prob3d_plugins.scenes.meshes import SceneObject


@dataclass
class RenderOutput:
    """One rendered view (see the module docstring for the conventions)."""

    rgb: np.ndarray
    """(H, W, 3) float32 in [0, 1]."""
    depth: np.ndarray
    """(H, W) float32 z-depth, 0 where nothing was hit."""
    normal: np.ndarray
    """(H, W, 3) float32 world-space unit normals, 0 where nothing was hit."""
    alpha: np.ndarray
    """(H, W) bool, any surface hit."""
    object_id: np.ndarray
    """(H, W) int16 index into the object list, -1 where nothing was hit."""

    def mask_of(self, objects: Sequence[SceneObject], foreground_only: bool = True) -> np.ndarray:
        """(H, W) bool mask of the pixels that show foreground objects (or any object)."""
        if not foreground_only:
            return self.alpha.copy()
        ids = [i for i, o in enumerate(objects) if o.foreground]
        return np.isin(self.object_id, ids)


@dataclass
class _PosedScene:
    """All objects of a frame merged into one world-space mesh with one embree BVH."""

    meshes: tuple
    """The objects' local meshes (held so that their ids stay unique while cached)."""
    intersector: trimesh.ray.ray_pyembree.RayMeshIntersector
    """Embree intersector of the merged mesh."""
    face_offsets: np.ndarray
    """(K + 1,) first merged face of each object, then the total."""
    mesh: trimesh.Trimesh
    """The merged world-space mesh."""


_SCENES: dict[tuple, _PosedScene] = {}
_MAX_CACHED = 8


def _posed_scene(objects: Sequence[SceneObject]) -> _PosedScene:
    """The merged BVH of the objects at their poses; cached, so a static scene builds it once for all frames."""
    key = tuple((id(o.mesh), o.pose.tobytes()) for o in objects)
    cached = _SCENES.get(key)
    if cached is not None and all(m is o.mesh for m, o in zip(cached.meshes, objects, strict=True)):
        return cached
    vertices, faces, offsets, base = [], [], [0], 0
    for obj in objects:
        vertices.append(obj.mesh.vertices @ obj.pose[:3, :3].T + obj.pose[:3, 3])
        faces.append(obj.mesh.faces + base)
        base += len(obj.mesh.vertices)
        offsets.append(offsets[-1] + len(obj.mesh.faces))
    mesh = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)
    scene = _PosedScene(
        tuple(o.mesh for o in objects), trimesh.ray.ray_pyembree.RayMeshIntersector(mesh), np.array(offsets), mesh
    )
    if len(_SCENES) >= _MAX_CACHED:
        _SCENES.pop(next(iter(_SCENES)))
    _SCENES[key] = scene
    return scene


@dataclass
class Light:
    """A directional light plus ambient term."""

    direction: np.ndarray
    """Unit vector pointing from the surface towards the light."""
    ambient: float = 0.35
    """Ambient fraction; the diffuse term gets the rest."""


DEFAULT_LIGHT = Light(direction=np.array([0.4, 0.3, 0.87]) / np.linalg.norm([0.4, 0.3, 0.87]))


def in_shadow(
    scene: _PosedScene, points: np.ndarray, normals: np.ndarray, light: Light, ray: np.ndarray, n: int, offset: float
) -> np.ndarray:
    """(n,) bool: True for the primary rays ``ray`` whose hit ``points`` see another surface towards the light.
    The shadow ray starts ``offset`` off the surface, on the side of the normal that faces the light (so thin,
    open meshes such as the floor plane do not shadow themselves)."""
    out = np.zeros(n, dtype=bool)
    if len(points) == 0:
        return out
    side = np.sign(normals @ light.direction)
    side[side == 0] = 1.0
    origins = points + offset * side[:, None] * normals
    dirs = np.broadcast_to(light.direction, origins.shape).copy()
    out[ray] = scene.intersector.intersects_any(origins, dirs)
    return out


def render(
    objects: Sequence[SceneObject],
    camera: Camera,
    background: Sequence[float] = (1.0, 1.0, 1.0),
    light: Light = DEFAULT_LIGHT,
    shadows: bool = False,
    shadow_offset: float = 1e-3,
) -> RenderOutput:
    """Ray-cast all objects from one camera (see the module docstring). ``shadows``: cast a shadow ray from every
    hit point (moved ``shadow_offset`` scene units off the surface along its normal) towards the light."""
    origins, dirs = camera.rays()
    n = len(origins)
    scene = _posed_scene(objects)
    tri, ray, loc = scene.intersector.intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
    owner = np.searchsorted(scene.face_offsets, tri, side="right") - 1
    best_t = np.full(n, np.inf)
    best_obj = np.full(n, -1, np.int64)
    best_t[ray] = np.einsum("nc,nc->n", loc - origins[ray], dirs[ray])
    best_obj[ray] = owner

    albedo = np.zeros((n, 3))
    normal = np.zeros((n, 3))
    shade_n = np.zeros((n, 3))
    normal[ray] = scene.mesh.face_normals[tri]
    for k in np.unique(owner):
        sel = owner == k
        obj = objects[k]
        rays_k, local_tri = ray[sel], tri[sel] - scene.face_offsets[k]
        inv = np.linalg.inv(obj.pose)
        local = loc[sel] @ inv[:3, :3].T + inv[:3, 3]
        faces = obj.mesh.faces[local_tri]
        bary = trimesh.triangles.points_to_barycentric(obj.mesh.vertices[faces], local)
        bary = np.clip(np.nan_to_num(bary), 0.0, 1.0)
        bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)
        albedo[rays_k] = obj.material.albedo(faces, bary, local)
        rot = obj.pose[:3, :3] / np.cbrt(np.linalg.det(obj.pose[:3, :3]))
        shade_n[rays_k] = np.einsum("nk,nkc->nc", bary, obj.mesh.vertex_normals[faces]) @ rot.T
    hit = best_obj >= 0
    # Orient normals towards the camera (meshes may be open or have inconsistent winding).
    flip = np.einsum("nc,nc->n", normal, dirs) > 0
    normal[flip] *= -1
    shade_n /= np.maximum(np.linalg.norm(shade_n, axis=1, keepdims=True), 1e-12)
    shade_flip = np.einsum("nc,nc->n", shade_n, normal) < 0
    shade_n[shade_flip] *= -1
    diffuse = np.clip(shade_n @ light.direction, 0.0, 1.0)
    if shadows:
        diffuse *= ~in_shadow(scene, loc, normal[ray], light, ray, n, shadow_offset)
    rgb = albedo * (light.ambient + (1.0 - light.ambient) * diffuse)[:, None]
    rgb[~hit] = np.asarray(background, np.float64)
    depth = np.where(hit, best_t * (dirs @ camera.forward), 0.0)
    shape = (camera.height, camera.width)
    return RenderOutput(
        rgb=np.clip(rgb, 0, 1).reshape(*shape, 3).astype(np.float32),
        depth=depth.reshape(shape).astype(np.float32),
        normal=normal.reshape(*shape, 3).astype(np.float32),
        alpha=hit.reshape(shape),
        object_id=best_obj.reshape(shape).astype(np.int16),
    )
