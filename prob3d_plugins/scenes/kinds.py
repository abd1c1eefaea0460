"""The scene kinds of ``prob3d-make-scene``: what is in each scene, how the cameras move, which layout is written.

Every kind turns its options into a list of :class:`FrameSpec` (camera, posed objects, time, appearance) per dataset;
:mod:`prob3d_plugins.scenes.writer` renders and writes them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

import numpy as np

from prob3d_plugins.common.constants import COLLECTION_HEIGHT_RANGE
from prob3d_plugins.scenes.cameras import Camera, handheld_arc, make_camera, sphere_views
from prob3d_plugins.scenes.errors import SceneError
from prob3d_plugins.scenes.meshes import Material, SceneObject, load_mesh_object, primitive, similarity

Split = Literal["train", "eval"]


@dataclass
class FrameSpec:
    """Everything needed to render one frame."""

    name: str
    """Image basename without extension, e.g. ``frame_train_00003``."""
    split: Split
    """Which capture/split the frame belongs to."""
    camera: Camera
    """The camera."""
    objects: list[SceneObject]
    """The posed objects of this frame."""
    time: Optional[float] = None
    """Normalised time in [0, 1] (dynamic scenes)."""
    appearance: Optional[dict] = None
    """Per-image photometric change: ``exposure`` (scalar gain), ``white_balance`` (RGB gains), ``tint`` (RGB offset)."""


@dataclass
class SceneEdit:
    """An edit of the foreground objects: a world-space similarity ``matrix`` applied on top of their poses and an
    optional solid ``colour`` that replaces their albedo."""

    matrix: np.ndarray
    """4x4 world-space similarity (rotation, uniform scale, translation)."""
    colour: Optional[np.ndarray] = None
    """RGB albedo in [0, 1] of the edited objects, or None to keep their materials."""
    objects: Optional[tuple[str, ...]] = None
    """Names of the foreground objects the edit applies to (None: every foreground object)."""

    def apply(self, objects: list[SceneObject]) -> list[SceneObject]:
        """The objects with the foreground ones edited (background objects and foreground objects not named in
        ``objects`` unchanged)."""
        out = []
        for o in objects:
            if not o.foreground or (self.objects is not None and o.name not in self.objects):
                out.append(o)
                continue
            material = o.material if self.colour is None else Material(kind="solid", color=np.asarray(self.colour))
            out.append(SceneObject(o.name, o.mesh, material, self.matrix @ o.pose, o.foreground))
        return out

    def to_json(self) -> dict:
        """What ``transforms.json`` records under ``prob3d.edit``."""
        return {
            "matrix": self.matrix.tolist(),
            "colour": None if self.colour is None else np.asarray(self.colour).tolist(),
            "space": "world (the transforms' frame); applied as matrix @ pose to the foreground objects",
            **({} if self.objects is None else {"objects": list(self.objects)}),
        }


def edit_matrix(
    translation: tuple[float, float, float], yaw_deg: float, scale: float, centre: tuple[float, float, float]
) -> np.ndarray:
    """4x4 world similarity ``x -> s Rz(yaw) (x - c) + c + t`` (yaw about the vertical axis through ``centre``)."""
    c = np.asarray(centre, np.float64)
    m = similarity(translation, yaw=np.deg2rad(yaw_deg), scale=scale)
    m[:3, 3] = m[:3, 3] + c - m[:3, :3] @ c
    return m


@dataclass
class DatasetSpec:
    """One dataset folder to write: its frames and its layout."""

    layout: Literal["nerfstudio", "blender"]
    """``nerfstudio``: one ``transforms.json`` (nerfstudio-data, eval-mode filename); ``blender``:
    ``transforms_{train,val,test}.json`` (blender-data / dnerf-data)."""
    frames: list[FrameSpec]
    """All frames, training capture first."""
    subdir: str = ""
    """Sub-folder of the output (collection instances); empty for the root."""
    background_without_foreground: bool = False
    """Also render every frame with the foreground objects removed (object-removal ground truth)."""
    rgba: bool = False
    """Write RGBA images whose alpha marks the hit pixels (Blender/SRN style)."""
    meta: dict = field(default_factory=dict)
    """Extra metadata stored in the transforms file under ``prob3d``."""
    colmap: bool = False
    """Also write the poses as a COLMAP model in the Phototourism layout (``dense/sparse/*.bin`` and
    ``dense/images``), which nerfstudio's ``phototourism-data`` reads."""
    shadows: bool = False
    """Render hard shadows of the scene's light (embree shadow rays; see ``scenes/render.py``)."""
    edit: Optional[SceneEdit] = None
    """Also render every frame with the foreground objects edited (moved, optionally recoloured): exact ground truth
    of the transform manipulation (object-removal scenes)."""
    object_names: tuple[str, ...] = ()
    """Several-object scenes: the foreground objects in id order (object k is ``object_names[k - 1]``). Each frame
    then also gets an id mask (pixel value k = object k, 0 = background) and a render without each object. Empty:
    the single-object layout."""


def frame_name(split: Split, index: int) -> str:
    """nerfstudio's ``eval_mode=filename`` needs "train" or "eval" in every basename."""
    return f"frame_{split}_{index:05d}"


# --- shared scene pieces -------------------------------------------------------------------------------------------

ROOM_HALF = 2.2
"""Half size of the static scenes' floor; the back walls stand at x = -ROOM_HALF and y = -ROOM_HALF."""
TARGET = np.array([0.0, 0.0, 0.45])
"""Where the static scenes' cameras look."""


def room(rng: np.random.Generator) -> list[SceneObject]:
    """Background of the static scenes: a checker floor, two back walls, and three props."""
    floor = primitive(
        "plane",
        "floor",
        (2 * ROOM_HALF, 2 * ROOM_HALF, 0),
        Material(kind="checker", color=np.array([0.85, 0.83, 0.78]), color2=np.array([0.33, 0.38, 0.48]), scale=0.4),
    )
    wall_mat = Material(
        kind="procedural", color=np.array([0.75, 0.7, 0.6]), color2=np.array([0.2, 0.5, 0.6]), scale=0.9
    )
    wall_x = primitive("box", "wall_x", (0.06, 2 * ROOM_HALF, 1.6), wall_mat, similarity((-ROOM_HALF - 0.03, 0, 0)))
    wall_y = primitive("box", "wall_y", (2 * ROOM_HALF, 0.06, 1.6), wall_mat, similarity((0, -ROOM_HALF - 0.03, 0)))
    jitter = rng.uniform(-0.1, 0.1, (3, 2))
    box = primitive(
        "box",
        "box",
        (0.45, 0.45, 0.45),
        Material(kind="procedural", color=np.array([0.8, 0.3, 0.25]), color2=np.array([0.9, 0.8, 0.2]), scale=0.3),
        similarity((1.0 + jitter[0, 0], -1.0 + jitter[0, 1], 0), yaw=0.4),
    )
    ball = primitive(
        "sphere",
        "sphere",
        0.5,
        Material(kind="procedural", color=np.array([0.25, 0.55, 0.85]), color2=np.array([0.9, 0.9, 0.9]), scale=0.25),
        similarity((-0.9 + jitter[1, 0], 1.0 + jitter[1, 1], 0)),
    )
    cyl = primitive(
        "cylinder",
        "cylinder",
        (0.35, 0.35, 0.7),
        Material(kind="procedural", color=np.array([0.3, 0.7, 0.35]), color2=np.array([0.2, 0.2, 0.6]), scale=0.3),
        similarity((-1.1 + jitter[2, 0], -1.2 + jitter[2, 1], 0)),
    )
    return [floor, wall_x, wall_y, box, ball, cyl]


def two_captures(
    num_train: int, num_eval: int, rng: np.random.Generator, resolution: int, fov: float
) -> tuple[list[Camera], list[Camera]]:
    """The Nerfbusters protocol's two videos.

    Training capture: a partial hand-held arc (azimuth -20..120 deg, elevation ~22 deg, radius 3).
    Evaluation capture: a clearly different path: higher (45 deg), closer (radius 2), swinging to the far side
    (azimuth 70..230 deg), so part of what it sees was never seen in training.
    """
    train = handheld_arc(num_train, rng, (-20.0, 120.0), 22.0, 3.0, TARGET)
    evals = handheld_arc(num_eval, rng, (70.0, 230.0), 45.0, 2.0, TARGET, wobble=0.5)
    return [make_camera(c, resolution, fov) for c in train], [make_camera(c, resolution, fov) for c in evals]


def main_object(mesh: str, height: float = 1.0) -> SceneObject:
    """The scene's main (foreground) object, standing at the origin."""
    return load_mesh_object(mesh, name="object", height=height)


MAX_OBJECTS = 3
"""Foreground objects of a several-object ``object-removal`` scene: the main one and up to two more."""


def extra_objects(count: int) -> list[SceneObject]:
    """The foreground objects 2.. of a several-object scene: solid primitives on the floor beside the main object,
    in front of the training capture (a red sphere, then a yellow box)."""
    pieces = [
        primitive(
            "sphere",
            "object_2",
            0.45,
            Material(color=np.array([0.85, 0.15, 0.1])),
            similarity((0.55, -0.5, 0.0)),
            foreground=True,
        ),
        primitive(
            "box",
            "object_3",
            0.35,
            Material(color=np.array([0.9, 0.8, 0.1])),
            similarity((-0.45, 0.6, 0.0), 0.3),
            foreground=True,
        ),
    ]
    return pieces[:count]


# --- kinds ---------------------------------------------------------------------------------------------------------


def static_scene(mesh: str, resolution: int, num_train: int, num_eval: int, fov: float, seed: int) -> list[DatasetSpec]:
    """A static room with the main object, captured by two different videos (training and evaluation)."""
    rng = np.random.default_rng(seed)
    objects = [main_object(mesh)] + room(rng)
    train, evals = two_captures(num_train, num_eval, rng, resolution, fov)
    frames = [FrameSpec(frame_name("train", i), "train", c, objects) for i, c in enumerate(train)]
    frames += [FrameSpec(frame_name("eval", i), "eval", c, objects) for i, c in enumerate(evals)]
    return [DatasetSpec("nerfstudio", frames)]


def appearance_scene(
    mesh: str, resolution: int, num_train: int, num_eval: int, fov: float, seed: int, strength: float = 1.0
) -> list[DatasetSpec]:
    """The static scene with a per-image exposure, white balance and tint (Phototourism-like).

    Image = clip(render * exposure * white_balance + tint). ``strength`` scales all three changes. Besides the
    nerfstudio layout, the poses are written as a COLMAP model in the Phototourism layout.
    """
    (spec,) = static_scene(mesh, resolution, num_train, num_eval, fov, seed)
    rng = np.random.default_rng(seed + 1)
    for frame in spec.frames:
        wb = 1.0 + strength * rng.uniform(-0.2, 0.2, 3)
        frame.appearance = {
            "exposure": float(2.0 ** (strength * rng.uniform(-0.8, 0.8))),
            "white_balance": (wb / wb.mean()).tolist(),
            "tint": (strength * rng.uniform(-0.04, 0.04, 3)).tolist(),
        }
    spec.colmap = True
    return [spec]


def object_removal_scene(
    mesh: str,
    resolution: int,
    num_train: int,
    num_eval: int,
    fov: float,
    seed: int,
    shadows: bool = False,
    edit: Optional[SceneEdit] = None,
    num_objects: int = 1,
    edit_object: int = 1,
) -> list[DatasetSpec]:
    """The static scene, plus per-frame renders of the same cameras without the foreground object, optionally with
    shadows and with renders of the object edited by ``edit`` (moved / recoloured).

    ``num_objects`` > 1 adds foreground objects (:func:`extra_objects`); every frame then also gets an id mask and a
    render without each object, and ``edit`` moves object ``edit_object`` only (1 = the main object; recorded as
    ``object_ids`` in the edit's metadata; its edited masks hold that object only)."""
    if not 1 <= num_objects <= MAX_OBJECTS:
        raise SceneError(f"num_objects must be in [1, {MAX_OBJECTS}], got {num_objects}")
    if not 1 <= edit_object <= num_objects:
        raise SceneError(f"edit_object must be in [1, {num_objects}], got {edit_object}")
    (spec,) = static_scene(mesh, resolution, num_train, num_eval, fov, seed)
    if num_objects > 1:
        extra = extra_objects(num_objects - 1)
        for frame in spec.frames:
            frame.objects = [frame.objects[0], *extra, *frame.objects[1:]]
        spec.object_names = ("object", *(o.name for o in extra))
        spec.meta = {**spec.meta, "num_objects": num_objects, "objects": list(spec.object_names)}
        if edit is not None:
            edit = SceneEdit(edit.matrix, edit.colour, objects=(spec.object_names[edit_object - 1],))
    spec.background_without_foreground = True
    spec.shadows = shadows
    spec.edit = edit
    if edit is not None:
        ids = {"object_ids": [edit_object]} if num_objects > 1 else {}
        spec.meta = {**spec.meta, "edit": {**edit.to_json(), **ids}}
    spec.meta = {**spec.meta, "shadows": shadows}
    return [spec]


def dynamic_scene(
    mesh: str, resolution: int, num_train: int, num_eval: int, fov: float, seed: int
) -> list[DatasetSpec]:
    """D-NeRF style: an object hopping around a circle, spinning and pulsing in size, over a static floor and box.

    Each training frame has its own time t = i / (N - 1) and its own random camera on the upper hemisphere
    (radius 4, the Blender/D-NeRF convention); evaluation frames have random times and cameras.
    """
    rng = np.random.default_rng(seed)
    floor = primitive(
        "plane",
        "floor",
        (2.4, 2.4, 0),
        Material(kind="checker", color=np.array([0.85, 0.83, 0.78]), color2=np.array([0.33, 0.38, 0.48]), scale=0.3),
    )
    block = primitive(
        "box",
        "box",
        (0.4, 0.4, 0.4),
        Material(kind="procedural", color=np.array([0.8, 0.3, 0.25]), color2=np.array([0.9, 0.8, 0.2]), scale=0.3),
        similarity((-0.7, 0.7, 0), yaw=0.3),
    )
    mover = main_object(mesh, height=0.6)

    def objects_at(t: float) -> list[SceneObject]:
        angle = 2 * np.pi * 0.75 * t
        pose = similarity(
            (0.5 * np.cos(angle), 0.5 * np.sin(angle), 0.2 * abs(np.sin(2 * np.pi * t))),
            yaw=2 * np.pi * t,
            scale=1.0 + 0.15 * np.sin(2 * np.pi * t),
        )
        return [mover.placed(pose), floor, block]

    target = np.array([0.0, 0.0, 0.2])
    train_c = sphere_views(num_train, rng, 4.0, target, min_elevation_deg=15.0)
    eval_c = sphere_views(num_eval, rng, 4.0, target, min_elevation_deg=15.0)
    train_t = np.linspace(0.0, 1.0, num_train) if num_train > 1 else np.zeros(1)
    eval_t = np.sort(rng.uniform(0.0, 1.0, num_eval))
    frames = [
        FrameSpec(frame_name("train", i), "train", make_camera(c, resolution, fov), objects_at(float(t)), time=float(t))
        for i, (c, t) in enumerate(zip(train_c, train_t, strict=True))
    ]
    frames += [
        FrameSpec(frame_name("eval", i), "eval", make_camera(c, resolution, fov), objects_at(float(t)), time=float(t))
        for i, (c, t) in enumerate(zip(eval_c, eval_t, strict=True))
    ]
    return [DatasetSpec("blender", frames, rgba=True, meta={"motion": "circle hop + spin + pulse"})]


COLLECTION_MESHES = ("cow", "bunny", "airplane", "bone")
"""Default mesh pool of the collection kind."""


def collection_scene(
    meshes: tuple[str, ...],
    resolution: int,
    num_train: int,
    num_eval: int,
    fov: float,
    seed: int,
    num_instances: int,
    num_heldout: int,
    families: tuple[str, ...] = (),
    num_validation: int = 0,
    stratify_heldout: bool = False,
    heldout_seed: Optional[int] = None,
) -> list[DatasetSpec]:
    """SRN style: ``num_instances`` objects (mesh, scale, yaw, colour and pattern variations), each in its own Blender
    folder with ``num_train`` + ``num_eval`` views on a sphere of radius 2.6 around it. The last ``num_heldout``
    instances are marked held out (never to be trained on by a multi-scene model); with ``num_validation > 0`` the
    first ``num_validation`` of them get ``"role": "validation"`` (for choosing settings) and the others
    ``"role": "test"`` (reported only).

    ``families`` (empty: every instance is a mesh of ``meshes``, drawn exactly as before the option existed) draws
    each instance's shape family uniformly from :data:`COLLECTION_FAMILIES`: ``mesh`` (one of ``meshes``),
    ``primitive`` (a trimesh box, sphere, cylinder, cone or torus of random proportions) or ``composed`` (two or
    three primitives stacked or side by side), each with a random solid, checker or procedural material.

    ``stratify_heldout`` gives the held-out instances their family by :func:`stratified_family` instead of the draw
    (the draw is still made, so the random stream, and every training instance, is the same as without it).

    ``heldout_seed`` draws the held-out instances from a stream of their own (seeded ``(seed, heldout_seed)``):
    the training instances are those of the collection without it, byte for byte, and the held-out ones are new. A
    multi-scene model trained on that collection is then scored on instances nobody has looked at."""
    if stratify_heldout and not (families and num_validation):
        raise SceneError("stratify_heldout needs families and num_validation > 0")
    for family in families:
        if family not in COLLECTION_FAMILIES:
            raise SceneError(f"unknown shape family {family!r}; choose from {', '.join(COLLECTION_FAMILIES)}")
    rng = np.random.default_rng(seed)
    loaded = (
        {m: load_mesh_object(m, name=m) for m in dict.fromkeys(meshes)} if "mesh" in families or not families else {}
    )
    specs = []
    for k in range(num_instances):
        if heldout_seed is not None and k == num_instances - num_heldout:
            rng = np.random.default_rng([seed, heldout_seed])
        family = families[int(rng.integers(len(families)))] if families else "mesh"
        if stratify_heldout and k >= num_instances - num_heldout:
            family = stratified_family(k, num_instances, num_heldout, num_validation, families)
        if family != "mesh":
            height = float(rng.uniform(*COLLECTION_HEIGHT_RANGE))
            objects, name = family_objects(family, rng, height, yaw=float(rng.uniform(0, 2 * np.pi)))
            meta = {"instance": k, "family": family, "mesh": name, "height": height}
            specs.append(
                _collection_instance(
                    k,
                    objects,
                    meta,
                    rng,
                    resolution,
                    num_train,
                    num_eval,
                    fov,
                    num_instances,
                    num_heldout,
                    num_validation,
                )
            )
            continue
        name = meshes[int(rng.integers(len(meshes)))]
        base = loaded[name]
        height = float(rng.uniform(*COLLECTION_HEIGHT_RANGE))
        hue = rng.uniform(0.2, 1.0, 3)
        material = Material(
            kind=base.material.kind,
            color=hue,
            color2=rng.uniform(0.1, 0.9, 3),
            scale=float(rng.uniform(0.2, 0.45)),
            texture=base.material.texture,
            uv=base.material.uv,
            vertex_colors=base.material.vertex_colors,
            tint=np.ones(3) if base.material.kind == "procedural" else 0.5 + 0.5 * hue / hue.max(),
        )
        obj = SceneObject(
            name,
            base.mesh,
            material,
            similarity((0, 0, -height / 2), yaw=float(rng.uniform(0, 2 * np.pi)), scale=height),
            True,
        )
        meta = {"instance": k, "mesh": name, "height": height, "color": hue.tolist()}
        if families:
            meta = {"instance": k, "family": "mesh", "mesh": name, "height": height, "color": hue.tolist()}
        specs.append(
            _collection_instance(
                k, [obj], meta, rng, resolution, num_train, num_eval, fov, num_instances, num_heldout, num_validation
            )
        )
    return specs


COLLECTION_FAMILIES = ("mesh", "primitive", "composed")
"""Shape families of ``prob3d-make-scene collection --families``."""
PRIMITIVE_KINDS = ("box", "sphere", "cylinder", "cone", "torus")
"""The trimesh primitives of the ``primitive`` and ``composed`` families."""


def heldout_role(k: int, num_instances: int, num_heldout: int, num_validation: int) -> str:
    """``validation`` for the first ``num_validation`` held-out instances, ``test`` for the others."""
    return "validation" if k < num_instances - num_heldout + num_validation else "test"


def stratified_family(
    k: int, num_instances: int, num_heldout: int, num_validation: int, families: tuple[str, ...]
) -> str:
    """The family of held-out instance ``k`` in a family-stratified split: ``families`` in turn over the validation
    instances, then again from the first over the test instances."""
    j = k - (num_instances - num_heldout)
    if not 0 <= j < num_heldout:
        raise SceneError(f"instance {k} is not held out (the last {num_heldout} of {num_instances} are)")
    return families[(j if j < num_validation else j - num_validation) % len(families)]


def random_material(rng: np.random.Generator) -> Material:
    """A solid, checker or procedural material of random colours and pattern scale."""
    kind = ("solid", "checker", "procedural")[int(rng.integers(3))]
    return Material(
        kind=kind,
        color=rng.uniform(0.15, 0.95, 3),
        color2=rng.uniform(0.1, 0.9, 3),
        scale=float(rng.uniform(0.12, 0.3)),
    )


def _random_primitive(rng: np.random.Generator, name: str, size: float) -> SceneObject:
    kind = PRIMITIVE_KINDS[int(rng.integers(len(PRIMITIVE_KINDS)))]
    dims = size * rng.uniform(0.45, 1.0, 3)
    shape = tuple(float(d) for d in dims) if kind in ("box", "cylinder", "cone") else float(dims.max())
    if kind in ("cylinder", "cone"):
        shape = (shape[0], shape[0], shape[2])
    obj = primitive(kind, name, shape, random_material(rng), foreground=True)
    obj.mesh.metadata["kind"] = kind
    return obj


def family_objects(family: str, rng: np.random.Generator, height: float, yaw: float) -> tuple[list[SceneObject], str]:
    """The posed foreground objects of one ``primitive`` or ``composed`` instance, scaled together so that their
    largest extent is ``height``, centred on the origin and turned by ``yaw`` about z; and a name of the shape."""
    if family == "primitive":
        parts = [_random_primitive(rng, "object", 1.0)]
    elif family == "composed":
        count = int(rng.integers(2, 4))
        parts, offset = [], np.zeros(3)
        stacked = bool(rng.integers(2))
        for i in range(count):
            part = _random_primitive(rng, f"part{i}", 0.6)
            lo, hi = part.mesh.bounds
            if stacked:  # on top of the previous part
                pose = similarity((offset[0], offset[1], offset[2] - lo[2]))
                offset = offset + np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), hi[2] - lo[2]])
            else:  # side by side along x
                pose = similarity((offset[0] - lo[0], 0.0, -lo[2]))
                offset = offset + np.array([hi[0] - lo[0], 0.0, 0.0])
            parts.append(part.placed(pose))
    else:
        raise SceneError(f"family_objects builds primitive or composed shapes, not {family!r}")
    corners = np.concatenate([_world_bounds(p) for p in parts])
    lo, hi = corners.min(0), corners.max(0)
    scale = height / float(np.max(hi - lo))
    centre = (lo + hi) / 2
    normalise = similarity(-scale * centre, scale=scale)
    place = similarity(yaw=yaw) @ normalise
    name = "+".join(p.mesh.metadata["kind"] for p in parts)
    return [p.placed(place @ p.pose) for p in parts], name


def _world_bounds(obj: SceneObject) -> np.ndarray:
    """The 8 corners of ``obj``'s local bounding box under its pose (an enclosing box of the posed mesh)."""
    lo, hi = obj.mesh.bounds
    corners = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return (obj.pose @ corners.T).T[:, :3]


def _collection_instance(
    k: int,
    objects: list[SceneObject],
    meta: dict,
    rng: np.random.Generator,
    resolution: int,
    num_train: int,
    num_eval: int,
    fov: float,
    num_instances: int,
    num_heldout: int,
    num_validation: int,
) -> DatasetSpec:
    """One instance folder of a collection: the views on the sphere of radius 2.6 and the split (and role)."""
    cams = sphere_views(num_train + num_eval, rng, 2.6, np.zeros(3), min_elevation_deg=-10.0)
    frames = [
        FrameSpec(
            frame_name("train" if i < num_train else "eval", i if i < num_train else i - num_train),
            "train" if i < num_train else "eval",
            make_camera(c, resolution, fov),
            objects,
        )
        for i, c in enumerate(cams)
    ]
    split = "heldout" if k >= num_instances - num_heldout else "train"
    meta = {**meta, "split": split}
    if num_validation and split == "heldout":
        meta["role"] = heldout_role(k, num_instances, num_heldout, num_validation)
    return DatasetSpec("blender", frames, subdir=f"instance_{k:05d}", rgba=True, meta=meta)
