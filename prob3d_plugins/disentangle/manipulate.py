"""The manipulations of a trained ``disentangled-nerf`` run (thesis 6.2) as library calls: the task settings
(:class:`Remove`, :class:`Transform`, :class:`Camouflage`, :class:`NonNegative`, :class:`Semantic`, each a
:class:`Common` plus its own options), :func:`build_renderer` (a task's renderer and optimised edit) and :func:`run`
(render a task for the chosen cameras into :func:`output_dir`, scored against a toy scene's exact ground truth with
``evaluate``). ``prob3d-manipulate TASK`` parses these settings and calls :func:`run`; its ``--help`` lists the
outputs.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal, Optional, Tuple, Union

import numpy as np
import torch

from prob3d_plugins.common.errors import DataError
from prob3d_plugins.common.files import atomic_folder, save_png
from prob3d_plugins.common.progress import progress_bar
from prob3d_plugins.common.runs import check_load_config, load_pipeline

__all__ = [
    "TASKS",
    "TASK_NAMES",
    "Camouflage",
    "Common",
    "NonNegative",
    "ObjectTruth",
    "Remove",
    "Semantic",
    "Task",
    "Transform",
    "build_renderer",
    "output_dir",
    "run",
]


@dataclass
class Common:
    """Options shared by every task (they follow the task name on the command line)."""

    load_config: Path
    """The ``config.yml`` of a trained disentangled-nerf run."""
    output_dir: Optional[Path] = None
    """Output folder (default: RUN/manipulations/TASK)."""
    cameras: Literal["eval", "train"] = "eval"
    """Which dataset cameras to render (ignored with --camera-path)."""
    camera_path: Optional[Path] = None
    """A camera path JSON (as written by the viewer, for ``ns-render camera-path``)."""
    max_frames: Optional[int] = None
    """Render at most this many frames."""
    video: bool = False
    """Also write rgb.mp4 (H.264, browser-playable)."""
    fps: float = 10.0
    """Video frame rate."""
    seed: int = 0
    """Seed of the optimised edits."""
    overwrite: bool = False
    """Replace an existing output folder."""
    progress: bool = True
    """Show progress bars (the edit's optimisation and the frame loop; ``--no-progress`` for logs)."""
    object: int = 1
    """Which object to edit (several-object scenes, ids from 1): its foreground is the full volume minus the
    background volume trained without that object's pixels."""
    evaluate: bool = False
    """Score the renders against the scene's exact ground truth (toy ``object-removal`` scenes): PSNR/SSIM inside
    the object's mask (``remove``, ``camouflage``: against the background renders) or inside the union of the old
    and new masks (``transform --scene-edit``: against the edited renders), and PSNR of the whole image."""


@dataclass
class Remove(Common):
    """Object removal: render the background volume alone."""


@dataclass
class Transform(Common):
    """Move the foreground by ``T(x) = s R (x - c) + c + t``; samples are evaluated at T^-1(p) and recombined (eq 6.3)."""

    translation: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Translation t, in the model's (dataparser) coordinates."""
    rotation_deg: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Rotation about x, y, z (degrees, applied in that order)."""
    scale: float = 1.0
    """Uniform scale s."""
    centre: Optional[Tuple[float, float, float]] = None
    """Centre c of rotation and scaling; default: the centre of the object's box (its training masks' visual hull)."""
    scene_edit: bool = False
    """Use the edit the scene recorded (``prob3d.edit`` of a toy ``object-removal`` scene, mapped into the model's
    coordinates) instead of --translation/--rotation-deg/--scale/--centre; needed for --evaluate."""
    composite: Optional[Literal["signed", "occlusion"]] = None
    """``occlusion`` (the default for every transform but the identity): the moved object hides what is behind its
    new place; ``signed`` (the default for the identity): eq 6.3 as written, exact for the object in place. See
    ``prob3d_plugins/disentangle/volume_mixing.py``."""
    edit_sampling: bool = True
    """Add samples where rays cross the moved object's box (its training masks' visual hull, moved by T), so a
    moved object is sampled as densely as in place; pixels whose rays miss that box are the same as without it."""
    edit_samples: int = 32
    """Samples added per ray across the moved box (with --edit-sampling)."""
    confine: bool = False
    """Our variant, not the thesis': move only the foreground inside the object's box, and leave the pixels whose
    rays cross neither the box nor the moved box exactly as the full render. Off by default: the thesis moves all of
    eq 6.2's foreground, floaters and volume disagreements too (on a trained toy scene confining gains 0.5 dB on the
    whole image and loses 0.36 dB inside the object's region with the occlusion composite; see
    ``docs/methods/disentangle.md``)."""


@dataclass
class Camouflage(Common):
    """Fix the foreground's weights and optimise its colours so the composite looks like the background (eq 6.4)."""

    steps: int = 300
    """Optimisation steps."""
    rays: int = 1024
    """Training-camera rays per step."""
    lr: float = 1e-2
    """Adam learning rate."""
    view_dependent: bool = False
    """The new colours also depend on the view direction (a colour field with a direction input)."""


