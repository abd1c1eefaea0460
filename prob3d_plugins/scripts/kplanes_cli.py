"""``prob3d-kplanes``: interpretability outputs of a trained K-Planes run.

- ``time-planes``: PNGs of the space-time planes' deviation from 1 (rows = time, columns = space), per scale and
  plane (xt, yt, zt): where the scene moves.
- ``decompose``: for the evaluation cameras, PNGs of the full render, the static part (space-time planes set to 1)
  and the dynamic residual |rgb - rgb_static|. The same images are named outputs of ``ns-render``
  (``--rendered-output-names rgb rgb_static rgb_dynamic_residual``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Sequence, Union

import torch
import tyro
from typing_extensions import Annotated

from prob3d_plugins.common.files import save_png
from prob3d_plugins.common.progress import track
from prob3d_plugins.scripts.cli import CLIError, check_load_config, entrypoint_for, run_tool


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
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.kplanes.model import time_plane_images

    _, pipeline, _, _ = eval_setup(check_load_config(args.load_config), test_mode="inference")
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
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(check_load_config(args.load_config), test_mode=args.split)
    model = pipeline.model
    if not model.config.dynamic:
        raise CLIError("decompose needs a dynamic k-planes run (kplanes-dynamic)")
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


Command = Union[
    Annotated[TimePlanes, tyro.conf.subcommand("time-planes")],
    Annotated[Decompose, tyro.conf.subcommand("decompose")],
]
"""The subcommands of ``prob3d-kplanes``."""


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the chosen subcommand; returns the exit status (2 on bad input)."""
    command = tyro.cli(Command, args=argv, prog="prob3d-kplanes", description=__doc__)  # type: ignore[arg-type]

    def work() -> None:
        paths = save_time_planes(command) if isinstance(command, TimePlanes) else decompose(command)
        print(f"wrote {len(paths)} images to {paths[0].parent if paths else '(nothing)'}")

    return run_tool("prob3d-kplanes", work, bad_input=(ValueError, FileNotFoundError))


entrypoint = entrypoint_for(main)


if __name__ == "__main__":
    entrypoint()
