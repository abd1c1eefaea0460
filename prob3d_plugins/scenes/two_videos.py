"""``prob3d-make-scene two-videos``: two hand-held style ``.mp4`` captures of a textured scene, with exact truth.

What a real user has is two videos; what we need to score the real-capture path is the truth behind them. This kind
renders both:

- ``train.mp4`` and ``eval.mp4``: two videos along two different paths (the training video a low, wide arc; the
  evaluation video higher, closer, swinging to the far side), each with an optional hand-held **camera shake** (slow
  sway plus a faster tremor of position, aim and roll), **motion blur** (the frame is the mean of renders over the
  open shutter, a fraction of the frame interval) and **exposure changes** (a slow auto-exposure drift of the gain,
  in stops). Encoded with the ffmpeg inside the PyAV wheel (H.264, yuv420p).
- ``truth/``: the exact camera (at mid-exposure), z-depth, normals, foreground mask and a clean render of every
  frame of both videos, in the toy-scene layout (``frame_train_XXXXX`` = frame XXXXX of ``train.mp4``,
  ``frame_eval_XXXXX`` = frame XXXXX of ``eval.mp4``), which ``nerfbusters-data`` also reads. Nothing in the
  real-capture path reads it; the benchmark uses it to score estimated poses and pseudo-ground truth.

The scene is the static scenes' layout (object at the origin, floor, two back walls, three props) but with every
large surface carrying a multi-scale noise texture, because SIFT (and so COLMAP) needs texture: checkers and smooth
patterns give few, repetitive features.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from prob3d_plugins.scenes.cameras import Camera, look_at, make_camera, spherical
from prob3d_plugins.scenes.errors import SceneError
from prob3d_plugins.scenes.kinds import ROOM_HALF, TARGET, DatasetSpec, FrameSpec, frame_name, main_object
from prob3d_plugins.scenes.meshes import Material, SceneObject, primitive, similarity
from prob3d_plugins.scenes.render import render

VIDEO_NAMES = ("train.mp4", "eval.mp4")
"""File names of the two videos (training capture first)."""
TRUTH_DIR = "truth"
"""Folder of the exact per-frame truth."""
VIDEO_MANIFEST = "two_videos.json"
"""Per-video facts (frame count, fps, per-frame exposure gain and shutter) at the output's root."""


@dataclass
class CaptureEffects:
    """How hand-held the videos look."""

    shake: float = 1.0
    """Scale of the camera shake (0 = a smooth dolly path)."""
    motion_blur: float = 0.5
    """Shutter open for this fraction of the frame interval (0 = no blur)."""
    blur_samples: int = 5
    """Renders averaged per blurred frame."""
    exposure: float = 0.5
    """Amplitude of the auto-exposure drift in stops (gain = 2^(exposure * tanh(slow wave)), so never beyond
    +-exposure stops; 0 = constant exposure)."""


# --- textures ------------------------------------------------------------------------------------------------------


def noise_texture(rng: np.random.Generator, size: int, base: np.ndarray, accent: np.ndarray) -> np.ndarray:
    """(size, size, 3) float texture: multi-scale value noise (octaves 4..size/2 cells) blending two colours, with
    a little per-pixel grain: corners at every scale, which is what SIFT finds. Tiles seamlessly."""
    total = np.zeros((size, size))
    weight = 0.0
    cells = 4
    while cells <= size // 2:
        grid = rng.random((cells, cells))
        # periodic bilinear upsampling of the cell grid
        x = (np.arange(size) + 0.5) * cells / size - 0.5
        x0 = np.floor(x).astype(int)
        f = x - x0
        a, b = x0 % cells, (x0 + 1) % cells
        rows = grid[a] * (1 - f)[:, None] + grid[b] * f[:, None]
        layer = rows[:, a] * (1 - f)[None] + rows[:, b] * f[None]
        amp = 1.0 / np.sqrt(cells)
        total += amp * layer
        weight += amp
        cells *= 2
    total /= weight
    total = np.clip((total - total.mean()) * 3.0 + 0.5, 0.0, 1.0)
    tex = base[None, None] * (1 - total[..., None]) + accent[None, None] * total[..., None]
    tex += rng.normal(0.0, 0.03, tex.shape)
    return np.clip(tex, 0.0, 1.0)