@dataclass
class NonNegative(Common):
    """Learn a residual volume that only adds light so that full + residual looks like the background (eq 6.5)."""

    steps: int = 300
    """Optimisation steps."""
    rays: int = 1024
    """Training-camera rays per step."""
    lr: float = 1e-2
    """Adam learning rate."""


@dataclass
class Semantic(Common):
    """CLIP-guided editing of the foreground's colours towards a text prompt (eqs 6.6-6.8)."""

    prompt: str = ""
    """Target text, e.g. "a strawberry"."""
    steps: int = 200
    """Optimisation steps (one rendered training view each)."""
    resolution: int = 64
    """Longer image side of the views rendered for CLIP."""
    lr: float = 1e-2
    """Adam learning rate."""
    view_dependent: bool = False
    """The new colours also depend on the view direction (a colour field with a direction input)."""
    clip_model: str = "ViT-B-32"
    """open_clip architecture, or ``tiny-random`` (a tiny random encoder for smoke tests)."""
    clip_weights: Optional[Path] = None
    """Local CLIP checkpoint (else ``$PROB3D_CLIP_WEIGHTS``); nothing is downloaded."""


TASKS = {
    "remove": Remove,
    "transform": Transform,
    "camouflage": Camouflage,
    "non-negative": NonNegative,
    "semantic": Semantic,
}
"""Subcommand name -> options class."""
TASK_NAMES = {cls: name for name, cls in TASKS.items()}
Task = Union[Remove, Transform, Camouflage, NonNegative, Semantic]
"""A parsed task (its class says which, its fields hold the options)."""


def output_dir(task: Task) -> Path:
    """Where ``task`` writes: ``--output-dir``, or ``RUN/manipulations/TASK`` beside the run's config."""
    return (
        task.output_dir
        if task.output_dir is not None
        else task.load_config.parent / "manipulations" / TASK_NAMES[type(task)]
    )


def _render_cameras(task: Task, pipeline):
    from nerfstudio.cameras.camera_paths import get_path_from_json

    if task.camera_path is not None:
        cams = get_path_from_json(json.loads(task.camera_path.read_text()))
    elif task.cameras == "train":
        cams = pipeline.datamanager.train_dataset.cameras
    else:
        cams = pipeline.datamanager.eval_dataset.cameras
    return cams


