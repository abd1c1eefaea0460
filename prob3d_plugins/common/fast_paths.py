"""One switch for the fast code paths of issue 31 (training throughput), shared by the K-Planes encoding and field
and the triplane decoder's plane sampling.

``set_fast_path(False)`` runs the code the fast paths replaced, exactly as it was: for the equality tests
(``tests/test_throughput_equality.py``) and the before/after benchmark (``benchmarks/throughput_benchmark.py``).
"""

from __future__ import annotations

_FAST = True


def set_fast_path(enabled: bool) -> None:
    """Use the fast paths (True, the default) or the code they replaced (False)."""
    global _FAST
    _FAST = bool(enabled)


def fast_path() -> bool:
    """Whether the fast paths are on (see :func:`set_fast_path`)."""
    return _FAST
