"""Process settings that make CPU training steps faster without changing a single value they compute.

- :func:`keep_freed_memory`: glibc's ``malloc`` hands every tensor larger than its mmap threshold (128 KiB at first,
  raised only as such blocks are freed) fresh pages from the kernel and returns them on ``free``, so a training step
  that allocates a few hundred MB of activations pays thousands of page faults (zero-filled pages) every step: about
  9,000 per ``kplanes-small`` step at 1024 rays on this project's 2-core CPU, 10-25% of its CPU time
  (``benchmarks/throughput_benchmark.py``). Raising the mmap threshold to its maximum (32 MiB on 64-bit) and keeping
  freed memory in the heap (trim threshold, top pad) lets the next step reuse the same, already mapped pages. The
  price is resident memory that stays at the step's peak instead of shrinking between steps.

Nothing here runs on import; ``PROB3D_CPU_TUNING=0`` turns :func:`keep_freed_memory` off.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_MAX = 32 * 2**20
"""glibc's largest mmap threshold on 64-bit systems (``DEFAULT_MMAP_THRESHOLD_MAX``)."""

_applied = False


def keep_freed_memory(trim_threshold: int = 1 << 30, top_pad: int = 64 * 2**20) -> bool:
    """Tell glibc ``malloc`` to keep freed blocks up to 32 MiB in the heap (see the module docstring).

    Returns whether the settings were applied (False off Linux/glibc, when ``PROB3D_CPU_TUNING=0``, or when the
    ``MALLOC_*`` environment variables already choose them). Idempotent.
    """
    global _applied
    if _applied:
        return True
    if os.environ.get("PROB3D_CPU_TUNING", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    if any(k in os.environ for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")):
        return False  # the user chose
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False  # not glibc (musl has no mallopt)
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    ok = (
        mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX) == 1
        and mallopt(M_TRIM_THRESHOLD, int(trim_threshold)) == 1
        and mallopt(M_TOP_PAD, int(top_pad)) == 1
    )
    _applied = ok
    return ok
