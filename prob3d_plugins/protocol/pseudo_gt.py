"""``prob3d-pseudo-gt``: pseudo-ground truth for the evaluation video of a real two-video dataset (thesis sec. 5.5).

The protocol's pseudo-ground truth is a model trained on **both** videos. Give one (``--load-config``, a run trained
with ``nerfbusters-data --train-videos 0 1``) or let this command train it (``--train-method nerfacto``, run through
``ns-train``). As in the paper the pseudo-GT nerfacto predicts normals and does not refine poses: when training, this
command adds ``--pipeline.model.predict-normals True --pipeline.model.camera-optimizer.mode off`` (``--no-paper-settings``
leaves them out); a loaded run with pose refinement on, or without a normals head, gets a warning naming the flag.
Rays whose accumulation is below 0.5 have no surface (z = 0), the protocol's rule for every model. It renders depth and normals for every evaluation frame (and, with ``--include-training-frames``, for
the training video's frames too, which the occlusion-aware visibility needs), computes the frustum visibility
counts, and stores them beside the dataset in ``DATA/pseudo_gt/``:

- ``depths/<frame>.npy``: float32 z-depth in the dataset's units (the toy scenes' convention);
- ``normals/<frame>.npy``: float32 unit normals in the dataset's world frame;
- ``visibility/<frame>.npy``: uint16 training-video frustum counts (evaluation frames);
- ``pseudo_gt.json``: which model, checkpoint and downscale factor made them.

A dataset with exact ground truth (our toy scenes) needs none of this: the parser uses its exact depth and normals,
and the command says so and writes nothing. Nothing already there is replaced without ``--overwrite``; files are
written to a temporary folder and moved into place at the end.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch

from prob3d_plugins.common import compat
from prob3d_plugins.common.errors import TwoVideoDataError
from prob3d_plugins.common.files import atomic_folder
from prob3d_plugins.common.progress import progress_bar
from prob3d_plugins.common.runs import check_load_config
from prob3d_plugins.protocol.dataparser import PSEUDO_GT_DIR, PSEUDO_GT_FRAME, PSEUDO_GT_MANIFEST


@dataclass
class PseudoGTArgs:
    """Arguments of ``prob3d-pseudo-gt``."""

    data: Path
    """The two-video dataset folder (``transforms.json``)."""
    load_config: Optional[Path] = None
    """A run trained on both videos (``nerfbusters-data --train-videos 0 1``)."""
    train_method: Optional[str] = None
    """Train the pseudo-GT model with this nerfstudio method instead (e.g. ``nerfacto``)."""
    max_num_iterations: int = 30_000
    """Iterations when training (the protocol trains nerfacto for 30k)."""
    train_args: tuple[str, ...] = ()
    """Extra ``ns-train`` method arguments when training."""
    paper_settings: bool = True
    """When training: predict normals and turn pose optimisation off (the paper's pseudo-GT nerfacto)."""
    downscale_factor: Optional[int] = None
    """Image downscale (must match the one used for evaluation; None = nerfstudio's automatic choice)."""
    include_training_frames: bool = False
    """Also render the training video's frames (needed by ``--occlusion-aware-visibility``)."""
    ground_truth: Literal["auto", "pseudo"] = "auto"
    """``auto``: keep the exact GT of a toy scene (write nothing); ``pseudo``: make pseudo-GT even so."""
    overwrite: bool = False
    """Replace an existing ``pseudo_gt`` folder."""
    progress: bool = True
    """Show a progress bar of the rendered frames (``--no-progress`` for logs)."""


PAPER_TRAIN_ARGS = ("--pipeline.model.predict-normals", "True", "--pipeline.model.camera-optimizer.mode", "off")
"""``ns-train`` arguments of the paper's pseudo-GT nerfacto: normals predicted, poses not refined."""


def settings_warnings(config) -> list[str]:
    """One line per departure of a loaded pseudo-GT run from the paper's settings (naming the flag that fixes it)."""
    model = config.pipeline.model
    lines = []
    cam = getattr(model, "camera_optimizer", None) or getattr(config.pipeline.datamanager, "camera_optimizer", None)
    mode = getattr(cam, "mode", "off") if cam is not None else "off"
    if mode != "off":
        lines.append(
            f"the pseudo-GT run refines poses (camera optimizer '{mode}'); the paper turns it off: train it with "
            "--pipeline.model.camera-optimizer.mode off"
        )
    if hasattr(model, "predict_normals") and not model.predict_normals:
        lines.append(
            "the pseudo-GT run has no normals head (its normals come from its depth map); the paper predicts them: "
            "train it with --pipeline.model.predict-normals True"
        )
    return lines


def _has_exact_gt(data: Path) -> bool:
    meta_path = data / "transforms.json"
    if not meta_path.exists():
        raise TwoVideoDataError(f"{meta_path}: not found")
    frames = json.loads(meta_path.read_text()).get("frames", [])
    return bool(frames) and all("depth_file_path" in f and "normal_file_path" in f for f in frames)


def train_pseudo_gt_model(args: PseudoGTArgs, output_dir: Path) -> Path:
    """Train ``args.train_method`` on both videos through ``ns-train``; returns its ``config.yml``."""
    cmd = [
        "ns-train",
        str(args.train_method),
        "--output-dir",
        str(output_dir),
        "--experiment-name",
        "pseudo_gt",
        "--timestamp",
        "run",
        "--max-num-iterations",
        str(args.max_num_iterations),
        "--vis",
        "tensorboard",
        *(PAPER_TRAIN_ARGS if args.paper_settings else ()),
        *args.train_args,
        "nerfbusters-data",
        "--data",
        str(args.data),
        "--train-videos",
        "0",
        "1",
    ]
    if args.downscale_factor is not None:
        cmd += ["--downscale-factor", str(args.downscale_factor)]
    print("+ " + " ".join(cmd))
    if shutil.which("ns-train") is None:
        raise TwoVideoDataError("ns-train not found on PATH (is nerfstudio installed in this environment?)")
    subprocess.run(cmd, check=True)
    return output_dir / "pseudo_gt" / str(args.train_method) / "run" / "config.yml"


@torch.no_grad()
def render_pseudo_gt(config_path: Path, out: Path, include_training_frames: bool, progress: bool = True) -> dict:
    """Render depth/normals (+ visibility of evaluation frames) of a both-videos run into ``out`` (``progress``: show
    a progress bar)."""
    from prob3d_plugins.common.runs import load_run
    from prob3d_plugins.protocol.evaluate import camera_rays, is_z_depth_model, model_geometry
    from prob3d_plugins.protocol.visibility import FrustumCameras, frustum_visibility_counts

    config, pipeline, checkpoint = load_run(config_path, "test")
    for line in settings_warnings(config):
        print(f"prob3d-pseudo-gt: warning: {line}")
    dm = pipeline.datamanager
    eval_meta = dm.eval_dataset.metadata
    if "two_video_protocol" not in eval_meta:
        raise TwoVideoDataError(f"{config_path}: not trained with the nerfbusters-data parser")
    train_meta = dm.train_dataset.metadata
    if set(train_meta.get("video_indices", [])) == {0}:
        print("prob3d-pseudo-gt: warning: this model was trained on the training video only; the protocol's pseudo-GT")
        print("  is trained on both videos (nerfbusters-data --train-videos 0 1)")
    # written in the dataset's frame (transforms.json's world and units), which the parser maps to its own
    outputs_scale = float(eval_meta["two_video_protocol"]["dataset_scale"])
    rotation = eval_meta["two_video_protocol"]["dataset_rotation"].float()
    training_cameras = FrustumCameras.from_cameras(eval_meta["two_video_protocol"]["training_cameras"])
    z_depth = is_z_depth_model(pipeline.model)
    for sub in ("depths", "normals", "visibility"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    jobs = [(dm.eval_dataset, True)]
    if include_training_frames:
        jobs.append((dm.train_dataset, False))
    pipeline.eval()
    frames: list[str] = []
    todo = []
    for dataset, is_eval in jobs:
        mask = dataset.metadata.get("training_video_mask", [True] * len(dataset))
        todo += [(dataset, is_eval, i) for i in range(len(dataset)) if is_eval or mask[i]]
    with progress_bar(progress) as bar:
        task = bar.add_task("pseudo-GT frames", total=len(todo))
        for dataset, is_eval, i in todo:
            origins, directions, norm = camera_rays(dataset.cameras, i)
            camera = dataset.cameras[i : i + 1].to(pipeline.device)
            outputs = pipeline.model.get_outputs_for_camera(camera=camera)
            depth, normals = model_geometry(outputs, origins, directions, norm, z_depth)
            stem = Path(dataset.image_filenames[i]).stem
            z = (depth / norm / outputs_scale)[..., 0]
            z = torch.where(torch.isfinite(z), z, torch.zeros_like(z))  # accumulation < 0.5: no surface
            np.save(out / "depths" / f"{stem}.npy", z.numpy().astype(np.float32))
            np.save(out / "normals" / f"{stem}.npy", (normals @ rotation).numpy().astype(np.float32))
            if is_eval:
                counts = frustum_visibility_counts(origins + directions * depth, training_cameras)
                counts = torch.where(torch.isfinite(depth[..., 0]), counts, torch.zeros_like(counts))
                np.save(out / "visibility" / f"{stem}.npy", counts.clamp(max=65535).numpy().astype(np.uint16))
            frames.append(stem)
            bar.advance(task)
    manifest = {
        "model": config.method_name,
        "config": str(config_path),
        "checkpoint": str(checkpoint),
        "downscale_factor": getattr(getattr(dm, "dataparser", None), "downscale_factor", None),
        "depth_convention": "z, dataset units",
        "normals": "world frame of transforms.json",
        "frame": PSEUDO_GT_FRAME,
        "frames": frames,
    }
    (out / PSEUDO_GT_MANIFEST).write_text(json.dumps(manifest, indent=2), "utf8")
    return manifest


def run(args: PseudoGTArgs) -> Optional[Path]:
    """Make the pseudo-GT folder; returns it (None when exact GT is kept)."""
    compat.apply()
    if not args.data.is_dir():
        raise TwoVideoDataError(f"{args.data}: not a dataset folder")
    if args.ground_truth == "auto" and _has_exact_gt(args.data):
        print(f"{args.data} has exact depth and normals for every frame; the protocol uses them (nothing written)")
        return None
    if (args.load_config is None) == (args.train_method is None):
        raise TwoVideoDataError("give exactly one of --load-config (a both-videos run) or --train-method")
    target = args.data / PSEUDO_GT_DIR
    if target.exists() and any(target.iterdir()) and not args.overwrite:
        raise TwoVideoDataError(f"{target}: already exists (pass --overwrite to replace it)")
    config = args.load_config
    if config is None:
        config = train_pseudo_gt_model(args, args.data / "pseudo_gt_model")
    check_load_config(config)
    with atomic_folder(target) as tmp:
        render_pseudo_gt(config, tmp, args.include_training_frames, args.progress)
    return target
