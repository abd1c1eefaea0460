"""Scene objects: real meshes shipped offline in the pymeshlab wheel, trimesh primitives, and their materials.

A :class:`SceneObject` is a triangle mesh in its own local frame, a material that gives an albedo at any surface
point, and a pose (a 4x4 similarity transform: rotation, uniform scale, translation) that places it in the world.
World space is z-up, in arbitrary "scene units" (the demo scenes are about 4 units across).
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import trimesh

from prob3d_plugins.scenes.errors import SceneError

UpAxis = Literal["x", "y", "z"]

#: Short names of the real meshes shipped in ``pymeshlab/tests/sample_meshes`` and their up axis.
SAMPLE_MESHES: dict[str, tuple[str, UpAxis]] = {
    "bunny": ("bunny10k_textured.obj", "y"),
    "bunny-hires": ("bunny.obj", "y"),
    "airplane": ("colored_airplane.ply", "y"),
    "airplane-plain": ("airplane.obj", "y"),
    "cow": ("cow.obj", "y"),
    "bone": ("bone.ply", "z"),
    "cube": ("cube.obj", "z"),
}


def sample_mesh_dir() -> Path:
    """Folder of the real meshes that ship inside the pymeshlab wheel, found without importing pymeshlab."""
    spec = importlib.util.find_spec("pymeshlab")
    if spec is None or not spec.submodule_search_locations:
        raise SceneError("pymeshlab is not installed, so its sample meshes are unavailable; pass a mesh path instead")
    return Path(list(spec.submodule_search_locations)[0]) / "tests" / "sample_meshes"


@dataclass
class Material:
    """Albedo of a surface point. Exactly one source is used, in the order texture, vertex colours, pattern."""

    kind: Literal["texture", "vertex", "solid", "checker", "procedural"] = "solid"
    """How the albedo is computed."""
    color: np.ndarray = field(default_factory=lambda: np.array([0.7, 0.7, 0.7]))
    """Base RGB colour in [0, 1] (solid, procedural and the first checker colour)."""
    color2: np.ndarray = field(default_factory=lambda: np.array([0.3, 0.3, 0.3]))
    """Second checker colour."""
    scale: float = 0.25
    """Checker square size or procedural pattern period, in local units."""
    texture: Optional[np.ndarray] = None
    """(H, W, 3) float texture image, for ``kind == "texture"``."""
    uv: Optional[np.ndarray] = None
    """(V, 2) per-vertex texture coordinates, for ``kind == "texture"``."""
    vertex_colors: Optional[np.ndarray] = None
    """(V, 3) per-vertex colours in [0, 1], for ``kind == "vertex"``."""
    tint: np.ndarray = field(default_factory=lambda: np.ones(3))
    """Multiplicative RGB tint applied on top of any source (instance colour variations)."""

    def albedo(self, faces: np.ndarray, bary: np.ndarray, local_points: np.ndarray) -> np.ndarray:
        """Albedo (N, 3) at hit points given their (N, 3) vertex ids, barycentrics and local positions."""
        if self.kind == "texture":
            assert self.texture is not None and self.uv is not None
            uv = np.einsum("nk,nkc->nc", bary, self.uv[faces])
            out = _bilinear(self.texture, uv)
        elif self.kind == "vertex":
            assert self.vertex_colors is not None
            out = np.einsum("nk,nkc->nc", bary, self.vertex_colors[faces])
        elif self.kind == "checker":
            cells = np.floor(local_points[:, :2] / self.scale).astype(np.int64).sum(axis=1) % 2
            out = np.where(cells[:, None] == 0, self.color[None], self.color2[None])
        elif self.kind == "procedural":
            w = 2 * np.pi / self.scale
            p = local_points
            pattern = np.sin(w * p[:, 0]) * np.sin(w * p[:, 1] + 1.0) * np.sin(w * p[:, 2] + 2.0)
            out = (
                self.color[None] * (0.7 + 0.3 * pattern[:, None]) + 0.15 * (self.color2[None] - 0.3) * pattern[:, None]
            )
        else:
            out = np.broadcast_to(self.color[None], (len(faces), 3))
        return np.clip(out * self.tint[None], 0.0, 1.0)


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture look-up with OBJ conventions (v = 0 at the bottom row), wrapping at the borders."""
    h, w = image.shape[:2]
    x = (uv[:, 0] % 1.0) * w - 0.5
    y = (1.0 - uv[:, 1] % 1.0) * h - 0.5
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x0w, x1w = x0 % w, (x0 + 1) % w
    y0w, y1w = y0 % h, (y0 + 1) % h
    top = image[y0w, x0w] * (1 - fx) + image[y0w, x1w] * fx
    bottom = image[y1w, x0w] * (1 - fx) + image[y1w, x1w] * fx
    return top * (1 - fy) + bottom * fy


@dataclass
class SceneObject:
    """A triangle mesh with a material and a world pose."""

    name: str
    """Object name, used in masks and manifests."""
    mesh: trimesh.Trimesh
    """The mesh in its local frame."""
    material: Material
    """Its albedo source."""
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    """4x4 local-to-world similarity transform (rotation, uniform scale, translation)."""
    foreground: bool = False
    """Whether this object counts as foreground in the foreground masks."""

    def placed(self, pose: np.ndarray, foreground: Optional[bool] = None) -> SceneObject:
        """The same object (sharing its mesh and ray-casting structure) with another pose (and, when given, another
        ``foreground`` flag)."""
        return SceneObject(
            self.name, self.mesh, self.material, pose, self.foreground if foreground is None else foreground
        )


