"""Atomic file writes: results, parts, checkpoints and figures are never seen half-written.

A file is written to a temporary file in the target's own folder (so the final move is a rename on
one file system) and moved into place with ``os.replace`` only once it is complete; on any error the
temporary file is removed and the target is untouched. The moved file gets the usual permissions
(``0o666`` less the process umask), not ``mkstemp``'s private ``0o600``.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_path", "commit_temp", "discard_temp", "make_temp", "write_text_atomic"]


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def make_temp(path: str | os.PathLike) -> Path:
    """A new empty temporary file beside ``path`` (its folder is created if needed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(tmp)


def commit_temp(tmp: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Move the finished temporary file onto ``path`` (with the usual permissions)."""
    os.chmod(tmp, 0o666 & ~_UMASK)
    os.replace(tmp, path)
    return Path(path)


def discard_temp(tmp: str | os.PathLike | None) -> None:
    """Remove a temporary file if it still exists."""
    if tmp is not None and os.path.exists(tmp):
        os.unlink(tmp)


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s content to; it replaces ``path`` on success.

    Example::

        with atomic_path("out/metrics.json") as tmp:
            tmp.write_text(text)
    """
    tmp = make_temp(path)
    try:
        yield tmp
        commit_temp(tmp, path)
    except BaseException:
        discard_temp(tmp)
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)
