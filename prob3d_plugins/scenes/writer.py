"""Render :class:`DatasetSpec` lists and write them in layouts that nerfstudio's own parsers read.

Files per frame (``NAME`` = ``frame_train_XXXXX`` or ``frame_eval_XXXXX``):

- image: ``images/NAME.png`` (nerfstudio layout, RGB) or ``train|test/NAME.png`` (Blender layout, RGBA);
- depth: ``depths/NAME.npy``, float32 (H, W) **z-depth** in scene units (the transforms' units), 0 where no surface;
- normals: ``normals/NAME.npy``, float32 (H, W, 3) world-space unit normals, 0 where no surface;
- foreground mask: ``masks/NAME.png``, uint8 0/255, under the frame key ``foreground_mask_path`` (nerfstudio's
  own ``mask_path`` means "only sample here", so we deliberately do not use it);
- object removal only: ``backgrounds/NAME.png`` and ``background_depths/NAME.npy`` (the same camera without the
  foreground objects), under ``background_file_path`` / ``background_depth_file_path``; with an edit, also
  ``edited/NAME.png``, ``edited_depths/NAME.npy`` and ``edited_masks/NAME.png`` (the same camera with the foreground
  moved/recoloured by the edit recorded under ``prob3d.edit``), under ``edited_file_path`` /
  ``edited_depth_file_path`` / ``edited_mask_path``;
- several-object scenes (``--num-objects`` > 1) only: ``object_masks/NAME.png`` (uint8 id mask: value k = object k,
  0 = background) under ``object_mask_path``, and ``object_backgrounds/NAME_k.png`` (the same camera without object
  k) under ``object_background_file_paths`` (a list, object 1 first).

With nerfstudio-data, read depth with ``--depth-unit-scale-factor 1`` (its default 1e-3 assumes millimetres); the
parser then rescales it together with the poses. A dataset is written to a temporary sibling folder and moved into
place only when complete; ``prob3d_scene.json`` at the root records the generator's options so that a rerun with the
same options is a no-op and a different dataset is never silently overwritten.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from prob3d_plugins.common.files import atomic_folder, save_png
from prob3d_plugins.common.progress import progress_bar
from prob3d_plugins.scenes.errors import SceneError
from prob3d_plugins.scenes.kinds import DatasetSpec, FrameSpec
from prob3d_plugins.scenes.render import RenderOutput, render

MANIFEST = "prob3d_scene.json"
FORMAT_VERSION = 1
DEPTH_CONVENTION = {
    "depth": "z-depth along the camera's optical axis, float32 .npy, scene units (same as transform_matrix), 0 = no surface",
    "normals": "world-space unit normals facing the camera, float32 .npy (H, W, 3), 0 = no surface",
    "camera": "transform_matrix is camera-to-world with OpenGL axes (nerfstudio/Blender convention)",
}


@dataclass
class WriteStats:
    """What a write did."""

    out: Path
    """The dataset folder."""
    frames: int
    """Frames rendered (0 if the dataset was already up to date)."""
    rays: int
    """Primary rays cast."""
    seconds: float
    """Rendering wall time."""
    skipped: bool = False
    """True when the folder already held this exact dataset."""


def check_output(out: Path, manifest: dict, overwrite: bool) -> bool:
    """Decide what to do with an existing output folder. Returns True when it already holds this dataset."""
    if not out.exists():
        return False
    if not out.is_dir():
        raise SceneError(f"output path {out} exists and is not a folder")
    if not any(out.iterdir()):
        return False
    existing = out / MANIFEST
    if existing.is_file():
        try:
            old = json.loads(existing.read_text())
        except (OSError, json.JSONDecodeError):
            old = None
        if old == json.loads(json.dumps(manifest)):  # as stored: tuples are JSON lists
            return True
        if not overwrite:
            kind = old.get("kind") if isinstance(old, dict) else "unknown"
            raise SceneError(
                f"{out} already holds a different dataset (kind={kind}); pass --overwrite or choose another --output-dir"
            )
        return False
    if not overwrite:
        raise SceneError(
            f"{out} is not empty and holds no prob3d dataset; choose another --output-dir (or --overwrite)"
        )
    return False


def write_datasets(
    out: Path,
    specs: Sequence[DatasetSpec],
    manifest: dict,
    overwrite: bool = False,
    rerun_path: Optional[Path] = None,
    extra_root_files: Optional[dict[str, Any]] = None,
    progress: bool = True,
) -> WriteStats:
    """Render every frame of ``specs`` and write them under ``out`` atomically (see the module docstring)."""
    out = Path(out)
    if check_output(out, manifest, overwrite):
        return WriteStats(out, 0, 0, 0.0, skipped=True)
    total = sum(len(s.frames) for s in specs)
    rays = 0
    start = time.perf_counter()
    with atomic_folder(out) as tmp:
        recorder = RerunLog(rerun_path) if rerun_path is not None else None
        with progress_bar(progress, label="rendering") as bar:
            task = bar.add_task("frames", total=total)
            for spec in specs:
                root = tmp / spec.subdir if spec.subdir else tmp
                root.mkdir(parents=True, exist_ok=True)
                records = []
                for frame in spec.frames:
                    records.append(_write_frame(root, spec, frame, recorder))
                    rays += (
                        frame.camera.width
                        * frame.camera.height
                        * (
                            1
                            + int(spec.background_without_foreground)
                            + int(spec.edit is not None)
                            + len(spec.object_names)
                        )
                    )
                    bar.advance(task)
                _write_transforms(root, spec, records)
        seconds = time.perf_counter() - start
        for name, content in (extra_root_files or {}).items():
            (tmp / name).write_text(json.dumps(content, indent=2))
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))
        if recorder is not None:
            recorder.close()
    return WriteStats(out, total, rays, seconds)


def _apply_appearance(rgb: np.ndarray, appearance: Optional[dict]) -> np.ndarray:
    """Image = clip(render * exposure * white_balance + tint)."""
    if not appearance:
        return rgb
    gain = appearance["exposure"] * np.asarray(appearance["white_balance"], np.float32)
    return np.clip(rgb * gain + np.asarray(appearance["tint"], np.float32), 0.0, 1.0)


def _write_frame(root: Path, spec: DatasetSpec, frame: FrameSpec, recorder: Optional[RerunLog]) -> dict:
    """Render one frame, write its files and return its transforms entry."""
    background = (1.0, 1.0, 1.0)
    result = render(frame.objects, frame.camera, background=background, shadows=spec.shadows)
    rgb = _apply_appearance(result.rgb, frame.appearance)
    if spec.layout == "blender":
        image_rel = f"{'train' if frame.split == 'train' else 'test'}/{frame.name}.png"
    else:
        image_rel = f"images/{frame.name}.png"
    paths = {
        "image": image_rel,
        "depth": f"depths/{frame.name}.npy",
        "normal": f"normals/{frame.name}.npy",
        "mask": f"masks/{frame.name}.png",
    }
    for rel in paths.values():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
    image = np.concatenate([rgb, result.alpha[..., None].astype(np.float32)], axis=-1) if spec.rgba else rgb
    save_png(root / paths["image"], image)
    np.save(root / paths["depth"], result.depth)
    np.save(root / paths["normal"], result.normal)
    save_png(root / paths["mask"], result.mask_of(frame.objects))
    entry: dict[str, Any] = {
        "file_path": paths["image"] if spec.layout == "nerfstudio" else "./" + paths["image"][: -len(".png")],
        "transform_matrix": frame.camera.c2w.tolist(),
        "depth_file_path": paths["depth"],
        "normal_file_path": paths["normal"],
        "foreground_mask_path": paths["mask"],
        "split": frame.split,
    }
    if spec.layout == "nerfstudio":
        entry.update(frame.camera.to_json())
    if frame.time is not None:
        entry["time"] = frame.time
    if frame.appearance is not None:
        entry["appearance"] = frame.appearance
    if spec.background_without_foreground:
        bg = render(
            [o for o in frame.objects if not o.foreground], frame.camera, background=background, shadows=spec.shadows
        )
        for key, rel in (
            ("background_file_path", f"backgrounds/{frame.name}.png"),
            ("background_depth_file_path", f"background_depths/{frame.name}.npy"),
        ):
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            entry[key] = rel
        save_png(root / entry["background_file_path"], bg.rgb)
        np.save(root / entry["background_depth_file_path"], bg.depth)
    if spec.object_names:
        _write_objects(root, spec, frame, result, entry, background)
    if spec.edit is not None:
        edited_objects = spec.edit.apply(frame.objects)
        ed = render(edited_objects, frame.camera, background=background, shadows=spec.shadows)
        for key, rel in (
            ("edited_file_path", f"edited/{frame.name}.png"),
            ("edited_depth_file_path", f"edited_depths/{frame.name}.npy"),
            ("edited_mask_path", f"edited_masks/{frame.name}.png"),
        ):
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            entry[key] = rel
        save_png(root / entry["edited_file_path"], _apply_appearance(ed.rgb, frame.appearance))
        np.save(root / entry["edited_depth_file_path"], ed.depth)
        named = spec.edit.objects  # several objects: the edited masks hold the edited object(s) only
        shown = [o if named is None or o.name in named else o.placed(o.pose, foreground=False) for o in edited_objects]
        save_png(root / entry["edited_mask_path"], ed.mask_of(shown))
    if recorder is not None:
        recorder.log_frame(spec.subdir, frame, rgb, result)
    return entry


def _write_objects(
    root: Path, spec: DatasetSpec, frame: FrameSpec, result: RenderOutput, entry: dict[str, Any], background: tuple
) -> None:
    """Several-object scenes: the id mask (``object_masks/NAME.png``, uint8, value k = object k, 0 = background) and
    one render per object without it (``object_backgrounds/NAME_k.png``)."""
    names = {o.name: i for i, o in enumerate(frame.objects)}
    ids = np.zeros(result.object_id.shape, np.uint8)
    for k, name in enumerate(spec.object_names, start=1):
        ids[result.object_id == names[name]] = k
    rel = f"object_masks/{frame.name}.png"
    save_png(root / rel, ids)  # uint8 ids are written as they are
    entry["object_mask_path"] = rel
    entry["object_background_file_paths"] = []
    for k, name in enumerate(spec.object_names, start=1):
        without = render(
            [o for o in frame.objects if o.name != name], frame.camera, background=background, shadows=spec.shadows
        )
        rel = f"object_backgrounds/{frame.name}_{k}.png"
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        save_png(root / rel, _apply_appearance(without.rgb, frame.appearance))
        entry["object_background_file_paths"].append(rel)


def _write_transforms(root: Path, spec: DatasetSpec, records: list[dict]) -> None:
    """Write ``transforms.json`` (nerfstudio layout) or ``transforms_{train,val,test}.json`` (Blender layout)."""
    meta = {"prob3d": {**DEPTH_CONVENTION, **spec.meta}}
    if spec.colmap:
        _write_colmap(root, spec, records)
    if spec.layout == "nerfstudio":
        cam = spec.frames[0].camera
        doc = {
            "camera_model": "OPENCV",
            **cam.to_json(),
            "k1": 0.0,
            "k2": 0.0,
            "p1": 0.0,
            "p2": 0.0,
            **meta,
            "frames": records,
        }
        (root / "transforms.json").write_text(json.dumps(doc, indent=2))
        return
    cam = spec.frames[0].camera
    camera_angle_x = float(2 * np.arctan(0.5 * cam.width / cam.fx))
    train = [r for r in records if r["split"] == "train"]
    test = [r for r in records if r["split"] == "eval"]
    for split, frames in (("train", train), ("val", test), ("test", test)):
        doc = {"camera_angle_x": camera_angle_x, **meta, "frames": frames}
        (root / f"transforms_{split}.json").write_text(json.dumps(doc, indent=2))


def _write_colmap(root: Path, spec: DatasetSpec, records: list[dict]) -> None:
    """The Phototourism layout: a COLMAP model (one PINHOLE camera per image, world-to-camera OpenCV poses) in
    ``dense/sparse`` and ``dense/images`` linking to ``images``. Its train/test split is nerfstudio's own
    (``train_split_fraction``), not our capture split."""
    from nerfstudio.data.utils.colmap_parsing_utils import Camera as ColmapCamera
    from nerfstudio.data.utils.colmap_parsing_utils import Image as ColmapImage
    from nerfstudio.data.utils.colmap_parsing_utils import rotmat2qvec, write_cameras_binary, write_images_binary

    sparse = root / "dense" / "sparse"
    sparse.mkdir(parents=True)
    (root / "dense" / "images").symlink_to(Path("..") / "images", target_is_directory=True)
    cameras, images = {}, {}
    for i, (frame, record) in enumerate(zip(spec.frames, records, strict=True), start=1):
        cam = frame.camera
        cameras[i] = ColmapCamera(
            id=i, model="PINHOLE", width=cam.width, height=cam.height, params=np.array([cam.fx, cam.fy, cam.cx, cam.cy])
        )
        c2w = cam.c2w @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL -> OpenCV axes
        w2c = np.linalg.inv(c2w)
        images[i] = ColmapImage(
            id=i,
            qvec=rotmat2qvec(w2c[:3, :3]),
            tvec=w2c[:3, 3],
            camera_id=i,
            name=Path(record["file_path"]).name,
            xys=np.zeros((0, 2)),
            point3D_ids=np.zeros(0, dtype=np.int64),
        )
    write_cameras_binary(cameras, sparse / "cameras.bin")
    write_images_binary(images, sparse / "images.bin")


class RerunLog:
    """A rerun recording of cameras, images, depth and the back-projected point cloud, saved to an ``.rrd`` file."""

    def __init__(self, path: Path, point_stride: int = 4) -> None:
        import rerun as rr

        self.rr = rr
        self.path = Path(path)
        self.stride = point_stride
        self.rec = rr.RecordingStream("prob3d_scene")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec.save(str(self.path))
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.index = 0

    def log_frame(self, group: str, frame: FrameSpec, rgb: np.ndarray, result: RenderOutput) -> None:
        """Log one frame's camera, image, depth and coloured points."""
        rr = self.rr
        cam = frame.camera
        base = f"world/{group + '/' if group else ''}{frame.split}/{frame.name}"
        self.rec.set_time("frame", sequence=self.index)
        self.index += 1
        self.rec.log(base, rr.Transform3D(translation=cam.c2w[:3, 3], mat3x3=cam.c2w[:3, :3]), static=True)
        self.rec.log(
            base + "/image",
            rr.Pinhole(
                focal_length=[cam.fx, cam.fy],
                principal_point=[cam.cx, cam.cy],
                width=cam.width,
                height=cam.height,
                camera_xyz=rr.ViewCoordinates.RUB,
            ),
            static=True,
        )
        self.rec.log(base + "/image/rgb", rr.Image((np.clip(rgb, 0, 1) * 255).astype(np.uint8)), static=True)
        self.rec.log(base + "/image/depth", rr.DepthImage(result.depth, meter=1.0), static=True)
        sl = (slice(None, None, self.stride), slice(None, None, self.stride))
        hit = result.alpha[sl].reshape(-1)
        depth = np.zeros_like(result.depth)
        depth[sl] = result.depth[sl]
        points = cam.backproject(depth).reshape(cam.height, cam.width, 3)[sl].reshape(-1, 3)[hit]
        colors = (rgb[sl].reshape(-1, 3)[hit] * 255).astype(np.uint8)
        self.rec.log(
            f"world/points/{group + '/' if group else ''}{frame.name}", rr.Points3D(points, colors=colors, radii=0.005)
        )

    def close(self) -> None:
        """Flush and close the recording file."""
        self.rec.flush()
        self.rec.disconnect()
