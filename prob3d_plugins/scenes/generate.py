"""Options of each scene kind and :func:`generate`, the library entry point behind ``prob3d-make-scene``."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np
import tyro
from typing_extensions import Annotated

from prob3d_plugins.scenes import kinds
from prob3d_plugins.scenes.errors import SceneError
from prob3d_plugins.scenes.writer import FORMAT_VERSION, WriteStats, check_output, write_datasets

MIN_RESOLUTION, MAX_RESOLUTION = 16, 2048
MAX_VIEWS = 5000


@dataclass
class SceneOptions:
    """Options shared by every scene kind."""

    out: Annotated[Path, tyro.conf.arg(name="output-dir")] = Path("scene")
    """Output folder. Written atomically; must be empty, absent, or hold the same dataset (see --overwrite)."""
    mesh: str = "bunny"
    """Main object: a short name of a pymeshlab sample mesh (bunny, bunny-hires, airplane, airplane-plain, cow,
    bone, cube) or a path to any mesh file trimesh reads."""
    resolution: int = 128
    """Image width and height in pixels (16 to 2048)."""
    seed: int = 0
    """Random seed; the same seed and options give identical files."""
    num_train: int = 40
    """Views of the training capture (per instance for collections)."""
    num_eval: int = 20
    """Views of the evaluation capture (per instance for collections)."""
    fov: float = 50.0
    """Horizontal field of view in degrees."""
    rerun: Optional[Path] = None
    """Also write a rerun recording (.rrd) of cameras, images, depth and back-projected points to this file."""
    overwrite: bool = False
    """Replace an output folder that holds a different dataset (only once the new one is complete)."""
    progress: bool = True
    """Show a progress bar."""

    kind = "static"

    def specs(self) -> list[kinds.DatasetSpec]:
        """The datasets to write."""
        return kinds.static_scene(self.mesh, self.resolution, self.num_train, self.num_eval, self.fov, self.seed)

    def validate(self) -> None:
        """Range checks, each failing with a one-line :class:`SceneError`."""
        if not MIN_RESOLUTION <= self.resolution <= MAX_RESOLUTION:
            raise SceneError(f"--resolution must be in [{MIN_RESOLUTION}, {MAX_RESOLUTION}], got {self.resolution}")
        for flag, value in (("--num-train", self.num_train), ("--num-eval", self.num_eval)):
            if not 1 <= value <= MAX_VIEWS:
                raise SceneError(f"{flag} must be in [1, {MAX_VIEWS}], got {value}")
        if not 5.0 <= self.fov <= 150.0:
            raise SceneError(f"--fov must be in [5, 150] degrees, got {self.fov}")

    def manifest(self) -> dict:
        """What identifies this dataset: the generator version and every option that changes the files."""
        params = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}
        for k in ("out", "rerun", "overwrite", "progress"):
            params.pop(k)
        return {"generator": "prob3d-make-scene", "format_version": FORMAT_VERSION, "kind": self.kind, "params": params}


@dataclass
class StaticOptions(SceneOptions):
    """Static room scene with two captures: a partial hand-held training arc and a different evaluation path
    (higher, closer, the far side). Layout: nerfstudio-data (use ``--eval-mode filename``)."""

    kind = "static"


@dataclass
class DynamicOptions(SceneOptions):
    """An object moving over time in front of a static background, time in [0, 1]. Layout: D-NeRF (``dnerf-data``)."""

    num_train: int = 50
    """Training frames, one time each."""
    fov: float = 40.0
    """Horizontal field of view in degrees."""

    kind = "dynamic"

    def specs(self) -> list[kinds.DatasetSpec]:
        return kinds.dynamic_scene(self.mesh, self.resolution, self.num_train, self.num_eval, self.fov, self.seed)


@dataclass
class AppearanceOptions(SceneOptions):
    """The static scene with per-image exposure, white balance and tint (Phototourism-like). Layout: nerfstudio-data."""

    strength: float = 1.0
    """Scale of the photometric changes (0 gives the static scene)."""

    kind = "appearance"

    def specs(self) -> list[kinds.DatasetSpec]:
        return kinds.appearance_scene(
            self.mesh, self.resolution, self.num_train, self.num_eval, self.fov, self.seed, self.strength
        )


@dataclass
class ObjectRemovalOptions(SceneOptions):
    """The static scene with per-frame foreground masks, renders of the same cameras without the object, and renders
    with the object edited (moved by ``--edit-*``, optionally recoloured): exact ground truth of removal and of the
    transform manipulation. Shadows on by default (``--no-shadows`` to turn them off)."""

    shadows: bool = True
    """Hard shadows of the scene's light (embree shadow rays): the object's shadow falls outside its mask."""
    edit: bool = True
    """Also render every camera with the object edited (``edited/``, ``edited_masks/``, ``edited_depths/``)."""
    edit_translation: tuple[float, float, float] = (0.4, 0.4, 0.0)
    """Translation of the edited object, in world units (the scene is about 4.4 units across)."""
    edit_yaw_deg: float = 30.0
    """Rotation of the edited object about the vertical axis through ``--edit-centre``, in degrees."""
    edit_scale: float = 1.0
    """Uniform scale of the edited object about ``--edit-centre``."""
    edit_centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Centre of the edit's rotation and scale (the object stands on the floor at the origin)."""
    edit_colour: Optional[tuple[float, float, float]] = None
    """A solid RGB albedo in [0, 1] for the edited object (default: keep its material)."""
    num_objects: int = 1
    """Foreground objects (1 to 3): more than one adds solid primitives beside the main object and writes per-frame
    id masks (``object_masks/``, value k = object k) and renders without each object (``object_backgrounds/``);
    the edit then moves the main object only (or ``--edit-object``)."""
    edit_object: int = 1
    """Several objects: which one the edit moves (1 = the main object); its edited masks hold that object only."""

    kind = "object-removal"

    def manifest(self) -> dict:
        out = super().manifest()
        if self.num_objects == 1:  # one object: the manifest (and every file) of scenes made before the option
            out["params"].pop("num_objects")
        if self.edit_object == 1:  # likewise for the edited object
            out["params"].pop("edit_object")
        return out

    def validate(self) -> None:
        super().validate()
        if not 1 <= self.num_objects <= kinds.MAX_OBJECTS:
            raise SceneError(f"--num-objects must be in [1, {kinds.MAX_OBJECTS}], got {self.num_objects}")
        if not 1 <= self.edit_object <= self.num_objects:
            raise SceneError(
                f"--edit-object must be in [1, {self.num_objects}] (--num-objects), got {self.edit_object}"
            )
        if self.edit_scale <= 0:
            raise SceneError(f"--edit-scale must be > 0, got {self.edit_scale}")
        if self.edit_colour is not None and not all(0.0 <= c <= 1.0 for c in self.edit_colour):
            raise SceneError(f"--edit-colour must lie in [0, 1], got {self.edit_colour}")

    def scene_edit(self) -> Optional[kinds.SceneEdit]:
        """The edit rendered as ground truth, or None with ``--no-edit``."""
        if not self.edit:
            return None
        matrix = kinds.edit_matrix(self.edit_translation, self.edit_yaw_deg, self.edit_scale, self.edit_centre)
        colour = None if self.edit_colour is None else np.asarray(self.edit_colour, np.float64)
        return kinds.SceneEdit(matrix, colour)

    def specs(self) -> list[kinds.DatasetSpec]:
        return kinds.object_removal_scene(
            self.mesh,
            self.resolution,
            self.num_train,
            self.num_eval,
            self.fov,
            self.seed,
            self.shadows,
            self.scene_edit(),
            self.num_objects,
            self.edit_object,
        )