def _up_rotation(up: UpAxis) -> np.ndarray:
    """Rotation taking the given up axis to +z."""
    if up == "y":
        return trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
    if up == "x":
        return trimesh.transformations.rotation_matrix(-np.pi / 2, [0, 1, 0])
    return np.eye(4)


def normalise_mesh(mesh: trimesh.Trimesh, up: UpAxis, height: float = 1.0) -> trimesh.Trimesh:
    """Rotate ``up`` to +z, centre in x/y, put the base at z=0 and scale so the largest extent is ``height``."""
    mesh = mesh.copy()
    mesh.apply_transform(_up_rotation(up))
    lo, hi = mesh.bounds
    mesh.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    mesh.apply_scale(height / float(np.max(hi - lo)))
    return mesh


def load_mesh_object(
    mesh: str,
    name: str = "object",
    up: Optional[UpAxis] = None,
    height: float = 1.0,
    color: tuple[float, float, float] = (0.75, 0.55, 0.35),
) -> SceneObject:
    """Load a mesh by short name (see :data:`SAMPLE_MESHES`) or by path, normalised to stand on z=0.

    Textured meshes keep their texture, vertex-coloured meshes their colours; plain meshes get a procedural
    pattern of ``color`` so that they have texture for multi-view reconstruction.
    """
    if mesh in SAMPLE_MESHES:
        filename, default_up = SAMPLE_MESHES[mesh]
        path = sample_mesh_dir() / filename
    else:
        path, default_up = Path(mesh), "y"
        if path.suffix == "" and not path.exists():
            raise SceneError(f"unknown mesh name {mesh!r}; known names: {', '.join(sorted(SAMPLE_MESHES))}, or a path")
    if not path.is_file():
        raise SceneError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(path, process=False, force="mesh")
    except Exception as err:  # trimesh raises many types for unreadable files
        raise SceneError(f"cannot read mesh {path}: {type(err).__name__}: {err}") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise SceneError(f"cannot read mesh {path}: it holds no triangles")
    tri = normalise_mesh(loaded, up or default_up, height)
    visual = loaded.visual
    base = np.asarray(color, dtype=np.float64)
    if visual.kind == "texture" and getattr(visual, "uv", None) is not None and _texture_image(visual) is not None:
        material = Material(kind="texture", texture=_texture_image(visual), uv=np.asarray(visual.uv, np.float64))
    elif visual.kind == "vertex":
        colors = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
        material = Material(kind="vertex", vertex_colors=colors)
    else:
        material = Material(kind="procedural", color=base, color2=base[::-1].copy(), scale=0.35 * height)
    tri = trimesh.Trimesh(tri.vertices, tri.faces, process=False)
    return SceneObject(name=name, mesh=tri, material=material, foreground=True)


def _texture_image(visual: trimesh.visual.TextureVisuals) -> Optional[np.ndarray]:
    """The material's texture as an (H, W, 3) float array, or None."""
    material = visual.material
    image = getattr(material, "image", None)
    if image is None and hasattr(material, "baseColorTexture"):
        image = material.baseColorTexture
    if image is None:
        return None
    return np.asarray(image.convert("RGB"), dtype=np.float64) / 255.0


def primitive(
    kind: Literal["box", "sphere", "cylinder", "cone", "torus", "plane"],
    name: str,
    size: float | tuple[float, float, float],
    material: Material,
    pose: Optional[np.ndarray] = None,
    foreground: bool = False,
) -> SceneObject:
    """A trimesh primitive standing on z=0 in its local frame (a plane lies in z=0)."""
    if kind == "box":
        extents = np.broadcast_to(np.asarray(size, np.float64), (3,))
        mesh = trimesh.creation.box(extents=extents)
        mesh.apply_translation([0, 0, extents[2] / 2])
    elif kind == "sphere":
        radius = float(np.max(size)) / 2
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
        mesh.apply_translation([0, 0, radius])
    elif kind == "cylinder":
        radius, height = (float(size) / 2, float(size)) if np.isscalar(size) else (size[0] / 2, size[2])
        mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=48)
        mesh.apply_translation([0, 0, height / 2])
    elif kind == "cone":
        radius, height = (float(size) / 2, float(size)) if np.isscalar(size) else (size[0] / 2, size[2])
        mesh = trimesh.creation.cone(radius=radius, height=height, sections=48)
    elif kind == "torus":
        major = float(np.max(size)) / 2
        mesh = trimesh.creation.torus(major_radius=major * 0.7, minor_radius=major * 0.3)
        mesh.apply_translation([0, 0, major * 0.3])
    elif kind == "plane":
        ex = np.broadcast_to(np.asarray(size, np.float64), (3,))
        mesh = trimesh.Trimesh(
            vertices=[
                [-ex[0] / 2, -ex[1] / 2, 0],
                [ex[0] / 2, -ex[1] / 2, 0],
                [ex[0] / 2, ex[1] / 2, 0],
                [-ex[0] / 2, ex[1] / 2, 0],
            ],
            faces=[[0, 1, 2], [0, 2, 3]],
            process=False,
        )
    else:
        raise SceneError(f"unknown primitive {kind!r}")
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    return SceneObject(
        name=name, mesh=mesh, material=material, pose=np.eye(4) if pose is None else pose, foreground=foreground
    )


def similarity(translation=(0.0, 0.0, 0.0), yaw: float = 0.0, scale: float = 1.0, axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 similarity transform: rotate by ``yaw`` radians about ``axis``, scale uniformly, then translate."""
    pose = trimesh.transformations.rotation_matrix(yaw, axis)
    pose[:3, :3] *= scale
    pose[:3, 3] = translation
    return pose
