"""Atomic writes: the target appears whole or not at all, with the usual permissions."""

from __future__ import annotations

import os

import pytest

from cmax.atomic import atomic_path, write_text_atomic


def test_write_replaces_whole_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "sub" / "metrics.json"
    write_text_atomic(target, "first")
    write_text_atomic(target, "second")
    assert target.read_text() == "second"
    assert sorted(p.name for p in target.parent.iterdir()) == ["metrics.json"]
    mask = os.umask(0)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask  # not mkstemp's private 0o600


def test_failure_keeps_the_old_file_and_removes_the_temporary(tmp_path):
    target = tmp_path / "result.h5"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_path(target) as tmp:
            tmp.write_text("half written")
            raise RuntimeError("disk full")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["result.h5"]


def _dead_pid() -> int:
    import subprocess
    import sys

    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid  # reaped: no process has it now (pids are not reused at once)


def test_temporaries_of_killed_writers_are_removed_by_the_next_write(tmp_path):
    import cmax.atomic as atomic
    from cmax.atomic import host_tag

    dead, me, tag = _dead_pid(), os.getpid(), host_tag()
    folder = tmp_path / "figures"
    folder.mkdir()
    stale = [f".window_00001.png.{dead}-{tag}.k3j_x9qz.tmp", f".r.h5.{dead}-{tag}.abcdefgh.tmp"]
    for name in stale:
        (folder / name).write_bytes(b"half written")
    (folder / f".sim.{dead}-{tag}.abcdefgh.tmp").mkdir()  # a temporary folder (cmax simulate's)
    (folder / f".sim.{dead}-{tag}.abcdefgh.tmp" / "data.hdf5").write_bytes(b"")
    kept = [f".r.h5.{me}-{tag}.abcdefgh.tmp",  # this process's own, being written
            f".r.h5.{os.getppid()}-{tag}.abcdefgh.tmp",  # a running process's
            f".r.h5.{dead}-000000.abcdefgh.tmp",  # another machine's (a shared file system): its pid means nothing
            f".r.h5.{dead}-{tag}.abc.tmp",  # not a name of ours
            f".r.h5.{dead}.abcdefgh.tmp", ".notes.tmp", "old.png"]
    for name in kept:
        (folder / name).write_bytes(b"")
    recent = f".x.h5.{dead}-{tag}.abcdefgh.tmp"  # a dead pid, but written a moment ago: kept a while
    (folder / recent).write_bytes(b"")
    for entry in folder.iterdir():
        if entry.name != recent:
            os.utime(entry, (0, 0))
    os.utime(folder / f".sim.{dead}-{tag}.abcdefgh.tmp" / "data.hdf5", (0, 0))
    atomic._SWEPT.clear()
    write_text_atomic(folder / "window_00001.png", "new")
    assert sorted(p.name for p in folder.iterdir()) == sorted(kept + [recent, "window_00001.png"])
    # once per folder and process: a later write does not list the folder again
    (folder / stale[0]).write_bytes(b"")
    os.utime(folder / stale[0], (0, 0))
    write_text_atomic(folder / "other.json", "{}")
    assert (folder / stale[0]).exists()


def test_a_full_disk_names_the_file_being_written(tmp_path):
    import errno

    target = tmp_path / "part.npz"
    with pytest.raises(OSError, match=r"No space left on device writing .*part.npz") as e:
        with atomic_path(target):
            raise OSError(errno.ENOSPC, "No space left on device")  # as numpy's write to an open file says it
    assert e.value.errno == errno.ENOSPC and list(tmp_path.iterdir()) == []


