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

    dead = _dead_pid()
    folder = tmp_path / "figures"
    folder.mkdir()
    (folder / f".window_00001.png.{dead}.k3j_x9qz.tmp").write_bytes(b"half a figure")
    (folder / f".r.h5.{dead}.abcdefgh.tmp").write_bytes(b"half a result")
    (folder / f".sim.{dead}.abcdefgh.tmp").mkdir()  # a temporary folder (cmax simulate's)
    (folder / f".r.h5.{os.getpid()}.abcdefgh.tmp").write_bytes(b"this process's own, being written")
    (folder / f".r.h5.{os.getppid()}.abcdefgh.tmp").write_bytes(b"a running process's")
    (folder / ".notes.tmp").write_text("not a temporary of ours")
    (folder / "old.png").write_bytes(b"a finished figure")
    atomic._SWEPT.clear()
    write_text_atomic(folder / "window_00001.png", "new")
    assert sorted(p.name for p in folder.iterdir()) == sorted([
        f".r.h5.{os.getpid()}.abcdefgh.tmp", f".r.h5.{os.getppid()}.abcdefgh.tmp", ".notes.tmp", "old.png",
        "window_00001.png"])
    # once per folder and process: a later write does not list the folder again
    (folder / f".x.{dead}.abcdefgh.tmp").write_bytes(b"")
    write_text_atomic(folder / "other.json", "{}")
    assert (folder / f".x.{dead}.abcdefgh.tmp").exists()
