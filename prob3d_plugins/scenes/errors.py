"""The one error type of the scene generator: its message is printed as a one-line CLI error."""


class SceneError(ValueError):
    """Bad input to the scene generator (unknown mesh, unreadable file, out-of-range option, foreign output folder)."""