def test_a_read_only_or_virtual_file_system_is_not_said_to_be_full(tmp_path, monkeypatch):
    """A read-only mount (statvfs's ST_RDONLY) and a file system that reports no size (a virtual one: /proc)
    were both said to have "0 GB free": the first is now refused as read-only, the second left unchecked."""
    import errno
    import shutil
    from types import SimpleNamespace

    import cmax.atomic as atomic

    flags = {"f_flag": 0}
    monkeypatch.setattr(atomic, "_statvfs", lambda path: SimpleNamespace(**flags))
    real = shutil.disk_usage
    monkeypatch.setattr(atomic.shutil, "disk_usage", lambda path: real(path)._replace(free=0))
    target = tmp_path / "sub" / "r.h5"
    with pytest.raises(OSError, match="needs up to 1e-06 GB, but its disk has 0 GB free"):  # a full disk: as before
        atomic.require_free(target, 1000, "the result file")
    flags["f_flag"] = os.ST_RDONLY
    assert atomic.read_only(target) and atomic.free_bytes(target) is None
    with pytest.raises(OSError) as e:
        atomic.require_free(target, 1000, "the result file")
    assert e.value.errno == errno.EROFS and str(e.value) == (
        f"[Errno {errno.EROFS}] {target}: the result file cannot be written there: the file system of {tmp_path} is "
        "mounted read-only")
    flags["f_flag"] = 0
    monkeypatch.setattr(atomic.shutil, "disk_usage", lambda path: real(path)._replace(total=0, used=0, free=0))
    assert not atomic.read_only(target) and atomic.free_bytes(target) is None  # no size: cannot be told
    atomic.require_free(target, 1000, "the result file")  # not checked
    monkeypatch.undo()
    if os.path.isdir("/proc/self"):  # a real virtual file system: no size, and not read-only
        assert atomic.free_bytes("/proc/self/r.h5") is None


def _record_syncs(monkeypatch):
    """Record, in order, each ``os.fsync`` (of a file or a folder, by inode) and ``os.replace``."""
    import stat

    import cmax.atomic as atomic

    events, real_fsync, real_replace = [], os.fsync, os.replace

    def fsync(fd):
        st = os.fstat(fd)
        events.append(("fsync", "folder" if stat.S_ISDIR(st.st_mode) else "file", st.st_ino))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", os.stat(src).st_ino))
        real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "fsync", fsync)
    monkeypatch.setattr(atomic.os, "replace", replace)
    return events


def test_the_file_is_flushed_before_the_move_and_its_folder_after(tmp_path, monkeypatch):
    """Without the flush a power loss could leave a result or checkpoint empty or truncated after the move."""
    events = _record_syncs(monkeypatch)
    target = tmp_path / "checkpoint.pt"
    write_text_atomic(target, "weights")
    ino, folder = target.stat().st_ino, tmp_path.stat().st_ino
    assert events == [("fsync", "file", ino), ("replace", ino), ("fsync", "folder", folder)]
    events.clear()
    with atomic_path(tmp_path / "part.npz", sync=False) as tmp:  # a file checked when read back: not flushed
        tmp.write_text("part")
    assert [e[0] for e in events] == ["replace"] and (tmp_path / "part.npz").read_text() == "part"


def test_a_file_system_that_cannot_flush_is_not_an_error_but_a_failed_flush_is(tmp_path, monkeypatch):
    import errno

    import cmax.atomic as atomic

    target = tmp_path / "metrics.json"
    for code in (errno.EINVAL, errno.ENOTSUP):
        def cannot(fd, code=code):
            raise OSError(code, os.strerror(code))
        monkeypatch.setattr(atomic.os, "fsync", cannot)
        write_text_atomic(target, f"written {code}")
        assert target.read_text() == f"written {code}"

    def failed(fd):
        raise OSError(errno.EIO, "Input/output error")
    monkeypatch.setattr(atomic.os, "fsync", failed)
    with pytest.raises(OSError, match=r"Input/output error flushing .*metrics\.json.*\.tmp to the disk") as e:
        write_text_atomic(target, "new")
    assert e.value.errno == errno.EIO
    assert target.read_text() == f"written {errno.ENOTSUP}" and [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_a_result_file_is_flushed_and_a_failed_flush_leaves_no_temporary(tmp_path, monkeypatch):
    import errno

    import numpy as np

    import cmax.atomic as atomic
    from cmax.result_file import ResultWriter, WindowRecord

    def record():
        return WindowRecord(0.0, 0.01, np.zeros((2, 2, 3), np.float32), 1.0, 0.5, 0.1, 3, 10, "ok", 0, 10, {})

    events = _record_syncs(monkeypatch)
    with ResultWriter(tmp_path / "r.h5", 1, (2, 3)) as w:
        w.write(0, record())
    ino = (tmp_path / "r.h5").stat().st_ino
    assert events == [("fsync", "file", ino), ("replace", ino), ("fsync", "folder", tmp_path.stat().st_ino)]

    def failed(fd):
        raise OSError(errno.EIO, "Input/output error")
    monkeypatch.setattr(atomic.os, "fsync", failed)
    with pytest.raises(OSError, match="Input/output error flushing"):
        with ResultWriter(tmp_path / "r2.h5", 1, (2, 3)) as w:
            w.write(0, record())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.h5"]
