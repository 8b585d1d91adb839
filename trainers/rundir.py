"""One writer per directory: the lock a training run holds on its run directory (and an experiment on
its results folder) for as long as it writes there.

The lock is ``fcntl.flock`` on ``DIR/.lock``, which holds the holder's PID. The operating system
releases it when the holder's file is closed, also when the process is killed, so a killed run never
leaves a stale lock behind (its ``.lock`` file stays, harmless: nobody holds it). A holder that ends
normally or by an exception removes ``.lock`` while it still holds it; a process that locked the file
just before it was removed sees that the name no longer leads to its file and locks the new one, so
the removal never lets two holders in. While a directory is held, SIGTERM unwinds the holder like Ctrl-C does
(``finally`` blocks run; a SIGTERM handler the program set already is kept) and the ``*.tmp`` files,
the halves of writes that did not finish, are removed on the way out: the directory's and those of
the folders the holder names (an experiment's ``histories/``). Not every folder below: an experiment's
job run directories are held, and cleaned, by their own jobs, and a run directory given by mistake
(``--force --out ~``) must not lose the ``*.tmp`` files of a whole tree.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

LOCK_NAME = ".lock"
SIGTERM_EXIT_STATUS = 128 + signal.SIGTERM  # what a shell reports for a process ended by SIGTERM
_PR_SET_PDEATHSIG = 1  # from linux/prctl.h

# Directories this process holds, with their lock files' descriptors: lock_holder does not report this
# process, and a forked child closes its copies of them.
_held: dict[Path, int] = {}


def _forget_locks_in_child() -> None:
    """In a forked child (trainers.parallel's learner workers): close its copies of the lock files.
    The parent keeps its locks (a flock lock lasts while any descriptor of the open file does), and a
    child outliving a killed parent must not keep the directory locked."""
    for fd in _held.values():
        with contextlib.suppress(OSError):
            os.close(fd)
    _held.clear()


os.register_at_fork(after_in_child=_forget_locks_in_child)


def die_with_parent(parent_pid: int | None = None) -> None:
    """Ask Linux to kill this process (SIGKILL) when the thread that started it dies, whatever it is
    doing then, so that a worker never outlives its killed parent holding a lock. With ``parent_pid``,
    a process whose parent died before the request (it has been re-parented) exits at once."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(1)


def wait_until_released(directory: Path, timeout_s: float) -> None:
    """Wait up to ``timeout_s`` for another process to let go of ``directory`` (a worker of a killed
    sweep, being killed with it, releases its job's lock a moment after its parent died)."""
    deadline = time.monotonic() + timeout_s
    while lock_holder(directory) is not None and time.monotonic() < deadline:
        time.sleep(0.05)


class DirectoryInUse(RuntimeError):
    """Another process holds the lock of a run directory or results folder."""


def lock_holder(directory: Path) -> int | None:
    """The PID that holds ``directory``'s lock, or None when nobody (or this process) holds it."""
    path = Path(directory) / LOCK_NAME
    if Path(directory).resolve() in _held or not path.exists():
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return _pid_in(fd)
    finally:
        os.close(fd)  # closing releases a lock taken just to probe
    return None


def _pid_in(fd: int) -> int:
    text = os.pread(fd, 32, 0).decode(errors="replace").strip()
    return int(text) if text.isdigit() else -1


def in_use_message(directory: Path, pid: int, what: str) -> str:
    holder = f"PID {pid}" if pid > 0 else "a process that has not yet written its PID"
    return (f"{what} {directory} is in use by another uav-marl process ({holder}); wait for it to finish or "
            f"choose another directory")


@contextlib.contextmanager
def hold_directory(directory: str | Path, what: str = "run directory", folders: tuple[str, ...] = (),
                   check: Callable[[Path], None] | None = None) -> Iterator[Path]:
    """Hold ``directory`` (created if missing) for the block: DirectoryInUse at once if another
    process (or another hold in this one) holds it; SIGTERM becomes SystemExit(143) in the block; at
    its end, the ``*.tmp`` files of ``directory`` and of its subfolders ``folders`` are removed.

    ``check(directory)`` runs once the lock is taken, so that what it sees cannot change before the
    block: if it raises, the directory is left as it was (no lock file where there was none, a
    directory made here removed again, its ``*.tmp`` files kept) and the error propagates."""
    directory = Path(directory)
    made = not directory.exists()
    directory.mkdir(parents=True, exist_ok=True)
    had_lock_file = (directory / LOCK_NAME).exists()
    fd = _lock(directory, what)
    if check is not None:
        try:
            check(directory)
        except BaseException:
            if not had_lock_file:
                with contextlib.suppress(OSError):
                    (directory / LOCK_NAME).unlink()  # still held, as at the end of the block
            os.close(fd)
            if made:
                with contextlib.suppress(OSError):
                    directory.rmdir()
            raise
    key = directory.resolve()
    _held[key] = fd
    try:
        with _sigterm_unwinds():
            yield directory
    finally:
        if _held.get(key) == fd:  # not in a forked child, which has let go of the directory
            for folder in (directory, *(directory / name for name in folders)):
                for leftover in folder.glob("*.tmp"):
                    leftover.unlink(missing_ok=True)
            del _held[key]
            with contextlib.suppress(OSError):
                (directory / LOCK_NAME).unlink()  # still held: see the module docstring
            os.close(fd)


def _lock(directory: Path, what: str) -> int:
    """The descriptor of ``directory``'s lock file, locked and holding this PID; DirectoryInUse if
    another process holds it."""
    path = directory / LOCK_NAME
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _pid_in(fd)
            os.close(fd)
            raise DirectoryInUse(in_use_message(directory, pid, what)) from None
        try:
            if os.path.samestat(os.fstat(fd), os.stat(path)):
                break
        except FileNotFoundError:
            pass
        os.close(fd)  # its holder removed it between our open and our lock: lock the file there now
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def directory_problem(directory: Path) -> str | None:
    """Why ``directory`` cannot be used as a run directory or results folder (made with its missing
    parents, files written in it), or None."""
    if directory.exists() and not directory.is_dir():
        return "is a file, not a folder"
    return folder_problem(directory)


def folder_problem(folder: Path) -> str | None:
    """Why files cannot be created in ``folder`` (made with its missing parents), or None."""
    existing = next(p for p in (folder, *folder.parents) if p.exists())
    if not existing.is_dir():
        return f"cannot be created: {existing} is a file, not a folder"
    if os.statvfs(existing).f_flag & os.ST_RDONLY:
        return f"is on a read-only filesystem ({existing})"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"is not writable ({existing})"
    return None


@contextlib.contextmanager
def _sigterm_unwinds() -> Iterator[None]:
    """SIGTERM raises SystemExit in the main thread (signal handlers can only be set there), unless
    the program already handles SIGTERM (``uav-marl experiment`` turns it into KeyboardInterrupt)."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL):
        yield
        return

    def unwind(signum: int, frame: object) -> None:
        raise SystemExit(SIGTERM_EXIT_STATUS)

    previous = signal.signal(signal.SIGTERM, unwind)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
