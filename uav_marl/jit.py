"""How the package's numba kernels are compiled (uav_marl.kernel, uav_marl.fading_draws).

Kernels are compiled on first use and cached on disk: in ``NUMBA_CACHE_DIR`` when it is set, else
next to their source file, else (read-only install) in numba's per-user cache directory; where no
location is writable they are compiled again in every process.
"""

from __future__ import annotations

import numba

MAX_THREADS = numba.config.NUMBA_NUM_THREADS  # the size of numba's thread pool


def compiled(function, **options):
    """numba.njit with the on-disk cache, or without it where numba finds no writable cache location."""
    try:
        return numba.njit(cache=True, **options)(function)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return numba.njit(**options)(function)


def compiled_parallel(function):
    """For the kernels whose numba.prange loops run on numba's threads."""
    return compiled(function, parallel=True)


def compiled_inline(function):
    """For the small scalar helpers called inside the per-copy loops, inlined there by numba so that
    no call is made per copy or per user. (Helpers that take arrays are called once per range of
    copies instead: a call updates the reference count of every array it is passed, atomically.)"""
    return compiled(function, inline="always")
