"""Local occupancy cubes for the Nerfbusters diffusion prior (thesis sec. 5.6.2), generated online from meshes.

One cube: pick a mesh (pymeshlab's sample meshes by short name, trimesh primitives, procedurally composed CSG-like
shapes, or any folder of ``.obj/.ply/.off/.stl`` files), normalised so its largest side spans [-1, 1]; pick a random
point on its surface (area-weighted); put a box of side ``U(scale_range) x`` the mesh extent (2) around it with a
uniformly random orientation (a full SO(3) rotation about that point); mark the voxels of a ``resolution^3`` grid
over the box that the *surface* intersects; dilate that shell 0-``max_dilation`` times (6-connected); return the
occupancy as float32 in {-1, +1} (+1 = occupied).

Voxelisation is exact: a voxel is occupied iff some triangle intersects the closed voxel box (separating-axis test,
Akenine-Moeller 2001), vectorised over (triangle, voxel) candidates. Candidates are the voxel columns along each
triangle's dominant normal axis, limited to the few voxels its plane crosses in each column, so a plane gives a
sheet one voxel thick with no holes. Before dilation the grid is padded by ``max_dilation`` voxels, so surfaces just
outside the box still grow into it, as they would in a cube queried from a NeRF.

Where we differ from the released code (see ``../shared/research/nerfbusters.md``): the rotation is uniform over
SO(3) (theirs only turns about the (1, 1, 1) axis); the centre is an area-weighted surface point (theirs a random
vertex); the grid is the box itself, so the cube has the same geometry as a cube of NeRF densities of that size
(theirs re-normalises the cropped mesh to [-1, 1]); no binvox binary; ``empty_fraction`` cubes are all *empty*
(-1) so the prior sees free space too (their ``percentage_of_empty_cubes`` cubes are all +1).

Streams are deterministic: the batch for training step ``s`` on rank ``r`` depends only on ``(seed, r, s)``, so a
resumed run sees the same cubes as an uninterrupted one, and DataLoader workers can split the steps between them.
"""

from __future__ import annotations

import functools
import importlib.util
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional, Sequence, Tuple, Type

import numpy as np
import torch
import trimesh
from nerfstudio.configs.base_config import InstantiateConfig
from scipy import ndimage
from scipy.spatial.transform import Rotation

from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.scenes.meshes import SAMPLE_MESHES, sample_mesh_dir

MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl")
"""File types read from a user mesh folder (case-insensitive)."""

PRIMITIVES = ("box", "sphere", "cylinder", "capsule", "cone", "torus", "plate", "rod")
"""The trimesh primitives of the ``primitives`` source."""

_CROSS = ndimage.generate_binary_structure(3, 1)
_HAS_MANIFOLD = importlib.util.find_spec("manifold3d") is not None  # trimesh booleans need it


class CubeDataError(Prob3dError, ValueError):
    """Bad input to the cube generator (missing mesh folder, no readable meshes, unknown mesh name)."""


@dataclass
class CubeDataConfig(InstantiateConfig):
    """Where cubes come from and how they are cut (defaults follow the paper: 32^3, 1-10 %, 0-4 dilations)."""

    _target: Type = field(default_factory=lambda: CubeSource)
    """Target class to instantiate."""
    resolution: int = 32
    """Voxels per cube side."""
    scale_range: Tuple[float, float] = (0.01, 0.10)
    """Box side as a fraction of the normalised mesh's extent (its largest side), drawn uniformly."""
    max_dilation: int = 4
    """Dilation steps (6-connected) drawn uniformly from 0..max_dilation."""
    sample_meshes: Tuple[str, ...] = tuple(SAMPLE_MESHES)
    """Short names of pymeshlab sample meshes to use (see ``prob3d_plugins.scenes.meshes.SAMPLE_MESHES``)."""
    mesh_dirs: Tuple[Path, ...] = ()
    """Extra folders searched recursively for mesh files."""
    primitives: Tuple[str, ...] = PRIMITIVES
    """Trimesh primitives to use (see :data:`PRIMITIVES`)."""
    num_composites: int = 24
    """Procedurally composed shapes (boolean unions/differences of 2-5 primitives) built once per process."""
    composite_seed: int = 0
    """Seed of the composed shapes (the same shapes in every process and rank)."""
    source_weights: Tuple[float, float, float] = (0.5, 0.2, 0.3)
    """Probability of drawing from (mesh files, primitives, composites); a group with no meshes is skipped."""
    empty_fraction: float = 0.05
    """Fraction of cubes that are all empty (-1), so that free space is in the training distribution."""