def build_renderer(task, model, train_cameras, seed: int = 0, progress: bool = True, scene_edit=None, object_box=None):
    """The renderer of a task (and, for optimised edits, its EditResult). ``scene_edit``: the scene's recorded edit
    in model coordinates (a ``Similarity``), for ``transform --scene-edit``. ``object_box``: ``(box, source)`` of the
    edited object (:func:`prob3d_plugins.disentangle.bounds.object_bounds`; default: the trained volumes'
    ``foreground_bounds``)."""
    from prob3d_plugins.disentangle import tasks as T
    from prob3d_plugins.disentangle.volume_mixing import Similarity

    T.check_model(model)
    if isinstance(task, Remove):
        return T.removal_renderer(model), None, {}
    if isinstance(task, Transform):
        from prob3d_plugins.disentangle.volume_mixing import default_composite

        bounds, bounds_from = (
            object_box if object_box is not None else (T.foreground_bounds(model), "foreground density")
        )
        if task.edit_samples < 1:
            raise T.ManipulationError(f"--edit-samples must be >= 1, got {task.edit_samples}")
        if task.scene_edit:
            if scene_edit is None:
                raise T.ManipulationError(
                    "--scene-edit: this scene records no edit (make it with prob3d-make-scene object-removal)"
                )
            transform, centre = scene_edit, None
        else:
            centre = task.centre
            if centre is None:
                centre = tuple(bounds.mean(dim=0).tolist()) if bounds is not None else (0.0, 0.0, 0.0)
            transform = Similarity.from_params(task.translation, task.rotation_deg, task.scale, centre)
        outside = T.warn_if_outside(model, transform, bounds)
        composite = task.composite if task.composite is not None else default_composite(transform)
        info = {
            "centre": None if centre is None else list(centre),
            "outside_scene_box": outside,
            "object_bounds": None if bounds is None else bounds.tolist(),
            "object_bounds_from": bounds_from,
            "composite": composite,
            "edit_sampling": task.edit_sampling,
            "edit_samples": task.edit_samples,
            "confine": task.confine,
            "transform_matrix": transform.matrix().tolist(),
        }
        renderer = T.transform_renderer(
            model, transform, composite, bounds, task.edit_sampling, task.edit_samples, task.confine
        )
        return renderer, None, info
    if isinstance(task, Camouflage):
        res = T.camouflage(model, train_cameras, task.steps, task.rays, task.lr, seed, progress, task.view_dependent)
        return res.renderer, res, {}
    if isinstance(task, NonNegative):
        res = T.non_negative(model, train_cameras, task.steps, task.rays, task.lr, seed, progress)
        return res.renderer, res, {}
    if isinstance(task, Semantic):
        from prob3d_plugins.disentangle.clip_model import load_clip

        encoder = load_clip(task.clip_model, task.clip_weights, device=str(model.device))
        res = T.semantic(
            model,
            train_cameras,
            encoder,
            task.prompt,
            task.steps,
            task.resolution,
            task.lr,
            seed,
            progress,
            task.view_dependent,
        )
        return res.renderer, res, {}
    raise T.ManipulationError(f"unknown task {task!r}")


def _ground_truth(task: Task, pipeline):
    """The exact ground truth of the task on the chosen dataset cameras (``--evaluate``)."""
    from prob3d_plugins.disentangle.removal_metrics import EditTruth
    from prob3d_plugins.disentangle.tasks import ManipulationError

    if task.camera_path is not None:
        raise ManipulationError("--evaluate needs dataset cameras (--cameras eval|train), not --camera-path")
    if isinstance(task, Transform):
        if not task.scene_edit:
            raise ManipulationError("transform --evaluate scores against the scene's edited renders: add --scene-edit")
        kind = "edited"
    elif isinstance(task, (Remove, Camouflage)):
        kind = "background"
    else:
        raise ManipulationError(f"--evaluate is for remove, transform and camouflage, not {TASK_NAMES[type(task)]}")
    dataset = pipeline.datamanager.train_dataset if task.cameras == "train" else pipeline.datamanager.eval_dataset
    metadata = dataset._dataparser_outputs.metadata
    if int(metadata.get("num_objects", 1)) > 1:
        if kind == "background":
            return ObjectTruth.removal(metadata, task.object)
        return ObjectTruth.edit(metadata, task.object)
    return EditTruth.from_metadata(metadata, kind)


