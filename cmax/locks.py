"""Exclusive locks of a run's output (``fcntl.flock`` on a lock file), so that two runs never write one output.

:func:`exclusive_lock` holds ``FOLDER/NAME`` locked while its block runs; a second holder (another process, or
another open of the file in this one) is refused at once with the exception the caller's ``refused`` makes,
naming who holds the lock (``pid host``, as the lock file says). Used by :func:`cmax.driver.result_lock` (one
``cmax solve`` / ``cmax predict`` per result file) and :func:`learned.train.run_lock` (one trainer per run folder).

The lock belongs to the open file, not to its path: the system drops it with the process, a SIGKILL included, so
the lock file a killed run leaves behind locks nothing. A process forked while a lock is held (a worker of a
process pool) closes its inherited copy of the lock's descriptor at once, so that a worker outliving its parent
does not keep the lock. The file is removed as the lock is given up, and the folder too where it was made here
and holds nothing else. Where ``fcntl`` is missing (Windows) nothing is locked.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

try:
    import fcntl
except ImportError:  # (no flock: Windows; nothing is locked there)
    fcntl = None

__all__ = ["exclusive_lock", "held_by", "lock_holder"]

#: the descriptors of the locks this process holds (closed in a forked child: :func:`_close_in_child`)
_HELD: set[int] = set()


def _close_in_child() -> None:
    """In a process just forked: close the inherited descriptors of the parent's locks (the lock stays the
    parent's, whose descriptors refer to the same open file; it then goes with the parent alone)."""
    for fd in list(_HELD):
        try:
            os.close(fd)
        except OSError:
            pass
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_close_in_child)


def lock_holder(fd: int) -> str:
    """Who holds a lock, as its lock file (open as ``fd``) says (``pid host``, written by :func:`exclusive_lock`)."""
    try:
        words = os.pread(fd, 200, 0).decode("ascii", "replace").split()
    except OSError:
        words = []
    if len(words) >= 2 and words[0].isdigit():
        return f"process {words[0]} on {words[1]}"
    return "another process"


def held_by(path: str | os.PathLike) -> str | None:
    """Who holds the lock file ``path`` now (as :func:`lock_holder` says), or None where nobody does: no such
    file, a killed run's file (locking nothing), no ``fcntl``, or a file that cannot be opened. For a reader
    that only reports (``cmax info``): nothing is made or removed; the lock is taken for the check alone (a
    run starting in that instant could be refused once, naming this process)."""
    if fcntl is None:
        return None
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return lock_holder(fd)
        except OSError:
            return None
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _acquire(folder: Path, name: str, refused: Callable[[str, Path], BaseException]) -> tuple[int, Path, bool]:
    """Lock ``folder/name`` (made, with ``folder``, where missing): ``(fd, path, folder made here)``; raises what
    ``refused(holder, path)`` returns where another holds it, an OSError where the file cannot be made."""
    path = folder / name
    created = False
    while True:
        if not folder.is_dir():
            folder.mkdir(parents=True, exist_ok=True)
            created = True
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except FileNotFoundError:
            if folder.is_dir():  # (a virtual file system's folder, /proc: no file can be made there)
                raise
            continue  # (the folder removed meanwhile by a run that just gave it up)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = lock_holder(fd)
            os.close(fd)
            raise refused(holder, path) from None
        except BaseException:
            os.close(fd)
            raise
        try:  # the file locked is the one at the path still (not one a finishing run removed as it unlocked)
            here = os.stat(path)
            mine = os.fstat(fd)
            if (here.st_dev, here.st_ino) == (mine.st_dev, mine.st_ino):
                return fd, path, created
        except FileNotFoundError:
            pass
        os.close(fd)


def _release(fd: int, path: Path, folder: Path, created: bool) -> None:
    _HELD.discard(fd)
    try:
        path.unlink(missing_ok=True)  # (while still held: a run that opens it now retries on a new file)
    finally:
        os.close(fd)  # the lock goes with the file's last descriptor here
    if created:
        try:
            folder.rmdir()  # only where empty
        except OSError:
            pass


@contextmanager
def exclusive_lock(folder: str | os.PathLike, name: str, refused: Callable[[str, Path], BaseException],
                   unlocked_where_unwritable: bool = False) -> Iterator[Path | None]:
    """Hold the lock file ``folder/name`` (``fcntl.flock``; ``folder`` is made where missing) while the block
    runs (see the module docstring). Where another holds it, raises ``refused(holder, path)`` (``holder``: who,
    e.g. ``"process 123 on host"``; ``path``: the lock file) at once. Yields the lock file's path (None where
    ``fcntl`` is missing: no lock).

    Where the folder or the lock file cannot be made (an OSError: a read-only or virtual file system, a folder
    not writable for this user), that error is raised; with ``unlocked_where_unwritable`` the block runs
    without a lock instead (yields None), for a caller that writes nothing there unless its own checks, with
    their own messages, allow it (a run that nobody can write there needs no lock against another)."""
    folder = Path(folder)
    if fcntl is None:
        yield None
        return
    try:
        fd, path, created = _acquire(folder, name, refused)
    except OSError:
        if not unlocked_where_unwritable:
            raise
        yield None
        return
    try:
        _HELD.add(fd)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode("ascii", "replace"), 0)
        yield path
    finally:
        _release(fd, path, folder, created)