@dataclass
class CollectionOptions(SceneOptions):
    """SRN-style collection: instances x views, one Blender folder per instance plus ``collection.json``."""

    meshes: tuple[str, ...] = kinds.COLLECTION_MESHES
    """Mesh pool the instances are drawn from (short names or paths); ``--mesh`` is ignored."""
    num_instances: int = 8
    """Number of object instances."""
    num_heldout: int = 2
    """The last instances are held out (never to be trained on by a multi-scene model)."""
    num_train: int = 24
    """Training views per instance."""
    num_eval: int = 8
    """Evaluation views per instance."""
    resolution: int = 64
    """Image width and height in pixels."""
    fov: float = 35.0
    """Horizontal field of view in degrees."""
    mesh: str = field(default="", repr=False)
    """Unused by collections (see --meshes)."""
    families: tuple[str, ...] = ()
    """Shape families the instances are drawn from, uniformly: ``mesh`` (the --meshes pool), ``primitive`` (a
    trimesh box, sphere, cylinder, cone or torus of random proportions), ``composed`` (2-3 primitives stacked or
    side by side), the last two with random solid, checker or procedural materials. Empty (default): every instance
    is a --meshes mesh, exactly as before this option."""
    num_validation: int = 0
    """Of the --num-heldout held-out instances, the first this many are validation instances (``"role":
    "validation"`` in collection.json: for choosing settings), the others test instances (``"role": "test"``:
    reported only). 0 (default): no roles are written."""
    stratify_heldout: bool = False
    """Give the held-out instances their shape families in turn (the --families order, cycled over the validation
    instances, then again over the test ones) instead of drawing them: validation and test then hold each family as
    equally as their sizes allow, so that a setting chosen on validation meets the same mix of shapes on test. The
    training instances are drawn exactly as without it (the same shapes, colours and views); only the held-out ones
    differ. Needs --families and --num-validation."""
    heldout_seed: Optional[int] = None
    """Draw the held-out instances from a stream of their own, seeded by --seed and this: the training instances
    stay exactly those of the collection without it (a model trained there applies unchanged) and the held-out
    ones are new: a fresh test split for a model whose settings were chosen on the old one."""

    kind = "collection"

    def manifest(self) -> dict:
        """As :meth:`SceneOptions.manifest`, without the options added later while they hold their defaults (so
        a collection made with the defaults is byte-identical to one made before they existed)."""
        doc = super().manifest()
        if not doc["params"]["families"]:
            doc["params"].pop("families")
        if doc["params"]["num_validation"] == 0:
            doc["params"].pop("num_validation")
        if not doc["params"]["stratify_heldout"]:
            doc["params"].pop("stratify_heldout")
        if doc["params"]["heldout_seed"] is None:
            doc["params"].pop("heldout_seed")
        return doc

    def validate(self) -> None:
        super().validate()
        if not 1 <= self.num_instances <= 100_000:
            raise SceneError(f"--num-instances must be in [1, 100000], got {self.num_instances}")
        if not 0 <= self.num_heldout < self.num_instances:
            raise SceneError(f"--num-heldout must be in [0, num_instances), got {self.num_heldout}")
        if not self.meshes:
            raise SceneError("--meshes must name at least one mesh")
        if not 0 <= self.num_validation <= self.num_heldout:
            raise SceneError(
                f"--num-validation must be in [0, num_heldout={self.num_heldout}], got {self.num_validation}"
            )
        for family in self.families:
            if family not in kinds.COLLECTION_FAMILIES:
                raise SceneError(
                    f"unknown --families entry {family!r}; choose from {', '.join(kinds.COLLECTION_FAMILIES)}"
                )
        if self.stratify_heldout and not (self.families and self.num_validation):
            raise SceneError("--stratify-heldout needs --families and --num-validation")

    def specs(self) -> list[kinds.DatasetSpec]:
        return kinds.collection_scene(
            tuple(self.meshes),
            self.resolution,
            self.num_train,
            self.num_eval,
            self.fov,
            self.seed,
            self.num_instances,
            self.num_heldout,
            tuple(self.families),
            self.num_validation,
            self.stratify_heldout,
            self.heldout_seed,
        )