@dataclass
class PreparedMesh:
    """A mesh normalised to [-1, 1] with what cube cutting needs precomputed."""

    name: str
    """Where it came from (sample-mesh name, primitive name, ``composite-i`` or file path)."""
    triangles: np.ndarray
    """(F, 3, 3) float64 triangle corners."""
    centroids: np.ndarray
    """(F, 3) triangle centroids."""
    radii: np.ndarray
    """(F,) distance from each centroid to its farthest corner."""
    cumulative_area: np.ndarray
    """(F,) running sum of triangle areas, for area-weighted surface sampling."""

    @classmethod
    def from_trimesh(cls, name: str, mesh: trimesh.Trimesh) -> PreparedMesh:
        """Normalise (centre the bounding box, largest side -> 2) and precompute."""
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
        lo, hi = vertices.min(0), vertices.max(0)
        extent = float(np.max(hi - lo))
        if not np.isfinite(extent) or extent <= 0:
            raise CubeDataError(f"mesh {name} is degenerate (zero extent)")
        vertices = (vertices - (lo + hi) / 2) * (2.0 / extent)
        tris = vertices[faces]
        areas = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
        keep = areas > 1e-14
        if not keep.any():
            raise CubeDataError(f"mesh {name} has no triangles of non-zero area")
        tris, areas = tris[keep], areas[keep]
        centroids = tris.mean(1)
        radii = np.linalg.norm(tris - centroids[:, None], axis=2).max(1)
        return cls(name, tris, centroids, radii, np.cumsum(areas))

    def sample_point(self, rng: np.random.Generator) -> np.ndarray:
        """A uniformly random point on the surface (area-weighted)."""
        face = int(np.searchsorted(self.cumulative_area, rng.random() * self.cumulative_area[-1], side="right"))
        face = min(face, len(self.triangles) - 1)
        r1, r2 = math.sqrt(rng.random()), rng.random()
        a, b, c = self.triangles[face]
        return (1 - r1) * a + r1 * (1 - r2) * b + r1 * r2 * c


# ----------------------------------------------------------------------------------------------------------------
# voxelisation


def voxelize_triangles(triangles: np.ndarray, resolution: int) -> np.ndarray:
    """Exact surface voxelisation: (R, R, R) bool, True where a triangle intersects the voxel.

    ``triangles`` (F, 3, 3) are in voxel units: voxel (i, j, k) is the box [i, i+1] x [j, j+1] x [k, k+1] of the
    grid [0, R]^3. Triangles wholly or partly outside are clipped by the grid.
    """
    res = int(resolution)
    occ = np.zeros((res, res, res), dtype=bool)
    tris = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    lo, hi = tris.min(1), tris.max(1)
    inside = np.all(hi >= 0, axis=1) & np.all(lo <= res, axis=1)
    tris, lo, hi = tris[inside], lo[inside], hi[inside]
    if len(tris) == 0:
        return occ
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    scale = np.abs(normals).max(1)
    valid = scale > 1e-12 * np.maximum((hi - lo).max(1), 1e-300) ** 2
    tris, lo, hi, normals = tris[valid], lo[valid], hi[valid], normals[valid]
    dominant = np.abs(normals).argmax(1)
    for axis in range(3):
        sel = dominant == axis
        if not sel.any():
            continue
        perm = [(axis + 1) % 3, (axis + 2) % 3, axis]
        u, v, w = _voxelize_group(tris[sel][:, :, perm], normals[sel][:, perm], lo[sel][:, perm], hi[sel][:, perm], res)
        index = [None, None, None]
        index[perm[0]], index[perm[1]], index[perm[2]] = u, v, w
        occ[index[0], index[1], index[2]] = True
    return occ


