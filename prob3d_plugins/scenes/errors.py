"""The one error type of the scene generator: its message is printed as a one-line CLI error."""

from prob3d_plugins.common.errors import Prob3dError


class SceneError(Prob3dError, ValueError):
    """Bad input to the scene generator (unknown mesh, unreadable file, out-of-range option, foreign output folder)."""
