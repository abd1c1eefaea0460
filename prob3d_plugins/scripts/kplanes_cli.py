"""``prob3d-kplanes``: interpretability outputs of a trained K-Planes run.

- ``time-planes``: PNGs of the space-time planes' deviation from 1 (rows = time, columns = space), per scale and
  plane (xt, yt, zt): where the scene moves.
- ``decompose``: for the evaluation cameras, PNGs of the full render, the static part (space-time planes set to 1)
  and the dynamic residual |rgb - rgb_static|. The same images are named outputs of ``ns-render``
  (``--rendered-output-names rgb rgb_static rgb_dynamic_residual``).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Union

import numpy as np
import torch
import tyro
from PIL import Image
from typing_extensions import Annotated


@dataclass
class TimePlanes:
    """Save the space-time planes as images."""

    load_config: Path
    """config.yml of a trained kplanes-dynamic run."""
    out: Path = Path("time_planes")
    """Output folder."""
    upscale: int = 4
    """Nearest-neighbour upscaling of the (small) planes for viewing."""


@dataclass
class Decompose:
    """Render full / static / dynamic-residual images for the evaluation cameras."""

    load_config: Path
    """config.yml of a trained kplanes-dynamic run."""
    out: Path = Path("decomposition")
    """Output folder."""
    split: Literal["test", "val"] = "test"
    """Which split's cameras to render."""
    max_images: int = 8
    """Render at most this many cameras."""


def _save(path: Path, image: np.ndarray, upscale: int = 1) -> None:
    data = np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)
    if upscale > 1:
        data = data.repeat(upscale, axis=0).repeat(upscale, axis=1)
    Image.fromarray(data).save(path)


def save_time_planes(args: TimePlanes) -> list[Path]:
    """Write one PNG per scale and space-time plane; returns the written paths."""
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.models.kplanes import time_plane_images

    _, pipeline, _, _ = eval_setup(args.load_config, test_mode="inference")
    args.out.mkdir(parents=True, exist_ok=True)
    written = []
    for scale in range(len(pipeline.model.field.encoding.time_planes())):
        for name, image in time_plane_images(pipeline.model, scale).items():
            path = args.out / f"scale{scale}_{name}.png"
            _save(path, image, args.upscale)
            written.append(path)
    return written


def decompose(args: Decompose) -> list[Path]:
    """Write rgb / rgb_static / rgb_dynamic_residual PNGs for the split's cameras; returns the written paths."""
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(args.load_config, test_mode=args.split)
    model = pipeline.model
    if not model.config.dynamic:
        raise ValueError("decompose needs a dynamic k-planes run (kplanes-dynamic)")
    model.config.render_static = True
    dataset = pipeline.datamanager.eval_dataset
    args.out.mkdir(parents=True, exist_ok=True)
    written = []
    for i in range(min(args.max_images, len(dataset))):
        camera = dataset.cameras[i : i + 1].to(model.device)
        with torch.no_grad():
            outputs = model.get_outputs_for_camera(camera)
        for key in ("rgb", "rgb_static", "rgb_dynamic_residual"):
            path = args.out / f"{i:04d}_{key}.png"
            _save(path, outputs[key].cpu().numpy())
            written.append(path)
    return written


def main() -> int:
    """Run the chosen subcommand; one-line errors for bad input."""
    command = tyro.cli(
        Union[
            Annotated[TimePlanes, tyro.conf.subcommand("time-planes")],
            Annotated[Decompose, tyro.conf.subcommand("decompose")],
        ],
        prog="prob3d-kplanes",
        description=__doc__,
    )
    try:
        paths = save_time_planes(command) if isinstance(command, TimePlanes) else decompose(command)
    except (ValueError, FileNotFoundError) as err:
        print(f"prob3d-kplanes: error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {len(paths)} images to {paths[0].parent if paths else '(nothing)'}")
    return 0


def entrypoint() -> None:
    """Console-script entry point."""
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