def textured_plane(
    name: str, width: float, height: float, texture: np.ndarray, tile: float, pose: np.ndarray
) -> SceneObject:
    """A ``width`` x ``height`` plane (z = 0 in its frame) with ``texture`` repeated every ``tile`` units.

    The texture coordinates are affine in position, so the renderer's barycentric interpolation is exact."""
    obj = primitive("plane", name, (width, height, 0), Material(), pose)
    uv = obj.mesh.vertices[:, :2] / tile
    obj.material = Material(kind="texture", texture=texture, uv=uv)
    return obj


def textured_room(rng: np.random.Generator) -> list[SceneObject]:
    """Floor and two back walls with noise textures (the floor reaching past the open sides), and the static scenes'
    three props."""
    floor_tex = noise_texture(rng, 256, np.array([0.82, 0.78, 0.7]), np.array([0.25, 0.3, 0.4]))
    wall_tex = noise_texture(rng, 256, np.array([0.78, 0.72, 0.6]), np.array([0.15, 0.42, 0.5]))
    size = 2 * ROOM_HALF
    upright = similarity(yaw=np.pi / 2, axis=(1.0, 0.0, 0.0))  # plane z=0 -> plane y=0, its local y -> world z
    wall_y = upright.copy()
    wall_y[:3, 3] = (0.0, -ROOM_HALF, 0.8)
    wall_x = similarity(yaw=np.pi / 2, axis=(0.0, 0.0, 1.0)) @ upright
    wall_x[:3, 3] = (-ROOM_HALF, 0.0, 0.8)
    objects = [
        # the floor runs on past the open sides (+x, +y), so that views towards them still see texture
        textured_plane("floor", size + 3.0, size + 3.0, floor_tex, 1.1, similarity((1.5, 1.5, 0.0))),
        textured_plane("wall_x", size, 1.6, wall_tex, 1.1, wall_x),
        textured_plane("wall_y", size, 1.6, wall_tex, 1.1, wall_y),
    ]
    jitter = rng.uniform(-0.1, 0.1, (3, 2))
    objects.append(
        primitive(
            "box",
            "box",
            (0.45, 0.45, 0.45),
            Material(kind="procedural", color=np.array([0.8, 0.3, 0.25]), color2=np.array([0.9, 0.8, 0.2]), scale=0.15),
            similarity((1.0 + jitter[0, 0], -1.0 + jitter[0, 1], 0), yaw=0.4),
        )
    )
    objects.append(
        primitive(
            "sphere",
            "sphere",
            0.5,
            Material(kind="checker", color=np.array([0.25, 0.55, 0.85]), color2=np.array([0.9, 0.9, 0.9]), scale=0.1),
            similarity((-0.9 + jitter[1, 0], 1.0 + jitter[1, 1], 0)),
        )
    )
    objects.append(
        primitive(
            "cylinder",
            "cylinder",
            (0.35, 0.35, 0.7),
            Material(kind="procedural", color=np.array([0.3, 0.7, 0.35]), color2=np.array([0.2, 0.2, 0.6]), scale=0.15),
            similarity((-1.1 + jitter[2, 0], -1.2 + jitter[2, 1], 0)),
        )
    )
    return objects


# --- camera paths --------------------------------------------------------------------------------------------------


def _wave(rng: np.random.Generator, dims: int, freqs_hz: tuple[float, float], count: int = 3) -> Callable:
    """A smooth random signal of ``dims`` channels: ``count`` sinusoids per channel, frequencies drawn in
    ``freqs_hz``, unit RMS amplitude; returns a function of time in seconds."""
    freq = rng.uniform(*freqs_hz, (count, dims))
    phase = rng.uniform(0, 2 * np.pi, (count, dims))
    amp = rng.uniform(0.5, 1.0, (count, dims))
    amp /= np.sqrt((amp**2).sum(axis=0) / 2)

    def value(seconds: np.ndarray) -> np.ndarray:
        s = np.asarray(seconds, np.float64)[..., None, None]
        return (amp * np.sin(2 * np.pi * freq * s + phase)).sum(axis=-2)

    return value


