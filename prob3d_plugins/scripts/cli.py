"""What every prob3d console script shares: nerfstudio's CLI vocabulary, one-line errors and the exit status.

The vocabulary is nerfstudio's: a trained run is always ``--load-config RUN/config.yml`` (checked by
:func:`~prob3d_plugins.common.runs.check_load_config`, which library functions call too), a folder that a command
writes is ``--output-dir``, a file it writes ``--output-path``.

A script's ``main(argv)`` parses its options with tyro and hands the work to :func:`run_tool`, which applies
:func:`prob3d_plugins.common.compat.apply`, runs it, prints any :class:`~prob3d_plugins.common.errors.Prob3dError` (or one of
the extra ``bad_input`` exception types a script names) as ``<tool>: error: <message>`` on stderr and returns 2 for
it (the work's own status, 0 by default, otherwise). :func:`entrypoint_for` makes the console-script entry point
from ``main``.
"""

from __future__ import annotations

import sys
from typing import Callable, Optional, Tuple, Type

from prob3d_plugins.common.errors import CLIError, Prob3dError
from prob3d_plugins.common.runs import check_load_config

__all__ = ["BAD_INPUT_STATUS", "CLIError", "check_load_config", "entrypoint_for", "run_tool"]

BAD_INPUT_STATUS = 2
"""Exit status of every prob3d command for bad input (argparse's, and so tyro's, for a bad option)."""


def run_tool(tool: str, work: Callable[[], Optional[int]], bad_input: Tuple[Type[BaseException], ...] = ()) -> int:
    """Apply the compat fixes, run ``work()`` and return its status (None: 0); a prob3d error (or one of
    ``bad_input``) prints one line and returns :data:`BAD_INPUT_STATUS`."""
    from prob3d_plugins.common import compat

    compat.apply()
    try:
        return int(work() or 0)
    except (Prob3dError, *bad_input) as err:
        message = " ".join(str(err).split()) or type(err).__name__
        print(f"{tool}: error: {message}", file=sys.stderr)
        return BAD_INPUT_STATUS


def entrypoint_for(main: Callable[[], int]) -> Callable[[], None]:
    """The console-script entry point of ``main``: exits with its status."""

    def entrypoint() -> None:
        sys.exit(main())

    entrypoint.__doc__ = "Console-script entry point."
    return entrypoint
