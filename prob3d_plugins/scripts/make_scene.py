"""``prob3d-make-scene``: render toy scenes with exact ground truth (depth, normals, masks) from real meshes.

One subcommand per scene kind: ``static``, ``dynamic``, ``appearance``, ``object-removal``, ``collection``.
Example: ``prob3d-make-scene static --output-dir data/demo --resolution 64 --num-train 24 --num-eval 8``.
"""

from __future__ import annotations

from typing import Optional, Sequence

import tyro

from prob3d_plugins.scenes.generate import KINDS, SceneOptions, generate
from prob3d_plugins.scripts.cli import entrypoint_for, run_tool


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments, generate the scene, and return the exit status (2 on bad input)."""
    options: SceneOptions = tyro.extras.subcommand_cli_from_dict(
        dict(KINDS), args=argv, prog="prob3d-make-scene", description=__doc__
    )

    def work() -> None:
        stats = generate(options)
        if stats.skipped:
            print(f"{stats.out} already holds this dataset; nothing to do")
        else:
            rate = stats.rays / max(stats.seconds, 1e-9)
            print(f"wrote {stats.frames} frames to {stats.out} in {stats.seconds:.1f} s ({rate / 1e6:.2f} M rays/s)")

    return run_tool("prob3d-make-scene", work)


entrypoint = entrypoint_for(main)


if __name__ == "__main__":
    entrypoint()