@dataclass
class TwoVideosOptions(SceneOptions):
    """Two hand-held style .mp4 videos of a textured scene along two different paths (``train.mp4``, ``eval.mp4``),
    with camera shake, motion blur and exposure drift, and the exact camera, depth and normals of every frame in
    ``truth/`` (not read by the real-capture path; used to score it). See :mod:`prob3d_plugins.scenes.two_videos`."""

    num_train: int = 120
    """Frames of the training video (``train.mp4``)."""
    num_eval: int = 90
    """Frames of the evaluation video (``eval.mp4``)."""
    fps: float = 30.0
    """Frame rate of both videos."""
    shake: float = 1.0
    """Camera shake scale (slow sway plus hand tremor; 0 = smooth paths)."""
    motion_blur: float = 0.5
    """Shutter open for this fraction of the frame interval (0 = no motion blur)."""
    blur_samples: int = 5
    """Renders averaged per blurred frame."""
    exposure: float = 0.5
    """Auto-exposure drift amplitude in stops (0 = constant exposure)."""

    kind = "two-videos"

    def validate(self) -> None:
        super().validate()
        if self.resolution % 2:
            raise SceneError(f"--resolution must be even for H.264 video, got {self.resolution}")
        if not 0.0 <= self.motion_blur <= 1.0:
            raise SceneError(f"--motion-blur must be in [0, 1], got {self.motion_blur}")
        if not 1 <= self.blur_samples <= 64:
            raise SceneError(f"--blur-samples must be in [1, 64], got {self.blur_samples}")
        if self.fps <= 0:
            raise SceneError(f"--fps must be positive, got {self.fps}")

    def write(self, manifest: dict) -> WriteStats:
        """Render and write the videos and their truth (see :func:`prob3d_plugins.scenes.two_videos.write_scene`)."""
        from prob3d_plugins.scenes import two_videos

        effects = two_videos.CaptureEffects(self.shake, self.motion_blur, self.blur_samples, self.exposure)
        return two_videos.write_scene(
            Path(self.out),
            manifest,
            self.mesh,
            self.resolution,
            self.num_train,
            self.num_eval,
            self.fov,
            self.seed,
            self.fps,
            effects,
            overwrite=self.overwrite,
            progress=self.progress,
        )