@dataclass
class ObjectTruth:
    """Several-object scenes: exact renders scored inside one object's masks (``remove``/``camouflage`` of object
    k: the render without it, inside its mask; ``transform --scene-edit`` of object k: the render with it edited,
    inside the union of its old and new masks)."""

    images: list
    """Per camera, the exact render."""
    regions: list
    """Per camera, the masks whose union is scored: ``prob3d-masked``'s ``(path, id)`` sources or mask paths."""
    against: str = "background without the object"
    """What the renders are compared with."""
    region: str = "the object's mask"
    """The scored region."""

    @classmethod
    def removal(cls, metadata: dict, object_id: int) -> ObjectTruth:
        """The renders without object ``object_id``; ValueError naming what the scene lacks."""
        images = metadata.get("object_background_filenames")
        if images is None:
            raise DataError(
                "--evaluate: this scene has no renders without each object (make it with prob3d-make-scene "
                "object-removal --num-objects K)"
            )
        return cls(
            [per[object_id - 1] for per in images], [[per[object_id - 1]] for per in metadata["object_mask_sources"]]
        )

    @classmethod
    def edit(cls, metadata: dict, object_id: int) -> ObjectTruth:
        """The renders with the scene's edit, when it moves object ``object_id``; ValueError otherwise."""
        from prob3d_plugins.disentangle.tasks import ManipulationError

        edit = metadata.get("scene_edit")
        images, new = metadata.get("edited_filenames"), metadata.get("edited_mask_filenames")
        if edit is None or images is None or new is None:
            raise DataError(
                "--evaluate: this scene has no exact renders of the edited object (make it with prob3d-make-scene "
                "object-removal, whose --edit is on by default)"
            )
        moved = list(edit.get("object_ids", [1]))
        if object_id not in moved:
            raise ManipulationError(
                f"transform --evaluate --object {object_id}: the scene's edit moves object(s) "
                f"{', '.join(map(str, moved))} (make the scene with --edit-object {object_id})"
            )
        old = [per[object_id - 1] for per in metadata["object_mask_sources"]]
        return cls(
            list(images),
            [[a, b] for a, b in zip(old, new, strict=True)],
            "edited",
            "union of the object's old and new masks",
        )

    def score(self, index: int, pred: np.ndarray) -> dict:
        """PSNR / SSIM of ``pred`` (``[H, W, 3]``) inside the region of camera ``index``, and whole-image PSNR."""
        import cv2
        from PIL import Image

        from prob3d_plugins.common.image_metrics import psnr
        from prob3d_plugins.disentangle.dataparser import read_mask, read_object_mask
        from prob3d_plugins.disentangle.removal_metrics import region_metrics

        with Image.open(self.images[index]) as im:
            gt = np.asarray(im.convert("RGB")).astype(np.float32) / 255.0
        if gt.shape != pred.shape:
            raise DataError(
                f"{Path(self.images[index]).name}: ground truth is {gt.shape[1]}x{gt.shape[0]} but the render is "
                f"{pred.shape[1]}x{pred.shape[0]} (evaluate at the scene's resolution)"
            )
        region = np.zeros(gt.shape[:2], dtype=bool)
        for source in self.regions[index]:
            mask = read_object_mask(source) if isinstance(source, tuple) else read_mask(Path(source))
            if mask.shape != region.shape:
                mask = cv2.resize(mask.astype(np.uint8), gt.shape[1::-1], interpolation=cv2.INTER_NEAREST) > 0
            region |= mask
        out = region_metrics(pred, gt, region)
        out["psnr_image"] = psnr(np.clip(pred, 0, 1), gt)
        out["region_pixels"] = int(region.sum())
        return out