def _expand(counts: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """For ``counts`` per item: (item index, running index within the item) of every expanded entry."""
    owner = np.repeat(np.arange(len(counts)), counts)
    starts = np.cumsum(counts) - counts
    return owner, np.arange(int(counts.sum())) - starts[owner]


def _voxelize_group(
    tris: np.ndarray, normals: np.ndarray, lo: np.ndarray, hi: np.ndarray, res: int
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Voxels hit by triangles whose normal is dominant along the last coordinate (w); returns (u, v, w) indices."""
    # columns (u, v) of each triangle's bounding box: the box-axis tests for u and v
    ulo = np.clip(np.floor(lo[:, 0]), 0, res - 1).astype(np.int64)
    uhi = np.clip(np.floor(hi[:, 0]), 0, res - 1).astype(np.int64)
    vlo = np.clip(np.floor(lo[:, 1]), 0, res - 1).astype(np.int64)
    vhi = np.clip(np.floor(hi[:, 1]), 0, res - 1).astype(np.int64)
    nv = vhi - vlo + 1
    t, local = _expand((uhi - ulo + 1) * nv)
    cu = ulo[t] + local // nv[t]
    cv = vlo[t] + local % nv[t]
    # plane-box test: over the column the plane spans w in wc +- half, intersected with the triangle's w range
    n = normals[t]
    v0 = tris[t, 0]
    wc = v0[:, 2] - (n[:, 0] * (cu + 0.5 - v0[:, 0]) + n[:, 1] * (cv + 0.5 - v0[:, 1])) / n[:, 2]
    half = 0.5 * (np.abs(n[:, 0]) + np.abs(n[:, 1])) / np.abs(n[:, 2])
    wmin = np.maximum(wc - half, lo[t, 2])
    wmax = np.minimum(wc + half, hi[t, 2])
    klo = np.maximum(np.floor(wmin), 0).astype(np.int64)
    khi = np.minimum(np.floor(wmax), res - 1).astype(np.int64)
    counts = np.maximum(khi - klo + 1, 0)
    c, local = _expand(counts)
    t, cu, cv, ck = t[c], cu[c], cv[c], klo[c] + local
    # the nine edge x box-axis separating axes a = e_i x u_j (Akenine-Moeller): a_j = 0, and the two corners of
    # edge i project to the same value, so two projections per axis suffice
    p = tris[t] - np.stack([cu, cv, ck], axis=1)[:, None, :].astype(np.float64) - 0.5  # (C, 3, 3), voxel-centred
    keep = np.ones(len(t), dtype=bool)
    for i in range(3):
        a, b = p[:, i], p[:, (i + 2) % 3]
        e = p[:, (i + 1) % 3] - a
        for j in range(3):
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            q0 = a[:, j1] * e[:, j2] - a[:, j2] * e[:, j1]
            q1 = b[:, j1] * e[:, j2] - b[:, j2] * e[:, j1]
            r = 0.5 * (np.abs(e[:, j1]) + np.abs(e[:, j2]))
            keep &= (np.minimum(q0, q1) <= r) & (np.maximum(q0, q1) >= -r)
    return cu[keep], cv[keep], ck[keep]


def cut_cube(
    mesh: PreparedMesh,
    center: np.ndarray,
    rotation: np.ndarray,
    side: float,
    resolution: int = 32,
    dilation: int = 0,
) -> np.ndarray:
    """Occupancy (R, R, R) bool of ``mesh``'s surface in a box of side ``side`` around ``center``.

    ``rotation`` (3, 3) maps box axes to mesh axes: voxel (i, j, k) is centred at
    ``center + rotation @ (((i, j, k) + 0.5) / R - 0.5) * side``. ``dilation`` 6-connected dilation steps follow.
    """
    pad = max(int(dilation), 0)
    total = resolution + 2 * pad
    reach = side * math.sqrt(3) / 2 * total / resolution
    near = np.einsum("fd,fd->f", mesh.centroids - center, mesh.centroids - center) <= (mesh.radii + reach) ** 2
    local = (mesh.triangles[near] - center) @ rotation  # rows: R^T (x - c)
    occ = voxelize_triangles(local * (resolution / side) + resolution / 2 + pad, total)
    if pad:
        occ = ndimage.binary_dilation(occ, structure=_CROSS, iterations=pad)[pad:-pad, pad:-pad, pad:-pad]
    return occ


# ----------------------------------------------------------------------------------------------------------------
# mesh sources


@functools.cache
def _load_file(path: str) -> PreparedMesh:
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as err:  # trimesh raises many types for unreadable files
        first = (str(err).strip().splitlines() or [""])[0][:200]
        raise CubeDataError(f"cannot read mesh {path}: {type(err).__name__}: {first}") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise CubeDataError(f"cannot read mesh {path}: it holds no triangles")
    return PreparedMesh.from_trimesh(path, loaded)


def load_sample_mesh(name: str) -> PreparedMesh:
    """One of pymeshlab's sample meshes by short name, loaded once per process."""
    if name not in SAMPLE_MESHES:
        raise CubeDataError(f"unknown sample mesh {name!r}; known names: {', '.join(sorted(SAMPLE_MESHES))}")
    try:
        folder = sample_mesh_dir()
    except ValueError as err:
        raise CubeDataError(str(err)) from None
    prepared = _load_file(str(folder / SAMPLE_MESHES[name][0]))
    return PreparedMesh(name, prepared.triangles, prepared.centroids, prepared.radii, prepared.cumulative_area)


def find_mesh_files(folder: Path) -> list[Path]:
    """Mesh files under ``folder`` (recursive, sorted); raises :class:`CubeDataError` if there is no such folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CubeDataError(f"mesh folder not found: {folder}")
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)


def load_mesh_dir(folder: Path) -> list[PreparedMesh]:
    """Every readable mesh under ``folder``; unreadable files are skipped with a warning, none at all is an error."""
    files = find_mesh_files(folder)
    meshes, failed = [], []
    for path in files:
        try:
            meshes.append(_load_file(str(path.resolve())))
        except CubeDataError as err:
            failed.append(str(err))
    if not meshes:
        detail = f" ({len(failed)} unreadable: {failed[0]})" if failed else ""
        raise CubeDataError(f"no meshes ({', '.join(MESH_SUFFIXES)}) found in {folder}{detail}")
    if failed:
        warnings.warn(f"skipped {len(failed)} unreadable mesh files in {folder}, e.g. {failed[0]}", stacklevel=2)
    return meshes


def make_primitive(kind: str, rng: Optional[np.random.Generator] = None) -> trimesh.Trimesh:
    """A trimesh primitive of unit-ish size; ``rng`` varies its proportions (None: canonical proportions)."""

    def u(lo: float, hi: float) -> float:
        return (lo + hi) / 2 if rng is None else float(rng.uniform(lo, hi))

    if kind == "box":
        return trimesh.creation.box(extents=[u(0.3, 1.0), u(0.3, 1.0), u(0.3, 1.0)])
    if kind == "sphere":
        return trimesh.creation.icosphere(subdivisions=3, radius=u(0.2, 0.5))
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=u(0.1, 0.4), height=u(0.3, 1.0), sections=48)
    if kind == "capsule":
        return trimesh.creation.capsule(height=u(0.2, 0.8), radius=u(0.1, 0.3), count=[24, 24])
    if kind == "cone":
        return trimesh.creation.cone(radius=u(0.2, 0.5), height=u(0.3, 1.0), sections=48)
    if kind == "torus":
        major = u(0.25, 0.45)
        return trimesh.creation.torus(major_radius=major, minor_radius=major * u(0.15, 0.45))
    if kind == "plate":
        return trimesh.creation.box(extents=[u(0.5, 1.0), u(0.5, 1.0), u(0.02, 0.08)])
    if kind == "rod":
        return trimesh.creation.cylinder(radius=u(0.015, 0.05), height=u(0.6, 1.0), sections=24)
    raise CubeDataError(f"unknown primitive {kind!r}; known: {', '.join(PRIMITIVES)}")


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation matrix uniformly distributed over SO(3) (a normalised Gaussian quaternion)."""
    q = rng.standard_normal(4)
    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()


def _random_pose(rng: np.random.Generator, spread: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = random_rotation(rng)
    pose[:3, 3] = rng.uniform(-spread, spread, size=3)
    return pose


def make_composite(rng: np.random.Generator) -> trimesh.Trimesh:
    """2-5 randomly posed primitives joined by boolean union (and sometimes one difference: a hole or a cut).

    Uses trimesh's booleans (manifold3d) when available and the operands are volumes; otherwise (or if a boolean
    fails) the parts are concatenated, which keeps every surface, including the ones inside other parts.
    """
    parts = []
    for _ in range(int(rng.integers(2, 6))):
        mesh = make_primitive(str(rng.choice(PRIMITIVES)), rng)
        parts.append(mesh.apply_transform(_random_pose(rng, 0.35)))
    cutter = None
    if rng.random() < 0.4:
        cutter = make_primitive(str(rng.choice(["box", "sphere", "cylinder"])), rng)
        cutter.apply_transform(_random_pose(rng, 0.35))
    if _HAS_MANIFOLD and all(p.is_volume for p in parts):
        try:
            joined = trimesh.boolean.union(parts)
            if cutter is not None and cutter.is_volume:
                cut = trimesh.boolean.difference([joined, cutter])
                if len(cut.faces):
                    joined = cut
            if len(joined.faces):
                return joined
        except Exception:  # any boolean failure: fall back to concatenation
            pass
    return trimesh.util.concatenate(parts)


@functools.cache
def composite_meshes(count: int, seed: int) -> tuple[PreparedMesh, ...]:
    """``count`` composed shapes from ``seed`` (cached per process)."""
    rng = np.random.default_rng([seed, 0xC0B5])
    return tuple(PreparedMesh.from_trimesh(f"composite-{i}", make_composite(rng)) for i in range(count))


@functools.cache
def primitive_mesh(kind: str) -> PreparedMesh:
    """A canonical primitive (cached per process)."""
    return PreparedMesh.from_trimesh(kind, make_primitive(kind))


# ----------------------------------------------------------------------------------------------------------------
# cube source and streams


class CubeSource:
    """Draws cubes from the configured meshes; meshes are loaded when constructed (and cached per process)."""

    def __init__(self, config: CubeDataConfig) -> None:
        self.config = config
        if not 0 < config.scale_range[0] <= config.scale_range[1]:
            raise CubeDataError(f"scale_range must satisfy 0 < lo <= hi, got {config.scale_range}")
        if len(config.source_weights) != 3 or min(config.source_weights) < 0:
            raise CubeDataError(f"source_weights must be 3 non-negative numbers, got {config.source_weights}")
        files = [load_sample_mesh(name) for name in config.sample_meshes]
        for folder in config.mesh_dirs:
            files.extend(load_mesh_dir(folder))
        self.groups: list[list[PreparedMesh]] = [
            files,
            [primitive_mesh(kind) for kind in config.primitives],
            list(composite_meshes(config.num_composites, config.composite_seed)) if config.num_composites else [],
        ]
        weights = np.array(
            [w if g else 0.0 for w, g in zip(config.source_weights, self.groups, strict=True)], dtype=np.float64
        )
        if weights.sum() <= 0:
            raise CubeDataError("no meshes to cut cubes from (all sources are empty or have zero weight)")
        self.weights = weights / weights.sum()

    @property
    def meshes(self) -> list[PreparedMesh]:
        """All meshes of all sources."""
        return [m for g in self.groups for m in g]

    def cube(self, rng: np.random.Generator) -> Tuple[np.ndarray, float]:
        """One cube (R, R, R) float32 in {-1, 1} and its scale (side / mesh extent)."""
        cfg = self.config
        scale = float(rng.uniform(*cfg.scale_range))
        if rng.random() < cfg.empty_fraction:
            return np.full((cfg.resolution,) * 3, -1.0, dtype=np.float32), scale
        group = self.groups[int(rng.choice(3, p=self.weights))]
        mesh = group[int(rng.integers(len(group)))]
        center = mesh.sample_point(rng)
        rotation = random_rotation(rng)
        dilation = int(rng.integers(0, cfg.max_dilation + 1))
        occ = cut_cube(mesh, center, rotation, 2.0 * scale, cfg.resolution, dilation)
        return np.where(occ, np.float32(1.0), np.float32(-1.0)), scale

    def batch(self, rng: np.random.Generator, size: int) -> Tuple[torch.Tensor, torch.Tensor]:
        """``size`` cubes (N, 1, R, R, R) float32 in {-1, 1} and their scales (N,)."""
        cubes, scales = zip(*(self.cube(rng) for _ in range(size)), strict=True)
        return torch.from_numpy(np.stack(cubes)[:, None]), torch.tensor(scales, dtype=torch.float32)


def step_rng(seed: int, rank: int, step: int, purpose: int = 0) -> np.random.Generator:
    """The generator of the batch for ``step`` on ``rank`` (independent streams for every tuple; all >= 0).

    ``purpose`` separates streams: 0 training, 1 evaluation.
    """
    return np.random.default_rng([int(seed), int(rank), int(step), 0x5EED + int(purpose)])


class CubeStream(torch.utils.data.IterableDataset):
    """Endless training batches: item ``s`` (from ``start_step``) is the batch of step ``s``, from :func:`step_rng`.

    Use with ``DataLoader(stream, batch_size=None, num_workers=k)``: worker ``i`` makes the steps ``s`` with
    ``s % k == i`` and the loader interleaves them back in order. Meshes are loaded inside each worker process.
    """

    def __init__(
        self, config: CubeDataConfig, batch_size: int, seed: int = 0, rank: int = 0, start_step: int = 0
    ) -> None:
        super().__init__()
        self.config, self.batch_size, self.seed, self.rank, self.start_step = config, batch_size, seed, rank, start_step

    def __iter__(self) -> Iterator[dict]:
        info = torch.utils.data.get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        source = CubeSource(self.config)
        step = self.start_step + worker
        while True:
            cubes, scales = source.batch(step_rng(self.seed, self.rank, step), self.batch_size)
            yield {"cubes": cubes, "scales": scales, "step": step}
            step += workers


def evaluation_cubes(
    count: int, seed: int = 1234, config: Optional[CubeDataConfig] = None
) -> Tuple[torch.Tensor, torch.Tensor]:
    """A fixed evaluation set: the same ``count`` cubes (N, 1, R, R, R) and scales (N,) for the same seed and config.

    Its stream (``purpose=1`` of :func:`step_rng`) never coincides with a training stream.
    """
    return CubeSource(config or CubeDataConfig()).batch(step_rng(seed, 0, 0, purpose=1), count)


def occupancy_slices(cubes: Sequence[np.ndarray] | torch.Tensor, num_slices: int = 8) -> np.ndarray:
    """A grid image (rows = cubes, columns = evenly spaced slices along the last axis) in [0, 1] (1 = occupied)."""
    arr = cubes.detach().float().cpu().numpy() if isinstance(cubes, torch.Tensor) else np.asarray(cubes)
    arr = arr.reshape(-1, *arr.shape[-3:])
    res = arr.shape[-1]
    idx = np.linspace(0, res - 1, num_slices).round().astype(int)
    rows = []
    for cube in arr:
        tiles = [np.pad((np.clip(cube[:, :, k], -1, 1) + 1) / 2, 1, constant_values=0.25) for k in idx]
        rows.append(np.concatenate(tiles, axis=1))
    return np.concatenate(rows, axis=0)
