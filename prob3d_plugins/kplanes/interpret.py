"""Interpretability outputs of a trained K-Planes run, as library calls (``prob3d-kplanes`` parses their settings):
:func:`save_time_planes` writes the space-time planes' deviation from 1 as PNGs (rows = time, columns = space, per
scale and plane xt, yt, zt: where the scene moves); :func:`decompose` renders the full image, the static part
(space-time planes set to 1) and the dynamic residual |rgb - rgb_static| for the evaluation cameras (the same images
are named outputs of ``ns-render``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch

from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.common.files import save_png
from prob3d_plugins.common.progress import track
from prob3d_plugins.common.runs import load_pipeline

__all__ = ["Decompose", "TimePlanes", "decompose", "save_time_planes"]


@dataclass
class TimePlanes:
    """Save the space-time planes as images."""

    load_config: Path
    """config.yml of a trained kplanes-dynamic run."""
    output_dir: Path = Path("time_planes")
    """Output folder."""
    upscale: int = 4
    """Nearest-neighbour upscaling of the (small) planes for viewing."""


@dataclass
class Decompose:
    """Render full / static / dynamic-residual images for the evaluation cameras."""

    load_config: Path
    """config.yml of a trained kplanes-dynamic run."""
    output_dir: Path = Path("decomposition")
    """Output folder."""
    split: Literal["test", "val"] = "test"
    """Which split's cameras to render."""
    max_images: int = 8
    """Render at most this many cameras."""
    progress: bool = True
    """Show a progress bar of the rendered cameras (``--no-progress`` for logs)."""


def save_time_planes(args: TimePlanes) -> list[Path]:
    """Write one PNG per scale and space-time plane; returns the written paths."""
    from prob3d_plugins.kplanes.model import time_plane_images

    pipeline = load_pipeline(args.load_config, "inference")
    args.output_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for scale in range(len(pipeline.model.field.encoding.time_planes())):
        for name, image in time_plane_images(pipeline.model, scale).items():
            path = args.output_dir / f"scale{scale}_{name}.png"
            save_png(path, image, upscale=args.upscale)
            written.append(path)
    return written


def decompose(args: Decompose) -> list[Path]:
    """Write rgb / rgb_static / rgb_dynamic_residual PNGs for the split's cameras; returns the written paths."""
    pipeline = load_pipeline(args.load_config, args.split)
    model = pipeline.model
    if not model.config.dynamic:
        raise ConfigError("decompose needs a dynamic k-planes run (kplanes-dynamic)")
    model.config.render_static = True
    dataset = pipeline.datamanager.eval_dataset
    args.output_dir.mkdir(parents=True, exist_ok=True)
    written = []
    count = min(args.max_images, len(dataset))
    for i in track(range(count), f"decompose ({args.split} cameras)", enabled=args.progress):
        camera = dataset.cameras[i : i + 1].to(model.device)
        with torch.no_grad():
            outputs = model.get_outputs_for_camera(camera)
        for key in ("rgb", "rgb_static", "rgb_dynamic_residual"):
            path = args.output_dir / f"{i:04d}_{key}.png"
            save_png(path, outputs[key].cpu().numpy())
            written.append(path)
    return written
