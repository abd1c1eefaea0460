"""Ray-cast renderer: exact depth, normals and masks of posed meshes with trimesh + embree.

Each object is intersected in its own local frame (rays mapped through the inverse pose), so a moving object never
rebuilds its BVH. The nearest hit over all objects wins.

Outputs, per pixel:
- ``rgb``: albedo x (ambient + diffuse Lambert) under one directional light, view-independent; misses get the
  background colour;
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


_INTERSECTORS: dict[int, trimesh.ray.ray_pyembree.RayMeshIntersector] = {}


def _intersector(mesh: trimesh.Trimesh):
    """Cached embree intersector of a mesh (keyed by the mesh object, which scene objects share across poses)."""
    key = id(mesh)
    if key not in _INTERSECTORS:
        _INTERSECTORS[key] = trimesh.ray.ray_pyembree.RayMeshIntersector(mesh)
    return _INTERSECTORS[key]


@dataclass
class Light:
    """A directional light plus ambient term."""

    direction: np.ndarray
    """Unit vector pointing from the surface towards the light."""
    ambient: float = 0.35
    """Ambient fraction; the diffuse term gets the rest."""


DEFAULT_LIGHT = Light(direction=np.array([0.4, 0.3, 0.87]) / np.linalg.norm([0.4, 0.3, 0.87]))


def render(
    objects: Sequence[SceneObject],
    camera: Camera,
    background: Sequence[float] = (1.0, 1.0, 1.0),
    light: Light = DEFAULT_LIGHT,
) -> RenderOutput:
    """Ray-cast all objects from one camera (see the module docstring)."""
    origins, dirs = camera.rays()
    n = len(origins)
    best_t = np.full(n, np.inf)
    best_obj = np.full(n, -1, np.int64)
    hits: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    for k, obj in enumerate(objects):
        inv = np.linalg.inv(obj.pose)
        o_l = origins @ inv[:3, :3].T + inv[:3, 3]
        d_l = dirs @ inv[:3, :3].T
        tri, ray, loc = _intersector(obj.mesh).intersects_id(o_l, d_l, multiple_hits=False, return_locations=True)
        world = loc @ obj.pose[:3, :3].T + obj.pose[:3, 3]
        t = np.einsum("nc,nc->n", world - origins[ray], dirs[ray])
        closer = t < best_t[ray]
        best_t[ray[closer]] = t[closer]
        best_obj[ray[closer]] = k
        hits.append((ray, tri, loc, t))

    albedo = np.zeros((n, 3))
    normal = np.zeros((n, 3))
    shade_n = np.zeros((n, 3))
    for k, (ray, tri, loc, t) in enumerate(hits):
        keep = best_obj[ray] == k
        keep &= t == best_t[ray]
        ray, tri, loc = ray[keep], tri[keep], loc[keep]
        if len(ray) == 0:
            continue
        obj = objects[k]
        faces = obj.mesh.faces[tri]
        bary = trimesh.triangles.points_to_barycentric(obj.mesh.vertices[faces], loc)
        bary = np.clip(np.nan_to_num(bary), 0.0, 1.0)
        bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)
        albedo[ray] = obj.material.albedo(faces, bary, loc)
        rot = obj.pose[:3, :3] / np.cbrt(np.linalg.det(obj.pose[:3, :3]))
        n_face = obj.mesh.face_normals[tri] @ rot.T
        n_vert = np.einsum("nk,nkc->nc", bary, obj.mesh.vertex_normals[faces]) @ rot.T
        normal[ray] = n_face
        shade_n[ray] = n_vert
    hit = best_obj >= 0
    # Orient normals towards the camera (meshes may be open or have inconsistent winding).
    flip = np.einsum("nc,nc->n", normal, dirs) > 0
    normal[flip] *= -1
    shade_n /= np.maximum(np.linalg.norm(shade_n, axis=1, keepdims=True), 1e-12)
    shade_flip = np.einsum("nc,nc->n", shade_n, normal) < 0
    shade_n[shade_flip] *= -1
    diffuse = np.clip(shade_n @ light.direction, 0.0, 1.0)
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
