"""Reading the JSON files that users hand to prob3d (``transforms.json``, ``collection.json``, manifests).

``json.loads(path.read_text())`` on a truncated or foreign file ends in a ``JSONDecodeError`` whose traceback runs
through nerfstudio's dataparser machinery; :func:`read_json` raises a :class:`~prob3d_plugins.common.errors.Prob3dError`
instead, one line naming the file, which nerfstudio's commands and ours print as ``error: ...``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Union

from prob3d_plugins.common.errors import DataError, Prob3dError

__all__ = ["read_json"]


def read_json(path: Union[str, Path], error: type[Prob3dError] = DataError) -> Any:
    """The JSON document at ``path``. A file that is missing, unreadable or not valid JSON (a truncated copy, say)
    raises ``error`` (a :class:`DataError` unless the caller names its own class) with one line naming the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise error(f"{path}: cannot be read ({getattr(err, 'strerror', None) or err})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise error(
            f"{path}: not valid JSON ({err.msg} at line {err.lineno}, column {err.colno}); is the file complete?"
        ) from None
