"""The one exception base class of prob3d, and how its errors read inside nerfstudio's commands.

Every error that prob3d raises for bad input (a missing mask, a corrupt checkpoint, a frame name the two-video
parser cannot place, ...) derives from :class:`Prob3dError` and carries a message that is one complete line: what
is wrong, where, and what to try. prob3d's own CLIs print that line. Raised inside nerfstudio's ``ns-train``,
``ns-eval``, ``ns-render`` or the viewer, the same errors would end in a traceback of hundreds of lines, so
:func:`install_one_line_errors` (called by :func:`prob3d_plugins.common.compat.apply`, i.e. whenever nerfstudio discovers
our plugins inside one of nerfstudio's commands) installs a ``sys.excepthook`` that prints just ``error: <message>``
for them and exits non-zero. Set ``PROB3D_TRACEBACK=1`` to get the full traceback back. Other exceptions, including
one raised while a prob3d error was being handled, are left to the previous hook.
"""

from __future__ import annotations

import os
import sys
from types import TracebackType
from typing import Optional

__all__ = [
    "TRACEBACK_ENV_VAR",
    "CLIError",
    "ConfigError",
    "DataError",
    "MissingFileError",
    "OutputExistsError",
    "Prob3dError",
    "TwoVideoDataError",
    "find_prob3d_error",
    "install_one_line_errors",
]

TRACEBACK_ENV_VAR = "PROB3D_TRACEBACK"
"""Environment variable that, when set to 1/true, shows the full traceback of prob3d errors."""

_HOOK_MARK = "_prob3d_one_line_errors"


class Prob3dError(Exception):
    """Base class of prob3d's errors about bad input: the message is one line that says what to do."""


class ConfigError(Prob3dError, ValueError):
    """An option, or a combination of options, that prob3d cannot run: an unknown name, a value out of range, or a
    method paired with a dataparser it cannot use. Still a ``ValueError``, as these were before."""


class DataError(Prob3dError, ValueError):
    """Data that cannot be read or lacks what the command needs: a file that is not valid JSON (a truncated copy, say),
    a scene without the masks or exact renders an evaluation needs, images and renders of different sizes. The
    message names the file. Still a ``ValueError``."""


class CLIError(Prob3dError, ValueError):
    """Bad command-line input (a missing or wrong ``--load-config``, an option a command cannot use); printed as a
    one-line error (exit status 2)."""


class MissingFileError(Prob3dError, FileNotFoundError):
    """A file that the command needs and that does not exist (the message names it and says what writes it)."""


class OutputExistsError(Prob3dError, FileExistsError):
    """An output that exists already and that prob3d does not replace without ``--overwrite``."""


class TwoVideoDataError(DataError):
    """Bad two-video data (the Nerfbusters protocol's layout): the message names the file and is printed as a one-line
    error by our CLIs. Raised by the ``nerfbusters-data`` parser, ``prob3d-process-two-videos``,
    ``prob3d-pseudo-gt`` and the protocol evaluation; also importable from
    :mod:`prob3d_plugins.protocol.dataparser`."""


def find_prob3d_error(error: Optional[BaseException]) -> Optional[Prob3dError]:
    """Return ``error`` or the first :class:`Prob3dError` in its ``__cause__`` / ``__context__`` chain, or None."""
    seen: set[int] = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, Prob3dError):
            return error
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return None


def _wants_traceback() -> bool:
    return os.environ.get(TRACEBACK_ENV_VAR, "").strip().lower() in {"1", "true", "yes", "on"}


def install_one_line_errors() -> bool:
    """Make uncaught prob3d errors print as one line (``error: ...``) in this process; idempotent.

    Only the top-level hook changes: prob3d errors caught by the caller behave as before. Only an uncaught exception
    that *is* a :class:`Prob3dError` prints as one line; any other, even one raised while a prob3d error was being
    handled, goes to the previous hook with its traceback. The interpreter still exits with status 1. Returns
    whether the hook is installed (it is not when ``PROB3D_TRACEBACK`` is set).
    """
    if _wants_traceback():
        return False
    previous = sys.excepthook
    if getattr(previous, _HOOK_MARK, False):
        return True

    def hook(kind: type[BaseException], value: BaseException, tb: Optional[TracebackType]) -> None:
        # Only the exception being reported counts: another one raised while a prob3d error was being handled (its
        # __context__ or __cause__ a Prob3dError) is a different failure and keeps its full traceback.
        if not isinstance(value, Prob3dError) or _wants_traceback():
            previous(kind, value, tb)
            return
        print(f"error: {value} (set {TRACEBACK_ENV_VAR}=1 for the traceback)", file=sys.stderr)

    setattr(hook, _HOOK_MARK, True)
    sys.excepthook = hook
    return True
