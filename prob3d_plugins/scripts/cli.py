"""What every prob3d console script shares: nerfstudio's CLI vocabulary, one-line errors and the exit status.

The vocabulary is nerfstudio's: a trained run is always ``--load-config RUN/config.yml`` (checked by
:func:`check_load_config`), a folder that a command writes is ``--output-dir``, a file it writes ``--output-path``.

A script's ``main(argv)`` parses its options with tyro and hands the work to :func:`run_tool`, which applies
:func:`prob3d_plugins.common.compat.apply`, runs it, prints any :class:`~prob3d_plugins.common.errors.Prob3dError` (or one of
the extra ``bad_input`` exception types a script names) as ``<tool>: error: <message>`` on stderr and returns 2 for
it (the work's own status, 0 by default, otherwise). :func:`entrypoint_for` makes the console-script entry point
from ``main``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable, Optional, Tuple, Type

from prob3d_plugins.common.errors import Prob3dError

__all__ = ["BAD_INPUT_STATUS", "CLIError", "check_load_config", "entrypoint_for", "run_tool"]

BAD_INPUT_STATUS = 2
"""Exit status of every prob3d command for bad input (argparse's, and so tyro's, for a bad option)."""


class CLIError(Prob3dError, ValueError):
    """Bad command-line input; printed as a one-line error (exit status 2)."""


def check_load_config(path: Optional[Path], flag: str = "--load-config") -> Path:
    """``path`` if it is a file; else a :class:`CLIError` that names the flag and what it wants."""
    if path is None:
        raise CLIError(f"{flag} is required: the config.yml of a trained run")
    path = Path(path)
    if path.is_dir() and (path / "config.yml").is_file():
        raise CLIError(f"{flag} {path}: a run folder; give its config.yml ({path / 'config.yml'})")
    if not path.is_file():
        raise CLIError(f"{flag} {path}: not found (give the config.yml of a trained run)")
    return path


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
