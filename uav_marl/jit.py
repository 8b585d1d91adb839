"""How the package's numba kernels are compiled (uav_marl.kernel, uav_marl.fading_draws).

Kernels are compiled on first use and cached on disk: in ``NUMBA_CACHE_DIR`` when it is set, else
next to their source file, else (read-only install) in numba's per-user cache directory; where no
location is writable they are compiled again in every process.

Compiling them takes up to a minute, in silence; :func:`say_when_compiling` (called by the
``uav-marl`` front end for every command) prints one line when it starts.
"""

from __future__ import annotations

import multiprocessing
import sys
import threading
from typing import Any

import numba
from numba.core import event

MAX_THREADS = numba.config.NUMBA_NUM_THREADS  # the size of numba's thread pool
COMPILING_NOTICE = ("compiling the simulator's kernels (the first run after an install or an upgrade does; "
                    "up to a minute, then they are cached) ...")

_kernels: set[Any] = set()  # the Python functions of the package's kernels (what compiled() was given)
_notice: _CompilingNotice | None = None


class _ProcessFlag:
    """Whether the notice was said, for this process alone: the shape of a multiprocessing Value,
    which would start multiprocessing's resource tracker, a process, in every command."""

    def __init__(self) -> None:
        self.value = 0
        self._lock = threading.Lock()

    def get_lock(self) -> threading.Lock:
        return self._lock


class _CompilingNotice(event.Listener):
    """Prints COMPILING_NOTICE when numba starts compiling one of the package's kernels (a kernel
    loaded from the cache is not compiled), once for all the processes that share ``said``."""

    def __init__(self, said: Any) -> None:
        self.said = said

    def on_start(self, compile_event: event.Event) -> None:
        if compile_event.data["dispatcher"].py_func not in _kernels:
            return
        with self.said.get_lock():
            if self.said.value:
                return
            self.said.value = 1
        print(COMPILING_NOTICE, file=sys.stderr, flush=True)

    def on_end(self, compile_event: event.Event) -> None:
        pass


def say_when_compiling(said: Any = None) -> None:
    """From now on, print :data:`COMPILING_NOTICE` to stderr when this process starts compiling the
    first of the package's kernels (at most once; a second call changes nothing). ``said``, the flag
    of :func:`compiling_notice_flag` in the process that started this one, makes it once for both
    (a sweep's workers, which would otherwise each say it as they compile side by side)."""
    global _notice
    if _notice is None:
        _notice = _CompilingNotice(_ProcessFlag() if said is None else said)
        event.register("numba:compile", _notice)


def compiling_notice_flag() -> Any:
    """The flag to pass to :func:`say_when_compiling` in a spawned process (None where this process
    says nothing): from now on shared by this process and those it passes it to."""
    if _notice is not None and isinstance(_notice.said, _ProcessFlag):
        _notice.said = multiprocessing.get_context("spawn").Value("b", _notice.said.value)
    return None if _notice is None else _notice.said


def compiled(function, **options):
    """numba.njit with the on-disk cache, or without it where numba finds no writable cache location."""
    _kernels.add(function)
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
