"""The run locks (cmax.locks): held by one holder at a time, gone with the process that holds them (its forked
children hold nothing), and an error, not a hang, where no lock file can be made."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from cmax.locks import exclusive_lock
from tests._proc import run_python

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="flock and fork are POSIX's")


class Refused(RuntimeError):
    pass


def _refused(holder: str, path: Path) -> Refused:
    return Refused(f"{holder} holds {path}")


_HOLD_AND_FORK = """
import os, sys, time
from cmax.locks import exclusive_lock

with exclusive_lock(sys.argv[1], "x.lock", lambda holder, path: RuntimeError(holder)):
    child = os.fork()
    if child == 0:  # a worker forked while the lock is held, outliving its parent
        os.write(1, b"forked\\n")  # (after os.fork's at-fork handlers have run here; one write: lines whole)
        time.sleep(60)
        os._exit(0)
    os.write(1, f"{child}\\n".encode())
    time.sleep(60)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_forked_child_does_not_keep_its_parents_lock(tmp_path):
    """A process forked while a lock was held inherited the lock's descriptor, so a worker that outlived a
    killed parent kept the parent's lock: the next run was refused until the worker went too."""
    root = Path(__file__).resolve().parents[2]
    parent = subprocess.Popen([sys.executable, "-c", _HOLD_AND_FORK, str(tmp_path)], cwd=root, text=True,
                              stdout=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(root)})
    child = None
    try:
        # the parent's line (the child's pid) and the child's own, in either order: the child's says that its
        # at-fork handler has run (before, the parent could be killed while the child had not yet run at all)
        lines = sorted(parent.stdout.readline().strip() for _ in range(2))
        assert lines[1] == "forked", lines
        child = int(lines[0])
        with pytest.raises(Refused, match=rf"^process {parent.pid} on .* holds {tmp_path / 'x.lock'}$"), \
                exclusive_lock(tmp_path, "x.lock", _refused):
            pass
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        assert _alive(child)  # the forked child runs on, holding its copy of the descriptor no more
        with exclusive_lock(tmp_path, "x.lock", _refused) as path:
            assert path == tmp_path / "x.lock" and path.read_text().split()[0] == str(os.getpid())
        assert not path.exists()
    finally:
        parent.kill()
        parent.wait()
        if child is not None and _alive(child):
            os.kill(child, signal.SIGKILL)


def test_a_folder_where_no_file_can_be_made_is_an_error_not_a_hang(tmp_path):
    """On a virtual file system (/proc: the folder is there, but a new file in it is "not found") the lock looked
    for a folder removed meanwhile and tried again for ever."""
    if not os.path.isdir("/proc/self"):
        pytest.skip("no /proc")
    code = ("from cmax.locks import exclusive_lock\n"
            "try:\n"
            "    with exclusive_lock('/proc/self', 'x.lock', RuntimeError):\n"
            "        pass\n"
            "except OSError as exc:\n"
            "    print('error', exc.errno)\n"
            "with exclusive_lock('/proc/self', 'x.lock', RuntimeError, unlocked_where_unwritable=True) as path:\n"
            "    print('unlocked', path)\n")
    done = run_python(code, "exclusive_lock in /proc/self", timeout=20)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[:2] == ["error 2", "unlocked None"]
