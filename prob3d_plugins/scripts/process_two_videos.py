"""``prob3d-process-two-videos``: two captures of one scene -> a ``nerfbusters-data`` dataset, with nothing but pip.

The command line of :func:`prob3d_plugins.protocol.process_videos.run` (its docstring is this command's ``--help``).
"""

from __future__ import annotations

from typing import Optional, Sequence

import tyro

from prob3d_plugins.protocol import process_videos
from prob3d_plugins.protocol.process_videos import ProcessTwoVideosArgs, run
from prob3d_plugins.scripts.cli import entrypoint_for, run_tool


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments, process, and return the exit status (2 on bad input or a failed reconstruction)."""
    args = tyro.cli(
        ProcessTwoVideosArgs, args=argv, prog="prob3d-process-two-videos", description=process_videos.__doc__
    )

    def work() -> None:
        manifest = run(args)
        counts = [len(v["frames"]) for v in manifest["videos"].values()]
        print(f"wrote {counts[0]} training and {counts[1]} evaluation frames to {args.output_dir / 'images'}")
        poses = manifest["poses"]
        if poses is None:
            print(
                "poses were not estimated (--poses none); rerun with --overwrite and --poses pycolmap for "
                "transforms.json"
            )
        else:
            reg = poses["registered"]
            print(
                f"registered {reg[0]}/{counts[0]} training and {reg[1]}/{counts[1]} evaluation frames in one "
                f"reconstruction ({poses['tool']}, {poses['matching']} matching); wrote "
                f"{args.output_dir / 'transforms.json'}"
            )

    return run_tool("prob3d-process-two-videos", work)


entrypoint = entrypoint_for(main)