@dataclass
class VideoPath:
    """A continuous hand-held camera path: an arc of azimuths around the target plus shake, as a function of time."""

    azimuth_deg: tuple[float, float]
    """Start and end azimuth of the arc."""
    elevation_deg: float
    """Mean elevation."""
    radius: float
    """Mean distance to the target."""
    duration: float
    """Length of the video in seconds."""
    sway: Callable
    """Slow sway signal (6 channels: azimuth, elevation, radius, aim x/y/z)."""
    tremor: Callable
    """Fast tremor signal (4 channels: position x/y/z, roll)."""
    shake: float = 1.0
    """Shake scale."""

    def c2w(self, seconds: float) -> np.ndarray:
        """Camera-to-world (OpenGL axes) at ``seconds`` into the video."""
        t = float(np.clip(seconds / self.duration, 0.0, 1.0))
        eased = 0.5 - 0.5 * np.cos(np.pi * t)  # starts and stops smoothly, like a person walking round
        sway = self.shake * self.sway(seconds)
        tremor = self.shake * self.tremor(seconds)
        az = np.deg2rad(self.azimuth_deg[0] + (self.azimuth_deg[1] - self.azimuth_deg[0]) * eased + 2.0 * sway[0])
        el = np.deg2rad(self.elevation_deg + 4.0 * sway[1])
        r = self.radius * (1.0 + 0.04 * sway[2])
        eye = spherical(az, el, r, TARGET) + 0.004 * self.radius * tremor[:3]
        aim = TARGET + 0.04 * self.radius * sway[3:6]
        return look_at(eye, aim, roll=np.deg2rad(1.5 * sway[0] + 0.4 * tremor[3]))


def two_paths(rng: np.random.Generator, durations: tuple[float, float], shake: float) -> tuple[VideoPath, VideoPath]:
    """The training capture (a partial low arc, the static scenes' path) and a different evaluation capture (higher,
    closer, ending on the far side); the two overlap over azimuths 50..120 degrees."""
    paths = []
    specs = (((-20.0, 120.0), 22.0, 3.0), ((50.0, 200.0), 40.0, 2.2))
    for (az, el, radius), duration in zip(specs, durations, strict=True):
        paths.append(
            VideoPath(az, el, radius, duration, _wave(rng, 6, (0.08, 0.4)), _wave(rng, 4, (4.0, 9.0)), shake=shake)
        )
    return paths[0], paths[1]


# --- rendering and writing -----------------------------------------------------------------------------------------


@dataclass
class VideoFrame:
    """One frame of a video: its exact camera (mid-exposure) and the shutter's sample cameras."""

    camera: Camera
    """The camera at mid-exposure (the frame's exact pose)."""
    shutter: list[Camera]
    """Cameras over the open shutter (one when there is no blur)."""
    gain: float
    """Exposure gain applied to the frame."""


def video_frames(
    path: VideoPath, num_frames: int, fps: float, resolution: int, fov: float, effects: CaptureEffects, gain: Callable
) -> list[VideoFrame]:
    """The frames of one video (camera at mid-exposure, shutter cameras, gain)."""
    frames = []
    samples = max(1, effects.blur_samples) if effects.motion_blur > 0 else 1
    for i in range(num_frames):
        mid = i / fps
        if samples == 1:
            offsets = np.zeros(1)
        else:
            offsets = (np.linspace(0.0, 1.0, samples) - 0.5) * effects.motion_blur / fps
        shutter = [make_camera(path.c2w(mid + o), resolution, fov) for o in offsets]
        frames.append(
            VideoFrame(
                make_camera(path.c2w(mid), resolution, fov),
                shutter,
                float(2.0 ** (effects.exposure * np.tanh(gain(mid)[0]))),
            )
        )
    return frames


def render_video_frame(objects: list[SceneObject], frame: VideoFrame) -> np.ndarray:
    """(H, W, 3) uint8 image of a frame: the mean of the shutter renders, times the exposure gain."""
    rgb = np.mean([render(objects, cam).rgb for cam in frame.shutter], axis=0)
    return np.round(np.clip(rgb * frame.gain, 0.0, 1.0) * 255).astype(np.uint8)


