"""Atomic file writes: results, parts, checkpoints and figures are never seen half-written.

A file is written to a temporary file in the target's own folder (so the final move is a rename on
one file system) and moved into place with ``os.replace`` only once it is complete; on any error the
temporary file is removed and the target is untouched. The moved file gets the usual permissions
(``0o666`` less the process umask), not ``mkstemp``'s private ``0o600``. The temporary's data are flushed
to the disk (``os.fsync``) before the move and the folder after it (where the OS and the file system allow),
so that after a power loss the target holds the old content or the new, not an empty or truncated file;
a writer whose files are checked when read back may ask for no flush (``sync=False``: the part files).

A temporary file is named ``.NAME.PID-HOST.XXXXXXXX.tmp`` (``PID``: the writing process, ``HOST``: a tag of
its machine). A process killed while writing cannot remove its own, so the first temporary file a process
makes in a folder first removes those there that a process of this machine wrote, that no longer runs,
and that nothing touched for a minute (:func:`remove_stale_temps`).
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import shutil
import socket
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["DISK_FULL", "NO_FSYNC", "STALE_AFTER_S", "atomic_path", "commit_temp", "discard_temp", "free_bytes",
           "file_sha256", "fsync_path", "host_tag", "make_temp", "read_only", "refuse_read_only", "remove_stale_temps",
           "require_free", "sweep_once", "temp_prefix", "write_text_atomic"]


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


#: (pid, folder) pairs whose stale temporaries this process has removed already (once per folder: a
#: folder of many part files is not listed again for each)
_SWEPT: set = set()

#: The errnos of a full disk or of a full quota
DISK_FULL = frozenset({errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)})

#: The errnos of a file system that cannot flush a file or folder (``fsync``): nothing to do there
NO_FSYNC = frozenset({errno.EINVAL, getattr(errno, "ENOTSUP", errno.EINVAL),
                      getattr(errno, "EOPNOTSUPP", errno.EINVAL)})

#: A temporary untouched for less than this is never removed, whatever its name says (a writer in another
#: PID namespace of this host that looks dead from here)
STALE_AFTER_S = 60.0


def host_tag() -> str:
    """6 hex digits of this machine's name: a temporary's PID means something only on the machine that wrote
    it (folders on a shared file system are written from several)."""
    return hashlib.sha1(socket.gethostname().encode("utf-8", "replace")).hexdigest()[:6]


def temp_prefix(name: str) -> str:
    """``.NAME.PID-HOST.``: the start of the name of a temporary for ``name`` written by this process (the
    random part and ``.tmp`` follow: ``tempfile.mkstemp(prefix=temp_prefix(name), suffix=".tmp")``)."""
    return f".{name}.{os.getpid()}-{host_tag()}."


_TEMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)-(?P<host>[0-9a-f]{6})\.[a-z0-9_]{8}\.tmp$")


def _writer_pid(entry: str) -> int | None:
    """The PID in the name of a temporary of :func:`temp_prefix` written on this machine, or None."""
    m = _TEMP.match(entry)
    return int(m["pid"]) if m and m["host"] == host_tag() else None


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # another user's process
    return True


def _last_touched(path: str) -> float:
    """The newest modification time of ``path`` and, for a folder, of everything in it."""
    newest = os.lstat(path).st_mtime
    if os.path.isdir(path) and not os.path.islink(path):
        for root, dirs, files in os.walk(path):
            for name in dirs + files:
                try:
                    newest = max(newest, os.lstat(os.path.join(root, name)).st_mtime)
                except OSError:
                    pass
    return newest


def remove_stale_temps(folder: str | os.PathLike) -> list[Path]:
    """Remove the temporaries (files or folders named by :func:`temp_prefix`) in ``folder`` that this machine's
    processes wrote, whose process no longer runs and that nothing touched for :data:`STALE_AFTER_S`; returns
    what was removed. Those of running processes, this one's included, and other names are kept."""
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    now = time.time()
    for entry in entries:
        pid = _writer_pid(entry.name)
        if pid is None or pid == os.getpid() or _running(pid):
            continue
        try:
            if now - _last_touched(entry.path) < STALE_AFTER_S:
                continue
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path)
            else:
                os.unlink(entry.path)
            removed.append(Path(entry.path))
        except OSError:
            pass  # gone already, or not ours to remove
    return removed


def sweep_once(folder: str | os.PathLike) -> None:
    """:func:`remove_stale_temps` of ``folder``, the first time this process asks for it."""
    key = (os.getpid(), os.path.abspath(folder))
    if key not in _SWEPT and os.path.isdir(folder):
        remove_stale_temps(folder)
        _SWEPT.add(key)


def _statvfs(path):
    """``os.statvfs(path)``, or None where the platform has none (the mount flags' one source)."""
    statvfs = getattr(os, "statvfs", None)
    return None if statvfs is None else statvfs(path)


def _existing(path: str | os.PathLike) -> Path:
    """``path``, or its nearest folder that exists: the file system that holds (or would hold) it."""
    where = Path(path).absolute()
    while not where.exists() and where != where.parent:  # (exists() raises for an unsearchable folder)
        where = where.parent
    return where


