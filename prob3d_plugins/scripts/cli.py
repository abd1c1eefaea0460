"""What every prob3d console script shares: the compat fixes, one-line errors and the exit status.

A script's ``main(argv)`` parses its options with tyro and hands the work to :func:`run_tool`, which applies
:func:`prob3d_plugins.compat.apply`, runs it, prints any :class:`~prob3d_plugins.errors.Prob3dError` as
``<tool>: error: <message>`` on stderr and returns 2 for it (0 otherwise). :func:`entrypoint_for` makes the
console-script entry point from ``main``.
"""

from __future__ import annotations

import sys
from typing import Callable, Optional

from prob3d_plugins.errors import Prob3dError

__all__ = ["CLIError", "entrypoint_for", "run_tool"]


class CLIError(Prob3dError, ValueError):
    """Bad command-line input; printed as a one-line error (exit status 2)."""


def run_tool(tool: str, work: Callable[[], Optional[int]]) -> int:
    """Apply the compat fixes, run ``work()`` and return its status (None: 0); a prob3d error prints one line, 2."""
    from prob3d_plugins import compat

    compat.apply()
    try:
        return int(work() or 0)
    except Prob3dError as err:
        print(f"{tool}: error: {err}", file=sys.stderr)
        return 2


def entrypoint_for(main: Callable[[], int]) -> Callable[[], None]:
    """The console-script entry point of ``main``: exits with its status."""

    def entrypoint() -> None:
        sys.exit(main())

    entrypoint.__doc__ = "Console-script entry point."
    return entrypoint