def encode_video(path: Path, images: list[np.ndarray], fps: float, crf: int = 18) -> str:
    """Write uint8 RGB frames as a browser-playable H.264 ``.mp4`` (yuv420p) with PyAV; returns the encoder used."""
    from prob3d_plugins.common.video import h264_encoder, write_h264

    write_h264(path, images, fps, crf=crf)
    return h264_encoder()


def two_videos_scene(
    mesh: str,
    resolution: int,
    num_train: int,
    num_eval: int,
    fov: float,
    seed: int,
    fps: float,
    effects: CaptureEffects,
) -> tuple[list[SceneObject], tuple[list[VideoFrame], list[VideoFrame]], DatasetSpec]:
    """The scene's objects, both videos' frames, and the truth dataset (every frame at its exact camera)."""
    if resolution % 2:
        raise SceneError(f"--resolution must be even for H.264 video, got {resolution}")
    if fps <= 0:
        raise SceneError(f"--fps must be positive, got {fps}")
    if not 0.0 <= effects.motion_blur <= 1.0:
        raise SceneError(
            f"--motion-blur must be in [0, 1] (a fraction of the frame interval), got {effects.motion_blur}"
        )
    rng = np.random.default_rng(seed)
    objects = [main_object(mesh)] + textured_room(rng)
    counts = (num_train, num_eval)
    paths = two_paths(rng, tuple(n / fps for n in counts), effects.shake)
    videos = tuple(
        video_frames(p, n, fps, resolution, fov, effects, _wave(rng, 1, (0.05, 0.3), count=2))
        for p, n in zip(paths, counts, strict=True)
    )
    frames = [
        FrameSpec(frame_name(split, i), split, f.camera, objects)
        for split, video in zip(("train", "eval"), videos, strict=True)
        for i, f in enumerate(video)
    ]
    spec = DatasetSpec("nerfstudio", frames, meta={"videos": list(VIDEO_NAMES), "truth_of": "every video frame"})
    return objects, videos, spec


def write_two_videos(tmp: Path, objects, videos, fps: float, progress: bool = True) -> dict:
    """Render and encode both videos into ``tmp``; returns the per-video manifest (also written to ``tmp``)."""
    from prob3d_plugins.common.progress import progress_bar

    manifest: dict = {"fps": fps, "videos": {}}
    with progress_bar(progress, label="videos") as bar:
        task = bar.add_task("frames", total=sum(len(v) for v in videos))
        for name, split, video in zip(VIDEO_NAMES, ("train", "eval"), videos, strict=True):
            images = []
            for frame in video:
                images.append(render_video_frame(objects, frame))
                bar.advance(task)
            codec = encode_video(tmp / name, images, fps)
            manifest["videos"][name] = {
                "frames": len(video),
                "codec": codec,
                "truth_prefix": f"{TRUTH_DIR}/images/frame_{split}_",
                "gain": [f.gain for f in video],
                "shutter_samples": len(video[0].shutter),
            }
    (tmp / VIDEO_MANIFEST).write_text(json.dumps(manifest, indent=2))
    return manifest


def write_scene(
    out: Path,
    manifest: dict,
    mesh: str,
    resolution: int,
    num_train: int,
    num_eval: int,
    fov: float,
    seed: int,
    fps: float,
    effects: CaptureEffects,
    overwrite: bool = False,
    progress: bool = True,
):
    """Write the videos, the truth and the manifest to ``out`` atomically (a temporary sibling moved into place)."""
    import time

    from prob3d_plugins.common.files import atomic_folder
    from prob3d_plugins.scenes.writer import MANIFEST, WriteStats, write_datasets

    objects, videos, spec = two_videos_scene(mesh, resolution, num_train, num_eval, fov, seed, fps, effects)
    out = Path(out)
    start = time.perf_counter()
    with atomic_folder(out) as tmp:
        truth = write_datasets(tmp / TRUTH_DIR, [spec], {**manifest, "part": TRUTH_DIR}, progress=progress)
        write_two_videos(tmp, objects, videos, fps, progress)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))
    samples = sum(len(f.shutter) for v in videos for f in v)
    rays = truth.rays + samples * resolution * resolution
    return WriteStats(out, truth.frames, rays, time.perf_counter() - start)