def read_only(path: str | os.PathLike) -> bool:
    """Whether the file system that holds (or would hold) ``path`` is mounted read-only (False where that
    cannot be told)."""
    try:
        st = _statvfs(_existing(path))
    except OSError:
        return False
    return st is not None and bool(st.f_flag & getattr(os, "ST_RDONLY", 1))


def free_bytes(path: str | os.PathLike) -> int | None:
    """Bytes free for this user on the disk that holds (or would hold) ``path``, or None where it cannot
    be told: a file system that reports no size at all (a virtual one, ``/proc``, some FUSE mounts: its
    "0 free" is no measure), or one mounted read-only (its free space is not what stops a write:
    :func:`refuse_read_only` says what does)."""
    try:
        where = _existing(path)
        usage = shutil.disk_usage(where)
    except OSError:
        return None
    if usage.total == 0 or read_only(where):
        return None
    return int(usage.free)


def refuse_read_only(path: str | os.PathLike, what: str) -> None:
    """``OSError(EROFS)`` naming ``path`` and ``what`` was to be written there where its file system is
    mounted read-only: said so before a write, not as "0 GB free" or an error of the library writing."""
    if read_only(path):
        raise OSError(errno.EROFS, f"{path}: {what} cannot be written there: the file system of "
                                   f"{_existing(path)} is mounted read-only")


def require_free(path: str | os.PathLike, nbytes: int, what: str) -> None:
    """``OSError(ENOSPC)`` naming ``path`` where its disk has fewer than ``nbytes`` free: checked before a
    write that HDF5 or torch would fail badly (a crash, or an error that names no file) on a full disk
    (``OSError(EROFS)`` where it is mounted read-only: :func:`refuse_read_only`; no check where the free
    space cannot be told: :func:`free_bytes`)."""
    refuse_read_only(path, what)
    free = free_bytes(path)
    if free is not None and nbytes > free:
        raise OSError(errno.ENOSPC, f"{path}: {what} needs up to {nbytes / 1e9:.3g} GB, but its disk has "
                                    f"{free / 1e9:.3g} GB free")


def make_temp(path: str | os.PathLike) -> Path:
    """A new empty temporary file beside ``path`` (its folder is created if needed; the first in a folder
    removes the stale temporaries of killed processes there)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_once(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path.name), suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(tmp)


def fsync_path(path: str | os.PathLike, folder: bool = False) -> None:
    """Flush the data of the file (or, ``folder``, of the folder's entries) ``path`` to the disk.

    Nothing is done where the file system cannot (``fsync`` fails with EINVAL or ENOTSUP: :data:`NO_FSYNC`)
    nor, for a folder, where the OS cannot open one (Windows); any other failure (EIO, a full disk) is
    raised, naming ``path``."""
    if folder and (os.name == "nt" or not hasattr(os, "O_DIRECTORY")):
        return
    fd = os.open(path, (os.O_RDONLY | os.O_DIRECTORY) if folder else os.O_RDWR)
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in NO_FSYNC:
            raise OSError(exc.errno, f"{exc.strerror or 'fsync failed'} flushing {path} to the disk") from exc
    finally:
        os.close(fd)


def commit_temp(tmp: str | os.PathLike, path: str | os.PathLike, sync: bool = True) -> Path:
    """Move the finished temporary file onto ``path`` (with the usual permissions): its data are flushed to
    the disk first and its folder after (:func:`fsync_path`; not with ``sync=False``). On a failure before
    the move ``path`` is untouched."""
    os.chmod(tmp, 0o666 & ~_UMASK)
    if sync:
        fsync_path(tmp)
    os.replace(tmp, path)
    if sync:
        fsync_path(Path(path).absolute().parent, folder=True)
    return Path(path)


def discard_temp(tmp: str | os.PathLike | None) -> None:
    """Remove a temporary file if it still exists."""
    if tmp is not None and os.path.exists(tmp):
        os.unlink(tmp)


@contextmanager
def atomic_path(path: str | os.PathLike, sync: bool = True) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s content to; it replaces ``path`` on success, flushed to
    the disk (see :func:`commit_temp`; ``sync=False``: not flushed, for a file that is checked when read).

    Example::

        with atomic_path("out/metrics.json") as tmp:
            tmp.write_text(text)
    """
    tmp = make_temp(path)
    try:
        yield tmp
        commit_temp(tmp, path, sync)
    except OSError as exc:
        discard_temp(tmp)
        # numpy's writes to an open file name none, others the temporary just removed: the target is named
        if exc.errno in DISK_FULL and exc.filename in (None, str(tmp)) and str(path) not in str(exc):
            raise OSError(exc.errno, f"{exc.strerror or 'No space left on device'} writing {path}") from exc
        raise
    except BaseException:
        discard_temp(tmp)
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes, read a MiB at a time (a checkpoint's identity in a result's attributes; a
    calibration's, :func:`eval.calibration.calibration_fingerprint`)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
