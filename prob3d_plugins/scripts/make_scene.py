"""``prob3d-make-scene``: render toy scenes with exact ground truth (depth, normals, masks) from real meshes.

One subcommand per scene kind: ``static``, ``dynamic``, ``appearance``, ``object-removal``, ``collection``.
Example: ``prob3d-make-scene static --out data/demo --resolution 64 --num-train 24 --num-eval 8``.
"""

from __future__ import annotations

import sys
from typing import Optional, Sequence

import tyro

from prob3d_plugins.scenes.errors import SceneError
from prob3d_plugins.scenes.generate import KINDS, SceneOptions, generate


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments, generate the scene, and return the exit status (2 on bad input)."""
    options: SceneOptions = tyro.extras.subcommand_cli_from_dict(
        dict(KINDS), args=argv, prog="prob3d-make-scene", description=__doc__
    )
    try:
        stats = generate(options)
    except SceneError as err:
        print(f"prob3d-make-scene: error: {err}", file=sys.stderr)
        return 2
    if stats.skipped:
        print(f"{stats.out} already holds this dataset; nothing to do")
    else:
        rate = stats.rays / max(stats.seconds, 1e-9)
        print(f"wrote {stats.frames} frames to {stats.out} in {stats.seconds:.1f} s ({rate / 1e6:.2f} M rays/s)")
    return 0


def entrypoint() -> None:
    """Console-script entry point."""
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
