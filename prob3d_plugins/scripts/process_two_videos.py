"""``prob3d-process-two-videos``: two captures of one scene -> a ``nerfbusters-data`` dataset.

Example: ``prob3d-process-two-videos garden.mp4 garden-eval.mp4 --out data/garden``.

1. Frames are extracted with opencv: ``--num-frames-target`` from the training video and
   ``--eval-num-frames-target`` (default: half) from the evaluation video, evenly spread over each video; with
   ``--blur-aware`` each pick is the sharpest frame (variance of the Laplacian) of its stretch of video.
2. They are named per the public Nerfbusters layout: ``images/frame_00001.png`` ... (training video) and
   ``images/frame_1_00001.png`` ... (evaluation video).
3. When COLMAP is installed, nerfstudio's COLMAP processing (``run_colmap`` + ``colmap_to_json``) runs on all frames
   of both videos jointly, so both share one reconstruction, and writes ``transforms.json``. Without COLMAP the
   frames are kept and the command prints what to run. Exhaustive matching is the default: the two videos must be
   matched to each other, and vocabulary-tree matching would need a download.

Output is written to a temporary folder and moved into place; an existing dataset is not touched without
``--overwrite``.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Sequence

import cv2
import numpy as np
import tyro
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

from prob3d_plugins.dataparsers.nerfbusters_data import TwoVideoDataError

MANIFEST = "prob3d_two_videos.json"
"""What this command wrote (videos, frame picks), inside the output folder."""


@dataclass
class ProcessTwoVideosArgs:
    """Arguments of ``prob3d-process-two-videos``."""

    train_video: tyro.conf.Positional[Path]
    """The capture to train on (becomes ``frame_XXXXX``)."""
    eval_video: tyro.conf.Positional[Path]
    """The second, different capture to evaluate on (becomes ``frame_1_XXXXX``)."""
    out: Path = Path("two_videos")
    """Output dataset folder."""
    num_frames_target: int = 300
    """Frames to take from the training video (the protocol's 300)."""
    eval_num_frames_target: Optional[int] = None
    """Frames to take from the evaluation video (default: half of ``num_frames_target``, the protocol's 150)."""
    blur_aware: bool = False
    """Take the sharpest frame (variance of the Laplacian) of each stretch instead of its middle frame."""
    max_side: Optional[int] = None
    """Downscale frames so that their longer side is at most this many pixels."""
    colmap: Literal["auto", "skip"] = "auto"
    """Run COLMAP when it is installed (``auto``), or only extract frames (``skip``)."""
    colmap_cmd: str = "colmap"
    """The COLMAP executable."""
    matching_method: Literal["exhaustive", "sequential", "vocab_tree"] = "exhaustive"
    """COLMAP feature matching (``vocab_tree`` downloads a vocabulary tree)."""
    camera_type: Literal["perspective", "fisheye", "equirectangular"] = "perspective"
    """Camera model for COLMAP."""
    gpu: bool = True
    """Let COLMAP use the GPU."""
    overwrite: bool = False
    """Replace an existing output folder."""


def _sharpness(frame: np.ndarray) -> float:
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def _resize(frame: np.ndarray, max_side: Optional[int]) -> np.ndarray:
    if max_side is None or max(frame.shape[:2]) <= max_side:
        return frame
    scale = max_side / max(frame.shape[:2])
    size = (max(1, round(frame.shape[1] * scale)), max(1, round(frame.shape[0] * scale)))
    return cv2.resize(frame, size, interpolation=cv2.INTER_AREA)


def _open(video: Path) -> cv2.VideoCapture:
    if not video.is_file():
        raise TwoVideoDataError(f"{video}: not found")
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise TwoVideoDataError(f"{video}: opencv cannot open this video")
    return cap


def count_frames(video: Path) -> int:
    """Number of decodable frames (counted by grabbing them: the container's frame count is often wrong)."""
    cap = _open(video)
    count = 0
    try:
        while cap.grab():
            count += 1
    finally:
        cap.release()
    return count


def extract_frames(
    video: Path, out_dir: Path, prefix: str, target: int, blur_aware: bool = False, max_side: Optional[int] = None
) -> list[dict]:
    """Write about ``target`` frames of ``video`` to ``out_dir/{prefix}{k:05d}.png`` (k from 1); returns the picks.

    The video is split into ``target`` equal stretches; each gives its middle frame, or its sharpest with
    ``blur_aware``. The video is streamed twice (count, then pick), so memory holds one frame per stretch at most.
    """
    if target < 1:
        raise TwoVideoDataError(f"{video}: the frame target must be at least 1 (got {target})")
    total = count_frames(video)
    if total == 0:
        raise TwoVideoDataError(f"{video}: opencv read no frames from this video")
    count = min(target, total)
    edges = np.floor(np.linspace(0, total, count + 1)).astype(int)
    stretch = np.searchsorted(edges, np.arange(total), side="right") - 1
    middle = (edges[:-1] + np.maximum(edges[1:], edges[:-1] + 1) - 1) // 2
    best: dict[int, tuple[float, int, np.ndarray]] = {}
    cap = _open(video)
    try:
        for index in range(total):
            if not cap.grab():
                break
            k = int(stretch[index])
            if not blur_aware and index != middle[k]:
                continue
            ok, frame = cap.retrieve()
            if not ok:
                continue
            score = _sharpness(frame) if blur_aware else 0.0
            if k not in best or score > best[k][0]:
                best[k] = (score, index, frame)
    finally:
        cap.release()
    picks: list[dict] = []
    for k in sorted(best):
        _, index, frame = best[k]
        name = f"{prefix}{len(picks) + 1:05d}.png"
        cv2.imwrite(str(out_dir / name), _resize(frame, max_side))
        picks.append({"file": name, "video_frame": index})
    return picks


def _run_colmap(args: ProcessTwoVideosArgs, root: Path) -> int:
    """nerfstudio's COLMAP processing on all frames; returns the number of registered frames."""
    from nerfstudio.process_data.colmap_utils import colmap_to_json, run_colmap
    from nerfstudio.process_data.process_data_utils import CAMERA_MODELS

    colmap_dir = root / "colmap"
    colmap_dir.mkdir()
    run_colmap(
        image_dir=root / "images",
        colmap_dir=colmap_dir,
        camera_model=CAMERA_MODELS[args.camera_type],
        gpu=args.gpu,
        matching_method=args.matching_method,
        colmap_cmd=args.colmap_cmd,
    )
    recon = colmap_dir / "sparse" / "0"
    if not (recon / "images.bin").exists():
        raise TwoVideoDataError(f"{recon}: COLMAP produced no reconstruction")
    return colmap_to_json(recon_dir=recon, output_dir=root)


def run(args: ProcessTwoVideosArgs) -> dict:
    """Extract, name, and (when possible) reconstruct; returns the manifest."""
    out = args.out
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise TwoVideoDataError(f"{out}: already exists and is not empty (pass --overwrite to replace it)")
    for video in (args.train_video, args.eval_video):
        _open(video).release()
    eval_target = args.eval_num_frames_target or max(1, args.num_frames_target // 2)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}_", dir=out.parent))
    try:
        images = tmp / "images"
        images.mkdir()
        manifest: dict = {"videos": {}, "colmap": None}
        jobs = ((args.train_video, "frame_", args.num_frames_target), (args.eval_video, "frame_1_", eval_target))
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), transient=True) as bar:
            task = bar.add_task("extracting frames", total=2)
            for index, (video, prefix, target) in enumerate(jobs):
                picks = extract_frames(video, images, prefix, target, args.blur_aware, args.max_side)
                manifest["videos"][str(index)] = {"path": str(video), "prefix": prefix, "frames": picks}
                bar.advance(task)
        colmap = shutil.which(args.colmap_cmd) if args.colmap == "auto" else None
        if colmap is not None:
            manifest["colmap"] = {"registered": _run_colmap(args, tmp), "matching": args.matching_method}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2), "utf8")
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return manifest


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments, process, and return the exit status (2 on bad input)."""
    args = tyro.cli(ProcessTwoVideosArgs, args=argv, prog="prob3d-process-two-videos", description=__doc__)
    try:
        manifest = run(args)
    except TwoVideoDataError as err:
        print(f"prob3d-process-two-videos: error: {err}", file=sys.stderr)
        return 2
    counts = [len(v["frames"]) for v in manifest["videos"].values()]
    print(f"wrote {counts[0]} training and {counts[1]} evaluation frames to {args.out / 'images'}")
    if manifest["colmap"] is None:
        print(
            "COLMAP was not run (not installed, or --colmap skip): install COLMAP and rerun with --overwrite to "
            "reconstruct all frames jointly and write transforms.json (ns-process-data would rename the frames)"
        )
    else:
        print(f"COLMAP registered {manifest['colmap']['registered']} frames; wrote {args.out / 'transforms.json'}")
    return 0


def entrypoint() -> None:
    """Console-script entry point."""
    sys.exit(main())
