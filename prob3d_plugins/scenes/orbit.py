"""Object-centric orbit captures in the layouts users bring (nerfstudio ``transforms.json``, Blender RGBA).

These scenes were made for the K-Planes benchmark suite (``benchmarks/kplanes_benchmark.py suite``): none of the
methods' defaults were tuned on them. Each is one object at the origin, optionally standing on a large checkered floor
that reaches past the cameras (white sky beyond), photographed on an orbit (full or partial) and evaluated on a higher
path between the training azimuths.

- ``layout="nerfstudio"``: ``transforms.json`` in nerfstudio's own layout (OPENCV intrinsics, ``images/``), read with
  ``nerfstudio-data --eval-mode filename`` (which auto-scales the poses into the unit box: the cameras then sit at the
  box edge and the floor reaches beyond it).
- ``layout="blender"``: ``transforms_{train,val,test}.json`` with RGBA images whose alpha is 0 off the object (the
  NeRF-synthetic convention), read with ``blender-data`` or ``kplanes-blender-data``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np

from prob3d_plugins.scenes.cameras import look_at, make_camera, spherical
from prob3d_plugins.scenes.kinds import DatasetSpec, FrameSpec, frame_name
from prob3d_plugins.scenes.meshes import Material, SceneObject, load_mesh_object, primitive
from prob3d_plugins.scenes.writer import WriteStats, write_datasets

MaterialKind = Literal["own", "solid", "procedural"]


@dataclass
class OrbitOptions:
    """One orbit scene."""

    out: Path
    """Output folder."""
    mesh: str = "bunny"
    """Mesh short name (``prob3d_plugins.scenes.meshes.SAMPLE_MESHES``) or path."""
    material: MaterialKind = "own"
    """``own``: the mesh's texture / vertex colours (procedural pattern if it has none); ``solid``: an untextured,
    smoothly shaded single colour; ``procedural``: a 3D pattern in ``color``."""
    color: tuple[float, float, float] = (0.75, 0.55, 0.35)
    """Base colour of ``solid`` / ``procedural`` materials."""
    layout: Literal["nerfstudio", "blender"] = "nerfstudio"
    """Dataset layout (see the module docstring)."""
    floor: bool = True
    """Stand the object on a checkered floor (``floor_size`` wide); False leaves only the object (white or
    transparent background)."""
    floor_size: float = 14.0
    """Side of the square floor, in units of the object height (1)."""
    resolution: int = 64
    """Image size in pixels (square)."""
    num_train: int = 40
    """Training views on the orbit."""
    num_eval: int = 12
    """Evaluation views on the higher path."""
    azimuth_range_deg: tuple[float, float] = (0.0, 360.0)
    """Azimuths covered by the training orbit (a partial capture: e.g. 0-180)."""
    train_elevation_deg: float = 20.0
    """Elevation of the training orbit."""
    eval_elevation_deg: float = 38.0
    """Elevation of the evaluation path."""
    radius: float = 2.6
    """Camera distance from the look-at point."""
    fov: float = 45.0
    """Horizontal field of view in degrees."""
    seed: int = 0
    """Seed of the orbit jitter."""
    overwrite: bool = False
    """Replace a different dataset already at ``out``."""
    progress: bool = False
    """Show a progress bar."""


TARGET = np.array([0.0, 0.0, 0.45])
"""Where the cameras look (about the middle of a unit-height object)."""


def _object(options: OrbitOptions) -> SceneObject:
    obj = load_mesh_object(options.mesh, name="object", color=options.color)
    if options.material == "own":
        return obj
    base = np.asarray(options.color, np.float64)
    if options.material == "solid":
        material = Material(kind="solid", color=base)
    else:
        material = Material(kind="procedural", color=base, color2=base[::-1].copy(), scale=0.3)
    return SceneObject(name=obj.name, mesh=obj.mesh, material=material, pose=obj.pose, foreground=True)


def orbit_frames(options: OrbitOptions) -> list[FrameSpec]:
    """Training frames on the (jittered) orbit, evaluation frames on a higher path between the training azimuths."""
    rng = np.random.default_rng(options.seed)
    objects = [_object(options)]
    if options.floor:
        s = options.floor_size
        floor_mat = Material(
            kind="checker", color=np.array([0.85, 0.83, 0.78]), color2=np.array([0.33, 0.38, 0.48]), scale=0.4
        )
        objects.append(primitive("plane", "floor", (s, s, 0), floor_mat))
    lo, hi = options.azimuth_range_deg
    full = abs((hi - lo) - 360.0) < 1e-6
    n, m = options.num_train, options.num_eval
    az_train = np.linspace(lo, hi, n, endpoint=not full) + rng.normal(0, 1.0, n)
    step = (hi - lo) / (n if full else max(n - 1, 1))
    az_eval = np.linspace(lo, hi, m, endpoint=not full) + 0.5 * step * (1 if full else 0) + rng.normal(0, 1.0, m)
    if not full:  # keep the evaluation views over the captured half
        az_eval = np.clip(az_eval, lo, hi)
    frames = []
    for split, azs, elev, count in (
        ("train", az_train, options.train_elevation_deg, n),
        ("eval", az_eval, options.eval_elevation_deg, m),
    ):
        el = np.deg2rad(elev + rng.normal(0, 2.0, count))
        r = options.radius * (1 + rng.normal(0, 0.02, count))
        eyes = spherical(np.deg2rad(azs), el, r, TARGET)
        for i, eye in enumerate(eyes):
            cam = make_camera(look_at(eye, TARGET), options.resolution, options.fov)
            frames.append(FrameSpec(frame_name(split, i), split, cam, objects))
    return frames


def make_orbit_scene(options: OrbitOptions, manifest_extra: Optional[dict] = None) -> WriteStats:
    """Render and write one orbit scene (reuses an identical one already at ``options.out``)."""
    spec = DatasetSpec(
        options.layout,
        orbit_frames(options),
        rgba=options.layout == "blender",
        meta={"kind": "orbit", "floor": options.floor, "azimuth_range_deg": list(options.azimuth_range_deg)},
    )
    manifest = {
        "kind": "orbit",
        **{k: (str(v) if isinstance(v, Path) else v) for k, v in vars(options).items()},
        **(manifest_extra or {}),
    }
    manifest.pop("out")
    manifest.pop("overwrite")
    manifest.pop("progress")
    manifest = json.loads(json.dumps(manifest))  # tuples -> lists, as read back from disk
    return write_datasets(Path(options.out), [spec], manifest, overwrite=options.overwrite, progress=options.progress)
