"""Two captures of one scene -> a ``nerfbusters-data`` dataset, with nothing but pip (:func:`run`; its command line is
``prob3d-process-two-videos``).

Example: ``prob3d-process-two-videos garden.mp4 garden-eval.mp4 --output-dir data/garden``.

1. **Frames** are decoded with the ffmpeg inside the PyAV wheel (no system ffmpeg): ``--num-frames-target`` from
   the training video and ``--eval-num-frames-target`` (default: half) from the evaluation video, the counts of
   the public Nerfbusters layout (300 and 150). Each video is split into that many equal stretches and each
   stretch gives its sharpest frame (``--frame-selection sharpest``, variance of the Laplacian: hand-held video
   has motion blur) or its middle frame (``uniform``). (``ns-process-data`` takes ffmpeg's ``thumbnail`` pick of
   each stretch, the most representative frame, which does not look at blur.)
2. They are named per the public Nerfbusters layout: ``images/frame_00001.png`` ... (training video) and
   ``images/frame_1_00001.png`` ... (evaluation video).
3. **Poses** (``--poses pycolmap``, the default): COLMAP through its pip bindings, on the frames of **both** videos
   in one reconstruction: SIFT features, then matching (``--matching sequential``: each frame with the next
   ``--sequential-overlap`` frames of its own video, COLMAP's quadratic overlap included, plus every
   ``--cross-video-stride``-th frame of one video with every such frame of the other, which is what ties the two
   videos into one model; ``exhaustive``: all pairs; ``auto``: exhaustive up to ``--exhaustive-max-frames`` frames),
   then incremental mapping (with ``--num-threads 1``, the default, the same poses on every run; when the model fails
   the checks below, the mapper runs again on the same matches with the next seed, ``--mapping-attempts`` in all).
   ``--intrinsics shared`` gives both videos one camera (same device, same zoom),
   ``per-video`` one camera each. ``--poses colmap`` runs the COLMAP binary instead (when it is on ``PATH``)
   through nerfstudio's ``run_colmap`` with exhaustive matching (nerfstudio's sequential matching downloads a
   vocabulary tree); ``--poses none`` only extracts frames.
4. nerfstudio's own ``colmap_to_json`` converts the model to ``transforms.json`` (OpenGL cameras, its z-up world
   flip recorded as ``applied_transform``, ``sparse_pc.ply``), exactly as ``ns-process-data`` does; frames that did
   not register are left out of it (their images stay).

The command prints how many frames of each video registered. It fails with one line (and writes nothing) when a
video does not decode, when too few frames of a video register (``--min-registered-fraction``), when the two
videos end up in separate reconstructions, when no frame of the evaluation video registers, or when a camera's
focal lengths come out unequal (``--max-focal-ratio``: a degenerate model; pycolmap maps again with the next seed
first). Output is written
to a temporary folder and moved into place only when complete; an existing dataset is not touched without
``--overwrite``.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Sequence

import cv2
import numpy as np
import tyro

from prob3d_plugins.common.errors import TwoVideoDataError
from prob3d_plugins.common.files import atomic_folder, save_png
from prob3d_plugins.protocol.dataparser import video_index

MANIFEST = "prob3d_two_videos.json"
"""What this command wrote (videos, frame picks, registration counts, stage times), inside the output folder."""
PREFIXES = ("frame_", "frame_1_")
"""Image name prefixes of the training and the evaluation video (the public Nerfbusters layout)."""


@dataclass
class ProcessTwoVideosArgs:
    """Arguments of ``prob3d-process-two-videos``."""

    train_video: tyro.conf.Positional[Path]
    """The capture to train on (becomes ``frame_XXXXX``)."""
    eval_video: tyro.conf.Positional[Path]
    """The second, different capture to evaluate on (becomes ``frame_1_XXXXX``)."""
    output_dir: Path = Path("two_videos")
    """Output dataset folder."""
    num_frames_target: int = 300
    """Frames to take from the training video (the public Nerfbusters layout's 300)."""
    eval_num_frames_target: Optional[int] = None
    """Frames to take from the evaluation video (default: half of ``num_frames_target``, the layout's 150)."""
    frame_selection: Literal["sharpest", "uniform"] = "sharpest"
    """Per stretch of video: its sharpest frame (variance of the Laplacian) or its middle frame."""
    max_side: Optional[int] = None
    """Downscale frames so that their longer side is at most this many pixels."""
    poses: Literal["pycolmap", "colmap", "none"] = "pycolmap"
    """Pose estimation: COLMAP's pip bindings, the COLMAP binary on PATH, or none (frames only)."""
    matching: Literal["auto", "sequential", "exhaustive"] = "auto"
    """Feature matching (see the module docstring); ``auto`` = exhaustive up to ``exhaustive_max_frames``."""
    exhaustive_max_frames: int = 200
    """``--matching auto`` matches all pairs up to this many frames in all, sequentially above: on the two-video
    scenes of ``benchmarks/real_capture_benchmark.py`` sequential matching gave distorted models where exhaustive
    matching did not (numbers in benchmarks/README.md, real captures)."""
    sequential_overlap: int = 10
    """Sequential matching: each frame is matched with this many following frames of its own video."""
    cross_video_stride: int = 5
    """Sequential matching: every this-many-th frame of each video is matched with all such frames of the other."""
    intrinsics: Literal["shared", "per-video"] = "shared"
    """One camera for both videos (same device and zoom), or one per video."""
    camera_model: Literal["OPENCV", "SIMPLE_RADIAL", "RADIAL", "PINHOLE", "SIMPLE_PINHOLE"] = "OPENCV"
    """COLMAP camera model (nerfstudio's default for perspective video is OPENCV)."""
    max_num_features: int = 8192
    """SIFT features per frame."""
    min_registered_fraction: float = 0.5
    """Fail when fewer than this fraction of either video's frames register."""
    max_focal_ratio: float = 1.1
    """Fail when a camera's two focal lengths (``fx / fy``, or its inverse) differ by more than this ratio: the
    pixels of video cameras are square, so such a model is degenerate (seen with OPENCV on a 128 px scene: fx/fy =
    1.51 and 25 degree pose errors, with every frame registered). ``inf`` turns the check off."""
    seed: int = 0
    """Random seed of COLMAP's RANSAC and mapper (pycolmap); with ``--num-threads 1`` the poses repeat exactly."""
    mapping_attempts: int = 3
    """pycolmap: when the mapper's model fails the checks below (too few frames of a video registered, the videos in
    separate models), map again from the same matches with the next seed, up to this many times in all. COLMAP's
    incremental mapping depends on its randomly drawn initial pair; on the two-video recipe's scene about one seed
    in six leaves the evaluation video out."""
    num_threads: int = 1
    """CPU threads for COLMAP's extraction, matching and mapping. 1 (the default) gives the same poses on every run
    for a given ``--seed``; more threads (-1 = all cores) are faster on large captures, but COLMAP's multi-threaded
    RANSAC and bundle adjustment then give different poses from run to run."""
    colmap_cmd: str = "colmap"
    """The COLMAP executable (``--poses colmap``)."""
    gpu: bool = False
    """Let the COLMAP binary use the GPU (``--poses colmap``)."""
    overwrite: bool = False
    """Replace an existing output folder."""
    verbose: bool = False
    """Show COLMAP's own log."""


# --- decoding ------------------------------------------------------------------------------------------------------


def _sharpness(frame: np.ndarray) -> float:
    grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def _resize(frame: np.ndarray, max_side: Optional[int]) -> np.ndarray:
    if max_side is None or max(frame.shape[:2]) <= max_side:
        return frame
    scale = max_side / max(frame.shape[:2])
    size = (max(1, round(frame.shape[1] * scale)), max(1, round(frame.shape[0] * scale)))
    return cv2.resize(frame, size, interpolation=cv2.INTER_AREA)


def _frames(video: Path):
    """Yield the decoded RGB frames of ``video`` (uint8, (H, W, 3)) with PyAV's bundled ffmpeg."""
    import av

    if not video.is_file():
        raise TwoVideoDataError(f"{video}: not found")
    try:
        container = av.open(str(video))
    except av.error.FFmpegError as err:
        raise TwoVideoDataError(f"{video}: ffmpeg cannot read this file as a video ({err.strerror or err})") from None
    try:
        if not container.streams.video:
            raise TwoVideoDataError(f"{video}: holds no video stream")
        try:
            for frame in container.decode(video=0):
                yield frame.to_ndarray(format="rgb24")
        except av.error.FFmpegError as err:
            raise TwoVideoDataError(
                f"{video}: decoding failed ({err.strerror or err}); is the file complete?"
            ) from None
    finally:
        container.close()


def count_frames(video: Path) -> int:
    """Number of decodable frames (counted by decoding: the container's frame count is often wrong)."""
    return sum(1 for _ in _frames(video))


def extract_frames(
    video: Path,
    out_dir: Path,
    prefix: str,
    target: int,
    selection: Literal["sharpest", "uniform"] = "sharpest",
    max_side: Optional[int] = None,
) -> list[dict]:
    """Write about ``target`` frames of ``video`` to ``out_dir/{prefix}{k:05d}.png`` (k from 1); returns the picks.

    The video is split into ``target`` equal stretches; each gives its middle frame (``uniform``) or its sharpest
    (``sharpest``). The video is decoded twice (count, then pick), so memory holds one frame per stretch at most.
    """
    if target < 1:
        raise TwoVideoDataError(f"{video}: the frame target must be at least 1 (got {target})")
    total = count_frames(video)
    if total == 0:
        raise TwoVideoDataError(f"{video}: ffmpeg decoded no frames from this video")
    count = min(target, total)
    edges = np.floor(np.linspace(0, total, count + 1)).astype(int)
    stretch = np.searchsorted(edges, np.arange(total), side="right") - 1
    middle = (edges[:-1] + np.maximum(edges[1:], edges[:-1] + 1) - 1) // 2
    best: dict[int, tuple[float, int, np.ndarray]] = {}
    for index, frame in enumerate(_frames(video)):
        if index >= total:
            break
        k = int(stretch[index])
        if selection == "uniform" and index != middle[k]:
            continue
        score = _sharpness(frame) if selection == "sharpest" else 0.0
        if k not in best or score > best[k][0]:
            best[k] = (score, index, frame)
    picks: list[dict] = []
    for k in sorted(best):
        _, index, frame = best[k]
        name = f"{prefix}{len(picks) + 1:05d}.png"
        save_png(out_dir / name, _resize(frame, max_side))
        picks.append({"file": name, "video_frame": index})
    return picks


# --- matching ------------------------------------------------------------------------------------------------------


def sequential_pairs(videos: Sequence[Sequence[str]], overlap: int, cross_stride: int) -> list[tuple[str, str]]:
    """Image pairs for video: within each video, frame i with i+1..i+overlap and (COLMAP's quadratic overlap)
    i+2^k; across videos, every ``cross_stride``-th frame of one with every such frame of the other."""
    pairs: list[tuple[str, str]] = []
    for names in videos:
        for i in range(len(names)):
            steps = set(range(1, overlap + 1)) | {2**k for k in range(overlap)}
            pairs += [(names[i], names[i + s]) for s in sorted(steps) if i + s < len(names)]
    stride = max(1, cross_stride)
    for a in range(len(videos)):
        for b in range(a + 1, len(videos)):
            pairs += [(x, y) for x in videos[a][::stride] for y in videos[b][::stride]]
    return pairs


def _match_pycolmap(args: ProcessTwoVideosArgs, root: Path, videos: list[list[str]], work: Path) -> Path:
    """SIFT features and matching with pycolmap, into ``work/database.db`` (returned)."""
    import pycolmap

    pycolmap.set_random_seed(args.seed)
    pycolmap.logging.minloglevel = 0 if args.verbose else 2  # COLMAP's own log only on request
    database = work / "database.db"
    images = root / "images"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = args.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = args.num_threads
    extraction.sift.max_num_features = args.max_num_features
    groups = [sum(videos, [])] if args.intrinsics == "shared" else videos
    for names in groups:  # one extraction run per camera: SINGLE mode gives each run its own camera
        pycolmap.extract_features(
            database,
            images,
            image_names=names,
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = args.num_threads
    if _matching_mode(args, videos) == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    else:
        pair_file = work / "pairs.txt"
        pairs = sequential_pairs(videos, args.sequential_overlap, args.cross_video_stride)
        pair_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pair_file)
        pycolmap.match_image_pairs(
            database, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
        )
    return database


def _map_pycolmap(args: ProcessTwoVideosArgs, root: Path, database: Path, work: Path, seed: int) -> dict:
    """pycolmap's incremental mapping from the matches in ``database``; returns {model index: Reconstruction}."""
    import pycolmap

    pycolmap.set_random_seed(seed)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = args.num_threads
    options.random_seed = seed
    options.min_model_size = 3
    models = work / f"sparse_seed{seed}"
    models.mkdir()
    return dict(pycolmap.incremental_mapping(database, root / "images", models, options=options))


def _matching_mode(args: ProcessTwoVideosArgs, videos: list[list[str]]) -> str:
    if args.matching != "auto":
        return args.matching
    return "exhaustive" if sum(len(v) for v in videos) <= args.exhaustive_max_frames else "sequential"


def _estimate_colmap_binary(args: ProcessTwoVideosArgs, root: Path, work: Path) -> dict:
    """nerfstudio's ``run_colmap`` with the COLMAP binary (exhaustive matching); returns the models it wrote."""
    import pycolmap
    from nerfstudio.process_data.colmap_utils import run_colmap
    from nerfstudio.process_data.process_data_utils import CameraModel

    run_colmap(
        image_dir=root / "images",
        colmap_dir=work,
        camera_model=CameraModel[args.camera_model],
        gpu=args.gpu,
        matching_method="exhaustive",
        colmap_cmd=args.colmap_cmd,
    )
    found = sorted((work / "sparse").glob("*/images.bin")) if (work / "sparse").exists() else []
    return {int(p.parent.name): pycolmap.Reconstruction(p.parent) for p in found}


def registered_per_video(reconstruction, num_videos: int = 2) -> list[int]:
    """How many images of each video a reconstruction registered (by their names' video index)."""
    counts = [0] * num_videos
    for image_id in reconstruction.reg_image_ids():
        k = video_index(reconstruction.image(image_id).name)
        if k < num_videos:
            counts[k] += 1
    return counts


def choose_model(models: dict, totals: Sequence[int], min_fraction: float) -> tuple[int, list[int]]:
    """The model to keep (the largest that holds both videos), or a one-line :class:`TwoVideoDataError` saying what
    went wrong and what to try."""
    hint = "try more frames (--num-frames-target), --matching exhaustive, a smaller --cross-video-stride"
    if not models:
        raise TwoVideoDataError(
            f"COLMAP reconstructed nothing from the {sum(totals)} frames ({hint}; is the scene textured?)"
        )
    counts = {k: registered_per_video(m, len(totals)) for k, m in models.items()}
    best = max(counts, key=lambda k: (min(counts[k]) > 0, sum(counts[k])))
    got = counts[best]
    if 0 in got[:2]:
        missing = got.index(0)
        if any(c[missing] > 0 for k, c in counts.items() if k != best):
            raise TwoVideoDataError(
                f"the two videos ended up in separate reconstructions ({len(models)} models; the largest holds "
                f"{got[0]} training and {got[1]} evaluation frames): their views do not overlap enough ({hint})"
            )
        if missing == 1:
            raise TwoVideoDataError(
                f"no frame of the evaluation video registered ({got[0]}/{totals[0]} training frames did; {hint}, or "
                "film the evaluation video over the same scene)"
            )
        raise TwoVideoDataError(f"no frame of the training video registered ({hint})")
    for k, (n, total) in enumerate(zip(got, totals, strict=True)):
        if n < min_fraction * total:
            name = ("training", "evaluation")[k] if k < 2 else f"video {k}"
            raise TwoVideoDataError(
                f"too few frames registered: {n}/{total} of the {name} video ({n / total:.0%} < "
                f"--min-registered-fraction {min_fraction:g}; {hint}, or less blur/faster shutter)"
            )
    return best, got


def check_intrinsics(reconstruction, max_focal_ratio: float) -> None:
    """A one-line :class:`TwoVideoDataError` when a camera of ``reconstruction`` has focal lengths ``fx``, ``fy``
    further apart than ``max_focal_ratio`` (square pixels have ``fx == fy``: the model is degenerate)."""
    for camera_id, camera in sorted(reconstruction.cameras.items()):
        fx, fy = float(camera.focal_length_x), float(camera.focal_length_y)
        ratio = max(fx, fy) / max(min(fx, fy), 1e-9)
        if ratio > max_focal_ratio:
            raise TwoVideoDataError(
                f"camera {camera_id} came out with fx = {fx:.1f} and fy = {fy:.1f} px (ratio {ratio:.2f} > "
                f"--max-focal-ratio {max_focal_ratio:g}): a degenerate model (try --camera-model SIMPLE_RADIAL, one "
                "focal length, or --matching exhaustive)"
            )


def write_transforms(reconstruction, root: Path, work: Path) -> int:
    """nerfstudio's ``colmap_to_json`` on the chosen model (as ``ns-process-data``); returns the frames written."""
    from nerfstudio.process_data.colmap_utils import colmap_to_json

    chosen = work / "chosen"
    chosen.mkdir()
    reconstruction.write_binary(str(chosen))
    single = reconstruction.num_cameras() == 1
    return colmap_to_json(recon_dir=chosen, output_dir=root, use_single_camera_mode=single)


# --- the command ---------------------------------------------------------------------------------------------------


def run(args: ProcessTwoVideosArgs) -> dict:
    """Extract, name, estimate poses and write the dataset; returns the manifest."""
    out = args.output_dir
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not args.overwrite:
        raise TwoVideoDataError(f"{out}: already exists and is not empty (pass --overwrite to replace it)")
    if args.mapping_attempts < 1:
        raise TwoVideoDataError(f"--mapping-attempts must be at least 1, got {args.mapping_attempts}")
    if not 0.0 <= args.min_registered_fraction <= 1.0:
        raise TwoVideoDataError(f"--min-registered-fraction must be in [0, 1], got {args.min_registered_fraction}")
    if args.poses == "colmap":
        from nerfstudio.process_data.process_data_utils import CameraModel

        if shutil.which(args.colmap_cmd) is None:
            raise TwoVideoDataError(
                f"{args.colmap_cmd}: not on PATH (use the default --poses pycolmap, or install COLMAP)"
            )
        if args.camera_model not in CameraModel.__members__:
            supported = ", ".join(m for m in CameraModel.__members__ if m in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"))
            raise TwoVideoDataError(f"--poses colmap (nerfstudio's run_colmap) supports --camera-model {supported}")
    for video in (args.train_video, args.eval_video):
        next(iter(_frames(video)), None)  # fail early, before any work, on a file that does not open
    eval_target = args.eval_num_frames_target or max(1, args.num_frames_target // 2)
    out.parent.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    with atomic_folder(out) as tmp:
        images = tmp / "images"
        images.mkdir()
        manifest: dict = {"videos": {}, "poses": None, "seconds": seconds}
        jobs = ((args.train_video, PREFIXES[0], args.num_frames_target), (args.eval_video, PREFIXES[1], eval_target))
        start = time.perf_counter()
        names: list[list[str]] = []
        for index, (video, prefix, target) in enumerate(jobs):
            picks = extract_frames(video, images, prefix, target, args.frame_selection, args.max_side)
            manifest["videos"][str(index)] = {"path": str(video), "prefix": prefix, "frames": picks}
            names.append([p["file"] for p in picks])
        seconds["decode"] = time.perf_counter() - start
        if args.poses != "none":
            start = time.perf_counter()
            with tempfile.TemporaryDirectory(prefix="prob3d_colmap_") as work_dir:
                work = Path(work_dir)
                totals = [len(n) for n in names]
                seeds = [args.seed]
                if args.poses == "pycolmap":
                    database = _match_pycolmap(args, tmp, names, work)
                    for attempt in range(args.mapping_attempts):
                        seed = args.seed + attempt
                        models = _map_pycolmap(args, tmp, database, work, seed)
                        try:
                            best, counts = choose_model(models, totals, args.min_registered_fraction)
                            check_intrinsics(models[best], args.max_focal_ratio)
                            break
                        except TwoVideoDataError as err:
                            if attempt + 1 == args.mapping_attempts:
                                tried = f"seeds {args.seed}-{seed}" if attempt else f"seed {seed}"
                                raise TwoVideoDataError(f"{err}; mapped with {tried}") from err
                            print(f"mapping with seed {seed} failed ({err}); mapping again with seed {seed + 1}")
                            seeds.append(seed + 1)
                else:
                    models = _estimate_colmap_binary(args, tmp, work)
                    best, counts = choose_model(models, totals, args.min_registered_fraction)
                    check_intrinsics(models[best], args.max_focal_ratio)
                seconds["poses"] = time.perf_counter() - start
                written = write_transforms(models[best], tmp, work)
            manifest["poses"] = {
                "tool": args.poses,
                "matching": _matching_mode(args, names) if args.poses == "pycolmap" else "exhaustive",
                "intrinsics": args.intrinsics,
                "camera_model": args.camera_model,
                "models": len(models),
                "seeds": seeds,
                "mean_reprojection_error_px": float(models[best].compute_mean_reprojection_error()),
                "registered": counts,
                "frames": totals,
                "transforms_frames": written,
            }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2), "utf8")
    return manifest