def run(task: Task) -> dict:
    """Render the task for the chosen cameras; returns the ``manipulation.json`` content."""
    from nerfstudio.utils import colormaps

    from prob3d_plugins.disentangle.tasks import ManipulationError, render_image

    name = TASK_NAMES[type(task)]
    out = output_dir(task)
    check_load_config(task.load_config)
    if out.exists() and any(out.iterdir()) and not task.overwrite:
        raise ManipulationError(f"{out} already holds outputs; pass --overwrite to replace them")
    if isinstance(task, Semantic):  # fail before loading the run
        from prob3d_plugins.disentangle.clip_model import TINY, resolve_weights

        if not task.prompt.strip():
            raise ManipulationError("semantic editing needs a non-empty --prompt")
        if task.clip_model != TINY:
            resolve_weights(task.clip_weights, task.clip_model)
    pipeline = load_pipeline(task.load_config, "test")
    model = pipeline.model
    from prob3d_plugins.disentangle.tasks import check_model

    check_model(model)
    try:
        model.set_active_object(task.object)
    except ValueError as err:
        raise ManipulationError(f"--object {task.object}: {err}") from err
    cams = _render_cameras(task, pipeline).to(model.device)
    train_cams = pipeline.datamanager.train_dataset.cameras.to(model.device)
    from prob3d_plugins.disentangle.removal_metrics import scene_edit_in_model_frame

    dp_outputs = pipeline.datamanager.train_dataparser_outputs
    scene_edit = scene_edit_in_model_frame(dp_outputs)
    truth = None
    if task.evaluate:
        truth = _ground_truth(task, pipeline)
    object_box = None
    if isinstance(task, Transform):
        from prob3d_plugins.disentangle.bounds import object_bounds

        object_box = object_bounds(model, pipeline.datamanager.train_dataset, task.object)
    t0 = time.perf_counter()
    renderer, edit, info = build_renderer(
        task, model, train_cams, task.seed, task.progress, scene_edit=scene_edit, object_box=object_box
    )
    optimise_s = time.perf_counter() - t0
    n = len(cams) if task.max_frames is None else min(len(cams), task.max_frames)
    if n == 0:
        raise ManipulationError("no cameras to render")
    out.parent.mkdir(parents=True, exist_ok=True)
    frame_seconds = []
    frames = []
    scores: list = []
    with atomic_folder(out) as tmp:  # moved into place when complete
        for sub in ("rgb", "depth", "disparity"):
            (tmp / sub).mkdir(parents=True)
        with progress_bar(task.progress) as bar:
            frames_task = bar.add_task(f"{name} frames", total=n)
            for i in range(n):
                t = time.perf_counter()
                with torch.no_grad():
                    img = render_image(renderer, model, cams, i)
                frame_seconds.append(time.perf_counter() - t)
                rgb = img["rgb"].cpu().numpy()
                depth = img["depth"].cpu().numpy()[..., 0]
                save_png(tmp / "rgb" / f"{i:05d}.png", rgb)
                np.save(tmp / "depth" / f"{i:05d}.npy", depth.astype(np.float32))
                disp = colormaps.apply_depth_colormap(img["depth"].cpu(), accumulation=img["accumulation"].cpu())
                save_png(tmp / "disparity" / f"{i:05d}.png", disp.numpy())
                for key in ("rgb_foreground", "rgb_residual"):
                    if key in img:
                        (tmp / key).mkdir(exist_ok=True)
                        save_png(tmp / key / f"{i:05d}.png", img[key].cpu().numpy())
                frames.append((rgb * 255).astype(np.uint8))
                if truth is not None:
                    scores.append(truth.score(i, rgb))
                bar.advance(frames_task)
        if task.video:
            from prob3d_plugins.common.video import write_h264

            write_h264(tmp / "rgb.mp4", frames, task.fps)
        if edit is not None:
            torch.save(edit.field.state_dict(), tmp / "edit.pt")
        report = {
            "task": name,
            "parameters": asdict(task),
            "config": str(task.load_config),
            "cameras": str(task.camera_path) if task.camera_path else task.cameras,
            "frames": n,
            "seconds_per_frame": float(np.mean(frame_seconds)),
            "optimise_seconds": optimise_s,
            "losses": None
            if edit is None
            else {"first": edit.losses[0], "last": edit.losses[-1], "steps": len(edit.losses)},
            **info,
        }
        if truth is not None:
            from prob3d_plugins.disentangle.removal_metrics import summarise_scores

            report["evaluation"] = {
                "against": truth.against,
                "region": truth.region,
                **summarise_scores(scores),
                "per_frame": scores,
            }
        (tmp / "manipulation.json").write_text(json.dumps(report, indent=2, default=str))
    return report
