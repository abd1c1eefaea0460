"""``prob3d-pseudo-gt``: pseudo-ground truth for the evaluation video of a real two-video dataset.

The command line of :func:`prob3d_plugins.protocol.pseudo_gt.run` (that module's docstring is this command's
``--help``).
"""

from __future__ import annotations

import subprocess
from typing import Optional, Sequence

import tyro

from prob3d_plugins.protocol import pseudo_gt
from prob3d_plugins.protocol.pseudo_gt import PseudoGTArgs, run
from prob3d_plugins.scripts.cli import entrypoint_for, run_tool


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments, run, and return the exit status (2 on bad input)."""
    args = tyro.cli(PseudoGTArgs, args=argv, prog="prob3d-pseudo-gt", description=pseudo_gt.__doc__)

    def work() -> None:
        target = run(args)
        if target is not None:
            print(f"wrote pseudo-ground truth to {target}")

    return run_tool("prob3d-pseudo-gt", work, bad_input=(subprocess.CalledProcessError,))


entrypoint = entrypoint_for(main)