AnyOptions = Union[
    StaticOptions, DynamicOptions, AppearanceOptions, ObjectRemovalOptions, CollectionOptions, TwoVideosOptions
]

KINDS: dict[str, type[SceneOptions]] = {
    "static": StaticOptions,
    "dynamic": DynamicOptions,
    "appearance": AppearanceOptions,
    "object-removal": ObjectRemovalOptions,
    "collection": CollectionOptions,
    "two-videos": TwoVideosOptions,
}


def generate(options: SceneOptions) -> WriteStats:
    """Validate the options, build the scene and write the dataset (atomically). Raises :class:`SceneError`."""
    options.validate()
    manifest = options.manifest()
    out = Path(options.out)
    if check_output(out, manifest, options.overwrite):  # cheap exit before loading meshes
        return WriteStats(out, 0, 0, 0.0, skipped=True)
    if isinstance(options, TwoVideosOptions):  # videos + truth: its own writer
        return options.write(manifest)
    specs = options.specs()
    extra = None
    if isinstance(options, CollectionOptions):
        extra = {
            "collection.json": {
                "instances": [{"path": s.subdir, **s.meta} for s in specs],
                "layout": "blender",
                "views_per_instance": {"train": options.num_train, "eval": options.num_eval},
            }
        }
    return write_datasets(
        out,
        specs,
        manifest,
        overwrite=options.overwrite,
        rerun_path=options.rerun,
        extra_root_files=extra,
        progress=options.progress,
    )
