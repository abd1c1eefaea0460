"""``prob3d-kplanes``: interpretability outputs of a trained K-Planes run.

- ``time-planes``: PNGs of the space-time planes' deviation from 1 (rows = time, columns = space), per scale and
  plane (xt, yt, zt): where the scene moves.
- ``decompose``: for the evaluation cameras, PNGs of the full render, the static part (space-time planes set to 1)
  and the dynamic residual |rgb - rgb_static|. The same images are named outputs of ``ns-render``
  (``--rendered-output-names rgb rgb_static rgb_dynamic_residual``).
"""

from __future__ import annotations

from typing import Optional, Sequence, Union

import tyro
from typing_extensions import Annotated

from prob3d_plugins.kplanes.interpret import Decompose, TimePlanes, decompose, save_time_planes
from prob3d_plugins.scripts.cli import entrypoint_for, run_tool

Command = Union[
    Annotated[TimePlanes, tyro.conf.subcommand("time-planes")],
    Annotated[Decompose, tyro.conf.subcommand("decompose")],
]
"""The subcommands of ``prob3d-kplanes``."""


def parse(argv: Optional[Sequence[str]] = None) -> Union[TimePlanes, Decompose]:
    """``SUBCOMMAND --load-config CONFIG [OPTIONS]`` -> its options (tyro; exits with status 2 on a bad option)."""
    return tyro.cli(Command, args=argv, prog="prob3d-kplanes", description=__doc__)  # type: ignore[arg-type]


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the chosen subcommand; returns the exit status (2 on bad input)."""
    command = parse(argv)

    def work() -> None:
        paths = save_time_planes(command) if isinstance(command, TimePlanes) else decompose(command)
        print(f"wrote {len(paths)} images to {paths[0].parent if paths else '(nothing)'}")

    return run_tool("prob3d-kplanes", work, bad_input=(ValueError, FileNotFoundError))


entrypoint = entrypoint_for(main)


if __name__ == "__main__":
    entrypoint()
